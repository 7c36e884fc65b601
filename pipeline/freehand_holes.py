"""PLUS's hole filling (``vtkPlusFillHolesInVolume``) for :mod:`pipeline.freehand`: voxels no pixel reached
(accumulation 0) are filled by the configured elements, tried in order: STICK, or the GAUSSIAN,
GAUSSIAN_ACCUMULATION, DISTANCE_WEIGHT_INVERSE and NEAREST_NEIGHBOR kernels."""

from __future__ import annotations

import math

import numpy as np

from pipeline.freehand_config import HoleFillingElement

_STICKS = np.array([
    [1, 0, 0], [0, 1, 0], [0, 0, 1],
    [1, 1, 0], [1, 0, 1], [0, 1, 1],
    [1, -1, 0], [1, 0, -1], [0, 1, -1],
    [1, 1, 1],
    [-1, 1, 1], [1, -1, 1], [-1, -1, 1],
], dtype=np.int64)  # (x, y, z), PLUS's order


_NOT_FOUND = 100  # steps reported when no filled voxel is within reach (any sum with it exceeds the limit)


class _StickSearch:
    """Along a direction from each hole: the steps (1..reach) to the nearest filled voxel, and its value.

    ``_NOT_FOUND`` steps where there is none within ``reach`` or the line leaves the grid first (PLUS stops
    there). For each direction the whole grid is swept once, plane by plane against the direction,
    ``d(v) = 1 if filled(v + s) else d(v + s) + 1``, and the result is read at the holes. Steps and value
    travel together as one uint16 code ``value << 8 | steps``.
    """

    def __init__(self, filled: np.ndarray, vol: np.ndarray, reach: int, holes: np.ndarray) -> None:
        if not 1 <= reach < _NOT_FOUND:
            raise ValueError(f"stick reach must be 1..{_NOT_FOUND - 1} voxels, got {reach}")
        self.shape = filled.shape
        self._filled = filled
        self._vol = vol
        self._holes = holes  # flat indices into (z, y, x)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        code = np.arange(65536, dtype=np.int64)
        d = code & 0xFF
        # One step further along the chain: steps + 1 while 0 < steps < reach, else nothing found.
        self.lut = np.where((d > 0) & (d < reach), code + 1, 0).astype(np.uint16)
        self.steps = np.arange(256, dtype=np.uint8)
        self.steps[0] = _NOT_FOUND

    def _arrays(self, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if axis not in self._cache:
            order = [axis] + [a for a in range(3) if a != axis]
            n0, n1, n2 = (self.shape[a] for a in order)
            fp = np.zeros((n0, n1 + 2, n2 + 2), dtype=bool)
            fp[:, 1:-1, 1:-1] = np.transpose(self._filled, order)
            fc = np.zeros((n0, n1 + 2, n2 + 2), dtype=np.uint16)
            fc[:, 1:-1, 1:-1] = (np.transpose(self._vol, order).astype(np.uint16) << 8) | 1
            fc[~fp] = 0
            zyx = np.unravel_index(self._holes, self.shape)
            h = [zyx[a] for a in order]
            flat = (h[0] * (n1 + 2) + (h[1] + 1)) * (n2 + 2) + (h[2] + 1)
            self._cache[axis] = (fp, fc, flat)
        return self._cache[axis]

    def search(self, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(steps, values) at the holes along ``step`` ((x, y, z) in {-1, 0, 1}); uint8 (n,) each."""
        s = [int(step[2]), int(step[1]), int(step[0])]  # array order (z, y, x)
        axis = next(a for a in range(3) if s[a] != 0)
        order = [axis] + [a for a in range(3) if a != axis]
        s0, s1, s2 = (s[a] for a in order)
        fp, fc, flat = self._arrays(axis)
        n0, n1p, n2p = fp.shape
        code = np.zeros_like(fc)
        sh = (slice(1 + s1, n1p - 1 + s1), slice(1 + s2, n2p - 1 + s2))
        inner = (slice(1, n1p - 1), slice(1, n2p - 1))
        lut = self.lut
        for p in (range(n0 - 2, -1, -1) if s0 > 0 else range(1, n0)):
            q = p + s0
            dst = code[p][inner]
            np.take(lut, code[q][sh], out=dst, mode="clip")
            np.copyto(dst, fc[q][sh], where=fp[q][sh])
        c = code.reshape(-1)[flat]
        return self.steps[c & 0xFF], (c >> 8).astype(np.uint8)


def _stick_rank(limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Sticks ordered by real length ``total * |s|`` (what PLUS's 1 / length weights rank).

    Returns ``rank[cls, span]`` (uint8; 255 = unusable) for ``cls`` = |s|^2 - 1 and ``span`` = fwd + rvs steps
    (total = span + 1 voxels), and ``weight[rank]`` = PLUS's weight ``1 / (total * |s|)``. Lengths of
    different classes never tie (sqrt 2 and 3 are irrational), so equal ranks are exactly PLUS's equal weights.
    """
    reach = limit - 1
    pairs = sorted((t * math.sqrt(c + 1), c, t) for c in range(3) for t in range(3, reach + 2))
    rank = np.full((3, 256), 255, dtype=np.uint8)
    weight = np.zeros(256)
    for r, (_length, c, t) in enumerate(pairs):
        rank[c, t - 1] = r
        weight[r] = 1.0 / (t * math.sqrt(float(c + 1)))
    return rank, weight


def _fill_sticks(vol: np.ndarray, filled: np.ndarray, holes: np.ndarray, el: HoleFillingElement
                 ) -> tuple[np.ndarray, np.ndarray]:
    """STICK hole filling for the holes ``holes`` (flat indices into (z, y, x)). Returns (values, success)."""
    limit = el.stick_length_limit
    n = len(holes)
    n_st = len(_STICKS)
    reach = limit - 1
    if reach < 2 or n == 0:  # a stick has at least 3 voxels: both ends and the hole
        return np.zeros(n), np.zeros(n, dtype=bool)
    if 3 * limit > 255 or reach >= _NOT_FOUND:
        raise ValueError(f"StickLengthLimit {limit} is too large (at most 85)")
    rank_of, weight_of = _stick_rank(limit)
    search = _StickSearch(filled, vol, reach, holes)
    ranks = np.empty((n_st, n), dtype=np.uint8)
    found = np.empty((n_st, 4, n), dtype=np.uint8)  # span, rvs steps, fwd value, rvs value
    for i, st in enumerate(_STICKS):
        ft, fv = search.search(st)
        rt, rv = search.search(-st)
        span = ft + rt  # fwd + rvs; PLUS searches backwards only while fwd + rvs + 1 <= limit
        ranks[i] = rank_of[int(st @ st) - 1][span]
        found[i] = (span, rt, fv, rv)
    sum_wv = np.zeros(n)
    sum_w = np.zeros(n)
    used = np.zeros(n, dtype=np.int64)
    for _ in range(n_st):
        best = ranks.min(axis=0)
        todo = (used < el.number_of_sticks_to_use) & (best < 255)
        if not np.any(todo):
            break
        for i in range(n_st):  # every stick tied at the best weight counts, summed in PLUS's order
            g = np.flatnonzero(todo & (ranks[i] == best))
            if len(g) == 0:
                continue
            span, rt, fv, rv = (found[i, k, g] for k in range(4))
            w_fwd = (rt + 1.0) / (span + 1.0)
            value = np.trunc((1.0 - w_fwd) * rv + w_fwd * fv)  # PLUS stores it in the voxel type: truncated
            w = weight_of[best[g]]
            sum_wv[g] += value * w
            sum_w[g] += w
            used[g] += 1
            ranks[i, g] = 255
    ok = sum_w != 0
    out = np.zeros(n, dtype=np.float64)
    out[ok] = np.trunc(sum_wv[ok] / sum_w[ok])
    return out, ok


def _kernel(el: HoleFillingElement) -> np.ndarray:
    size = el.size
    rng = (size - 1) / 2.0
    g = np.arange(size, dtype=np.float64) - rng
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    if el.type == "DISTANCE_WEIGHT_INVERSE":
        d = np.sqrt((xx * xx + yy * yy + zz * zz).astype(np.float32)).astype(np.float64)
        with np.errstate(divide="ignore"):
            k = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
        return k.astype(np.float32).astype(np.float64)
    div = el.stdev * el.stdev * 2.0
    term = (2 * math.pi) ** 1.5 * el.stdev ** 3
    return (np.exp(-((xx * xx + yy * yy + zz * zz) / div)) / term).astype(np.float32).astype(np.float64)


def _fill_kernel(vol: np.ndarray, acc: np.ndarray, filled: np.ndarray, holes: np.ndarray, el: HoleFillingElement
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Kernel hole filling (GAUSSIAN, GAUSSIAN_ACCUMULATION, DISTANCE_WEIGHT_INVERSE, NEAREST_NEIGHBOR) at the
    holes ``holes`` (flat indices into (z, y, x)). Returns (values, success)."""
    from scipy import ndimage as ndi

    size = el.size
    half = (size - 1) // 2
    n = len(holes)
    f = filled.astype(np.float64)
    v = vol.astype(np.float64) * f
    cube = float(size ** 3)
    if el.type == "NEAREST_NEIGHBOR":
        out = np.zeros(n)
        done = np.zeros(n, dtype=bool)
        ok = np.zeros(n, dtype=bool)
        for r in range(1, half + 1):
            cnt = ndi.uniform_filter(f, size=2 * r + 1, mode="constant") * (2 * r + 1) ** 3
            sm = ndi.uniform_filter(v, size=2 * r + 1, mode="constant") * (2 * r + 1) ** 3
            c = np.rint(cnt.reshape(-1)[holes])
            s = sm.reshape(-1)[holes]
            now = ~done & (c > 0)
            out[now] = np.trunc(np.rint(s[now]) / c[now])
            ok[now] = c[now] / cube > el.min_ratio
            done |= now
        out[~ok] = 0
        return out, ok
    k = _kernel(el)
    weight = f * (acc.astype(np.float64) if el.type == "GAUSSIAN_ACCUMULATION" else 1.0)
    num = ndi.correlate(vol.astype(np.float64) * weight, k, mode="constant")
    den = ndi.correlate(weight, k, mode="constant")
    known = ndi.correlate(f, np.ones((size, size, size)), mode="constant")
    d = den.reshape(-1)[holes]
    kn = np.rint(known.reshape(-1)[holes])
    ok = (d != 0) & (kn / cube > el.min_ratio)
    out = np.zeros(n)
    out[ok] = np.trunc(num.reshape(-1)[holes][ok] / d[ok])
    return out, ok


def _box_any(mask: np.ndarray, r: int) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(mask, size=2r+1, mode="constant")`` for a bool array, axis by axis with
    running counts (numpy only: STICK hole filling then does not import scipy, which takes longer than it)."""
    out = mask
    for axis in range(mask.ndim):
        n = out.shape[axis]
        c = np.cumsum(out, axis=axis, dtype=np.int32)
        pad = [(0, 0)] * mask.ndim
        pad[axis] = (1, 0)
        c = np.pad(c, pad)  # c[i] = count of out[:i]
        hi = np.minimum(np.arange(n) + r + 1, n)
        lo = np.maximum(np.arange(n) - r, 0)
        out = np.take(c, hi, axis=axis) > np.take(c, lo, axis=axis)
    return out


def fill_holes(volume: np.ndarray, accumulation: np.ndarray, elements: tuple[HoleFillingElement, ...]
               ) -> tuple[np.ndarray, int]:
    """PLUS hole filling: every voxel with accumulation 0 gets the value of the first element that succeeds.

    Parameters
    ----------
    volume : uint8 (z, y, x) reconstructed voxels.
    accumulation : uint16 (z, y, x); 0 marks a hole.
    elements : tried in order per hole; a hole no element can fill becomes 0.

    Returns
    -------
    filled volume (a new array) and the number of holes that got a value.
    """
    if volume.shape != accumulation.shape:
        raise ValueError(f"volume {volume.shape} and accumulation {accumulation.shape} differ in shape")
    filled = accumulation != 0
    out = np.where(filled, volume, 0).astype(np.uint8)
    if not elements or filled.all():
        return out, 0
    reach = max(max(e.stick_length_limit - 1, 0) if e.type == "STICK" else (e.size - 1) // 2 for e in elements)
    # Only holes with a filled voxel within reach can be filled by any element.
    near = _box_any(filled, reach) if reach > 0 else filled
    holes = np.flatnonzero(near & ~filled)
    if len(holes) == 0:
        return out, 0
    pending = np.ones(len(holes), dtype=bool)
    result = np.zeros(len(holes))
    for el in elements:
        idx = np.flatnonzero(pending)
        if len(idx) == 0:
            break
        if el.type == "STICK":
            vals, ok = _fill_sticks(volume, filled, holes[idx], el)
        else:
            vals, ok = _fill_kernel(volume, accumulation, filled, holes[idx], el)
        result[idx[ok]] = vals[ok]
        pending[idx[ok]] = False
    good = ~pending
    out.reshape(-1)[holes[good]] = np.clip(result[good], 0, 255).astype(np.uint8)
    return out, int(good.sum())
