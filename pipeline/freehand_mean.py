"""LINEAR MEAN compounding of one frame, run by run: PLUS's result, with the sequential work cut to what it needs.

PLUS (``vtkPlusPasteSliceIntoVolume``, trilinear, ``MEAN``) spreads every pixel over the 8 voxels around its
position, corner after corner, pixel after pixel (PLUS's order), and each insertion rounds the voxel's running
mean: ``out = round((w*in + r*out) / (w + r))`` with ``r = acc/256``, so a voxel's insertions must be applied in
order (:meth:`pipeline.freehand._Compounder._mean` does it plainly: the k-th insertion of every voxel at once).
This module gives the same voxels and accumulation, byte for byte, with far less work:

* **Runs.** Consecutive pixels (in PLUS's order) whose first corner is the same voxel form a *run* (about 5
  pixels long on PLUS's test frames: a row of pixels crosses a 0.5 mm voxel in ~6 pixels). A voxel's
  insertions are, in PLUS's order, whole runs: each run reaches it through one corner at most, so the
  voxel's sequence is its runs in run order. Everything that is summed or compared is done per run (numpy's
  ``reduceat``), and only the ordering of (voxel, run) *entries*, 8 per run, is sorted: 5x fewer keys than
  insertions.
* **Additive accumulation.** FULL: ``acc' = min(acc + ((w + 32) >> 6), 65535)`` exactly (``w`` in 1/16384), so
  the accumulation before any insertion is a running sum. PARTIAL/NONE: ``acc' = min(acc + round(256 w),
  65535)`` unless an integer lies within ``freehand._EXACT_MARGIN`` (2^-14; PLUS's rounding helper is exact to
  about 2^-16) of ``256 w + 0.5`` ("risky"); a run with a risky insertion makes its voxel run in sequence from
  that run on, with the accumulation computed as PLUS does.
* **No-op insertions.** Inserting the value a voxel holds leaves it unchanged (the weighted mean of equal values
  is that value, also after PLUS's roundings). A run whose pixels all carry the voxel's value (dark pixels on
  empty voxels: 99 % of the Nwire phantom's) changes nothing but the accumulation, so a voxel is run in
  sequence only from its first run that does not, and voxels without one not at all.
* **The sequence** is then the plain recurrence over the remaining insertions (the k-th of every voxel at
  once). FULL's inputs are prepared per insertion and gathered once into round-major order, as float32 (all
  are integers below 2^24, or one divided by 2^14), and ``rint(q * 16384)`` is computed with the divisor
  pre-scaled by 2^-14 (exact: scaling by a power of two commutes with rounding). Zero-weight corners are no
  insertions in PLUS: FULL gives them inputs that leave the voxel exactly as it is, PARTIAL/NONE leaves them
  out.
* **Chunks.** The per-insertion sums run over chunks of ``_CHUNK`` pixels (runs are also cut where a chunk
  starts, which changes nothing: a voxel's sequence is still its runs in order), so their arrays stay in the
  cache.

``tests/pipeline/test_freehand.py`` (against a loop-by-loop transcription of PLUS) and
``tests/pipeline/test_plus_reference.py`` (against the plain path, on PLUS's own frames) check that the volume
and accumulation are identical.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_FIX_BITS = 14
_FIX_ONE = 1 << _FIX_BITS
_FIX_HALF = 1 << (_FIX_BITS - 1)
_MAGIC = 103079215104.0  # 1.5 * 2**36 (igsioMath's Round/Floor)
_ACC_UNIT = 256
_ACC_MAX = 65535
_CHUNK = 8192  # pixels per chunk for the per-insertion sums
_RISKY_UNIT = 2.0 ** 32  # PARTIAL/NONE: risky insertions counted in units of this beside the increments


def _segment_excl_cumsum(x: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Exclusive running sum of ``x`` within each segment (segments contiguous, given by starts/counts)."""
    c = np.cumsum(x)
    c -= x
    c -= np.repeat(c[starts], counts)
    return c


def mean_linear(out: np.ndarray, acc: np.ndarray, dims: tuple[int, int, int], ce: Any, *, fixed: bool,
                exact_margin: float, dense_fraction: float, plain: Any) -> int:
    """Apply one frame's LINEAR MEAN insertions to the flat ``out`` (uint8) and ``acc`` (uint16) in place.

    ``ce`` is a ``freehand._CornerEvents`` (pixels in PLUS's order). ``plain(keys, values, weights)`` is the
    plain sequential path, used when more than ``dense_fraction`` of the insertions would run in sequence
    anyway (1.0: never; 0.0: whenever any must). Returns the number of sequential rounds.
    """
    n = len(ce.base)
    if n == 0:
        return 0
    dx, dy, dz = dims
    base = ce.base.astype(np.int64, copy=False)
    values = ce.values
    w = ce.weights  # (8, n)
    offsets = ce.offsets.astype(np.int64)

    # --- runs of pixels with the same first corner (also cut where a chunk of _CHUNK pixels starts) ---
    isb = np.empty(n, dtype=bool)
    isb[0] = True
    np.not_equal(base[1:], base[:-1], out=isb[1:])
    isb[::_CHUNK] = True
    rs = np.flatnonzero(isb)
    nr = len(rs)
    rl = np.diff(np.append(rs, n))
    rc = base[rs]

    # --- per insertion: accumulation increment (and PARTIAL/NONE: risky), summed per run and corner, chunk by
    # chunk so that the (8, chunk) arrays stay in the cache (3-4x faster than whole-frame passes) ---
    cstart = np.append(np.searchsorted(rs, np.arange(0, n, _CHUNK)), nr)
    corner_rows = np.arange(8, dtype=np.int64)
    risky_r = None if fixed else np.empty((8, nr), dtype=bool)
    inc_r = np.empty((8, nr), dtype=np.int64 if fixed else np.float64)
    for ci, a in enumerate(range(0, n, _CHUNK)):
        b = min(n, a + _CHUNK)
        j0, j1 = int(cstart[ci]), int(cstart[ci + 1])
        at = ((rs[j0:j1] - a)[None, :] + (corner_rows * (b - a))[:, None]).reshape(-1)
        wc = w[:, a:b]
        if fixed:
            ic = wc + 32
            ic >>= 6  # FULL: the accumulation grows by (w + 32) >> 6 per insertion
            inc_r[:, j0:j1] = np.add.reduceat(ic.reshape(-1), at).reshape(8, j1 - j0)
        else:
            assert risky_r is not None
            # lo = floor(256 w + 0.5 - margin) is round(256 w) unless an integer lies within the margin of
            # 256 w + 0.5 (risky), and then hi = floor(256 w + 0.5 + margin) = lo + 1. Both summed per run as
            # lo + 2^32 (hi - lo), exact in float64: |sum of lo| < 2^31 (w may be a hair below 0: PLUS's floor
            # rounds up just below an integer, so a fraction can be -1e-17).
            t = wc * float(_ACC_UNIT)
            hi = t + (0.5 + exact_margin)
            np.floor(hi, out=hi)
            t += 0.5 - exact_margin
            np.floor(t, out=t)
            hi -= t
            hi *= _RISKY_UNIT
            hi += t
            both = np.add.reduceat(hi.reshape(-1), at).reshape(8, j1 - j0)
            cnt = np.rint(both * (1.0 / _RISKY_UNIT))
            risky_r[:, j0:j1] = cnt > 0
            cnt *= _RISKY_UNIT
            np.subtract(both, cnt, out=inc_r[:, j0:j1])
    vmin = np.minimum.reduceat(values, rs)
    vmax = np.maximum.reduceat(values, rs)

    # --- entries (voxel, run), corner-major; a corner past the grid's last voxel has weight 0 for the whole
    # run (all its pixels share the first corner, so the fraction along that axis is 0 for each): dropped ---
    cx = rc % dx
    cyz = rc // dx
    cy = cyz % dy
    cz = cyz // dy
    j = 7 - np.arange(8)  # corner c is PLUS's corner 7 - c: x = bit 2, y = bit 1, z = bit 0
    ox, oy, oz = (j >> 2) & 1, (j >> 1) & 1, j & 1
    ek = rc[None, :] + offsets[:, None]  # (8, nr)
    ok = ((cx[None, :] + ox[:, None]) < dx) & ((cy[None, :] + oy[:, None]) < dy) & ((cz[None, :] + oz[:, None]) < dz)
    if ok.all():
        X = ek.reshape(-1)
        E = None
    else:
        E = np.flatnonzero(ok.reshape(-1))  # entry ids: corner * nr + run
        X = ek.reshape(-1)[E]
    inc_e = inc_r.reshape(-1) if E is None else inc_r.reshape(-1)[E]
    lo = int(X.min())
    hi = int(X.max())
    rel = X - lo
    tot = np.bincount(rel, weights=inc_e, minlength=hi - lo + 1)
    acc0 = acc[lo: hi + 1].astype(np.int64)
    acc[lo: hi + 1] = np.minimum(acc0 + tot.astype(np.int64), _ACC_MAX).astype(np.uint16)  # final for most

    # entries that can change their voxel: a run not all of the voxel's value, or with a risky insertion
    def per_entry(a: np.ndarray) -> np.ndarray:
        a = np.broadcast_to(a, (8, nr)).reshape(-1) if a.ndim == 1 else a.reshape(-1)
        return a if E is None else a[E]

    same = vmin == vmax
    run_val = np.where(same, vmin, -1)
    differs = per_entry(run_val) != out[X]
    if risky_r is not None:
        differs |= per_entry(risky_r)
    if not differs.any():
        return 0
    flag = np.zeros(hi - lo + 1, dtype=bool)
    flag[rel[differs]] = True
    act = np.flatnonzero(flag[rel])  # entries of voxels that run in sequence
    ids = np.arange(8 * nr, dtype=np.int64) if E is None else E
    ent = ids[act]
    corner, run = ent // nr, ent % nr
    # order by voxel, then run (PLUS's order within a voxel): one sort of packed keys
    ib = max(1, (nr - 1).bit_length())
    key = rel[act] << (ib + 3)
    key |= run << 3
    key |= corner
    key.sort()
    kv = key >> (ib + 3)
    run = (key >> 3) & ((1 << ib) - 1)
    corner = key & 7
    m_ent = len(key)
    brk = np.empty(m_ent, dtype=bool)
    brk[0] = True
    np.not_equal(kv[1:], kv[:-1], out=brk[1:])
    gstart = np.flatnonzero(brk)
    gcount = np.diff(np.append(gstart, m_ent))
    vox = kv[gstart]  # relative voxel of each group
    # accumulation before each entry: before the frame plus this frame's earlier entries (all additive up to
    # the first entry that runs in sequence)
    e_inc = inc_r[corner, run]
    e_excl = _segment_excl_cumsum(e_inc, gstart, gcount)
    rv = np.where(same[run], vmin[run], -1)
    e_diff = rv != np.repeat(out[lo + vox], gcount)
    if risky_r is not None:
        e_diff |= risky_r[corner, run]
    dpos = np.flatnonzero(e_diff)
    first = dpos[np.searchsorted(dpos, gstart)]  # every group has one
    a_first = np.minimum(acc0[vox] + e_excl[first], _ACC_MAX)  # accumulation before the first sequenced entry
    # keep each group's entries from its first differing one on
    skip = first - gstart
    keep_count = gcount - skip
    keep = np.ones(m_ent, dtype=bool)
    if skip.any():
        lead = np.repeat(gstart, skip) + (np.arange(int(skip.sum())) - np.repeat(np.cumsum(skip) - skip, skip))
        keep[lead] = False
        run, corner = run[keep], corner[keep]
    lens = rl[run]
    ins_per_group = np.add.reduceat(lens, np.cumsum(keep_count) - keep_count)
    total = int(ins_per_group.sum())
    if total > dense_fraction * 8 * n:
        # Most insertions would run in sequence anyway: the plain path (same result; tests force it).
        acc[lo: hi + 1] = acc0.astype(np.uint16)
        live = w.T != 0  # pixel-major: PLUS's order
        keys = (base[:, None] + offsets[None, :])[live]
        vals = np.broadcast_to(values[:, None], (n, 8))[live]
        plain(keys, vals, w.T[live])
        return 0
    # --- expand the kept entries to insertions, voxel-major, in PLUS's order ---
    m = total
    ent_start = np.cumsum(lens) - lens
    shift = np.repeat(rs[run] - ent_start, lens)
    p = np.arange(m, dtype=np.int64)
    p += shift  # pixel index of each insertion
    widx = p + np.repeat(corner * n, lens)
    f = w.reshape(-1)[widx]
    v = values[p]
    gs = np.cumsum(ins_per_group) - ins_per_group  # group starts in the expanded list
    ng = len(gs)
    o0 = out[lo + vox].astype(np.float64)
    if fixed:
        a_inc = f + 32
        a_inc >>= 6
        # accumulation before each insertion: a_first + the group's earlier increments (one running sum)
        a_before = np.cumsum(a_inc)
        a_before -= a_inc
        a_before += np.repeat(a_first - a_before[gs], ins_per_group)
        if int((acc0[vox] + tot[vox]).max()) > _ACC_MAX:
            np.minimum(a_before, _ACC_MAX, out=a_before)
        # float32 holds all three exactly (integers below 2^24, and a power-of-two scaling)
        r_all = np.empty(m, dtype=np.float32)
        np.multiply(a_before, _FIX_ONE // _ACC_UNIT, out=r_all, casting="unsafe")  # fixed(acc/256) = 64 acc
        s_all = np.empty(m, dtype=np.float32)
        np.add(f, r_all, out=s_all, casting="unsafe")
        s_all *= np.float32(1.0 / _FIX_ONE)  # (f + r) / 16384
        fv = np.empty(m, dtype=np.float32)
        np.multiply(f, v, out=fv, casting="unsafe")
        dead = np.flatnonzero(f == 0)
        if len(dead):  # no insertion in PLUS: leave the voxel exactly as it is
            r_all[dead] = 1.0
            fv[dead] = 0.0
            s_all[dead] = 1.0 / _FIX_ONE
    else:
        live = f != 0
        if not live.all():
            ins_per_group = np.add.reduceat(live.astype(np.int64), gs)
            f, v = f[live], v[live]
            gs = np.cumsum(ins_per_group) - ins_per_group
        ff = f.astype(np.float64)
        fv = ff * v
    # groups by number of insertions, largest first: round k runs the k-th insertion of the first n_at[k]
    rank = np.argsort(-ins_per_group, kind="stable")
    ec = ins_per_group[rank]
    fs = gs[rank]
    kmax = int(ec[0]) if ng else 0
    n_at = np.searchsorted(-ec, -np.arange(kmax), side="left")
    o = o0[rank]
    buf = np.empty((4, ng))
    if fixed:
        # the three inputs of every round, gathered once into round-major order: round k's are contiguous
        kstart = np.zeros(kmax + 1, dtype=np.int64)
        np.cumsum(n_at, out=kstart[1:])
        src = np.empty(int(kstart[-1]), dtype=np.int64)
        for k in range(kmax):
            np.add(fs[: n_at[k]], k, out=src[kstart[k]: kstart[k + 1]])
        tr, tfv, ts = r_all[src], fv[src], s_all[src]
        for k in range(kmax):
            nk = int(n_at[k])
            a0, a1 = int(kstart[k]), int(kstart[k + 1])
            y = buf[0, :nk]
            np.multiply(tr[a0:a1], o[:nk], out=y)
            y += tfv[a0:a1]
            y /= ts[a0:a1]  # = ((f v + r o) / (f + r)) * 16384
            np.rint(y, out=y)
            y += _FIX_HALF
            y *= 1.0 / _FIX_ONE
            np.floor(y, out=o[:nk])
    else:
        a = a_first[rank].astype(np.float64)
        for k in range(kmax):
            nk = int(n_at[k])
            if nk == 0:
                break
            idx = fs[:nk] + k
            y, rr, fk, ss = buf[0, :nk], buf[1, :nk], buf[2, :nk], buf[3, :nk]
            np.divide(a[:nk], float(_ACC_UNIT), out=rr)  # r
            np.take(ff, idx, out=ss)
            ss += rr  # s = f + r
            np.take(fv, idx, out=fk)
            np.multiply(rr, o[:nk], out=y)
            y += fk
            y /= ss
            y += _MAGIC + 0.5  # igsioMath::Round
            np.floor(y, out=y)
            np.subtract(y, _MAGIC, out=o[:nk])
            ss *= float(_ACC_UNIT)  # s256
            np.add(ss, _MAGIC + 0.5, out=y)
            np.floor(y, out=y)
            y -= _MAGIC
            np.copyto(a[:nk], np.where(ss < _ACC_MAX, y, float(_ACC_MAX)))
        acc[lo + vox[rank]] = a.astype(np.uint16)
    out[lo + vox[rank]] = (o.astype(np.int64) & 0xFF).astype(np.uint8)
    return kmax
