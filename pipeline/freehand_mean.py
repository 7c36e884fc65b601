"""LINEAR MEAN pasting and compounding of one frame: PLUS's insertion loop, compiled with numba.

For every pixel of the clip window in PLUS's order (rows, then columns) that is inside the fan and not below the
rejection threshold, the kernel computes its voxel position (18.14 fixed point for FULL, double otherwise, in
the order of PLUS's sums), skips it when the rounded position or its 8 trilinear corners leave the grid,
computes the 8 weights as PLUS rounds them and inserts them. The same arithmetic, vectorised, is in
:mod:`pipeline.freehand_paste` and :mod:`pipeline.freehand_compound` (the other modes use it; the tests compare).

PLUS (``vtkPlusPasteSliceIntoVolume``, trilinear, ``MEAN``) spreads every pixel over the 8 voxels around its
position, corner after corner (from the last to the first), pixel after pixel, and each insertion rounds the
voxel's running mean, so the insertions must be applied one by one in that order:

* FULL (18.14 fixed point): ``r = 64 acc`` (``fixed(acc / 256)``, exact), ``s = f + r``,
  ``q = rint((f in + r out) / s * 16384)``, ``out = (q + 2^13) >> 14``, ``acc = (256 s + 2^13) >> 14``
  (65535 when ``256 s >= 65535 * 2^14``);
* PARTIAL / NONE (double): ``r = acc / 256``, ``s = f + r``, ``out = Round((f in + r out) / s)``,
  ``acc = Round(256 s)`` (65535 when ``256 s >= 65535``), ``Round`` being igsioMath's (add 1.5 * 2^36 + 0.5,
  truncate).

A corner of weight 0 is no insertion. An insertion of the value the voxel already holds leaves the value as it
is (the weighted mean of equal values, also after these roundings), so only its accumulation is computed: on
PLUS's Nwire phantom 99 % of the insertions are dark pixels into empty voxels.

numpy cannot run this loop fast: every insertion depends on the voxel's previous one (84 M and 188 M
insertions in the two slowest PLUS configurations, see ``docs/interop.md``). The kernel is compiled once per
machine and cached (:mod:`device.jit`: in ``__pycache__`` beside this file, or numba's user cache directory, or
``NUMBA_CACHE_DIR``; compiling both kernels takes about 3 s of CPU, loading them from the cache about 0.1 s
beside numba's import); where no cache location is writable they are compiled in every process that uses them
instead, never refused.

``tests/pipeline/test_freehand.py`` (against a loop-by-loop transcription of PLUS) and
``tests/pipeline/test_plus_reference.py`` (against the plain numpy path on PLUS's own frames) check that the
volume and accumulation are identical.
"""

from __future__ import annotations

import numpy as np

from device.jit import njit
from pipeline.freehand_arith import ACC_MAX, MAGIC, fix


@njit
def _corner_offsets(dx: int, dy: int) -> np.ndarray:
    """Flat voxel offsets of the 8 corners in PLUS's order, from the last (x+1, y+1, z+1) to the first; corner
    ``j`` has x = bit 2, y = bit 1, z = bit 0."""
    off = np.empty(8, dtype=np.int64)
    for c in range(8):
        j = 7 - c
        off[c] = ((j & 1) * np.int64(dy) + ((j >> 1) & 1)) * dx + ((j >> 2) & 1)
    return off


@njit
def _paste_fixed(out: np.ndarray, acc: np.ndarray, values: np.ndarray, keep: np.ndarray, threshold: float,
                 u0: int, v0: int, fm: np.ndarray, dx: int, dy: int, dz: int) -> int:
    """FULL: the kept pixels of the window ``values`` (rows, cols; its first pixel is (u0, v0)), in PLUS's
    order, with PLUS's 18.14 fixed-point positions ``fm`` (3, 4) and weights. Returns the insertions made."""
    rows, cols = values.shape
    one = np.int64(16384)
    acc_max = np.int64(ACC_MAX) << 14
    inserted = 0
    off = _corner_offsets(dx, dy)
    w = np.empty(8, dtype=np.int64)
    for jv in range(rows):
        v = np.int64(v0 + jv)
        qx = fm[0, 3] + v * fm[0, 1]
        qy = fm[1, 3] + v * fm[1, 1]
        qz = fm[2, 3] + v * fm[2, 1]
        for ju in range(cols):
            vin = np.int64(values[jv, ju])
            if not keep[jv, ju] or not vin >= threshold:
                continue
            u = np.int64(u0 + ju)
            px = qx + u * fm[0, 0]
            py = qy + u * fm[1, 0]
            pz = qz + u * fm[2, 0]
            # the rounded position must lie in the grid (vtkUltraFindExtent), then all 8 corners
            nx, ny, nz = (px + 8192) >> 14, (py + 8192) >> 14, (pz + 8192) >> 14
            if nx < 0 or nx >= dx or ny < 0 or ny >= dy or nz < 0 or nz >= dz:
                continue
            ix, iy, iz = px >> 14, py >> 14, pz >> 14
            fx, fy, fz = px & (one - 1), py & (one - 1), pz & (one - 1)
            if ix < 0 or iy < 0 or iz < 0 or ix + (fx != 0) >= dx or iy + (fy != 0) >= dy or iz + (fz != 0) >= dz:
                continue
            gx, gy, gz = one - fx, one - fy, one - fz
            yz0 = (gy * gz + 8192) >> 14  # the (y, z) factors of the corners: r r, r f, f r, f f
            yz1 = (gy * fz + 8192) >> 14
            yz2 = (fy * gz + 8192) >> 14
            yz3 = (fy * fz + 8192) >> 14
            w[0], w[1], w[2], w[3] = fx * yz3, fx * yz2, fx * yz1, fx * yz0
            w[4], w[5], w[6], w[7] = gx * yz3, gx * yz2, gx * yz1, gx * yz0
            b = (iz * dy + iy) * dx + ix
            for c in range(8):
                f = (w[c] + 8192) >> 14
                if f == 0:  # a zero weight is no insertion
                    continue
                k = b + off[c]
                o = np.int64(out[k])
                r = np.int64(acc[k]) * 64  # fixed(acc / 256), exact
                s = f + r
                if vin != o:  # else the mean stays o exactly
                    q = np.int64(np.rint(np.float64(f * vin + r * o) / np.float64(s) * 16384.0))
                    out[k] = np.uint8(((q + 8192) >> 14) & 0xFF)
                s256 = s * 256
                acc[k] = np.uint16(((s256 + 8192) >> 14) if s256 < acc_max else ACC_MAX)
                inserted += 1
    return inserted


@njit
def _paste_double(out: np.ndarray, acc: np.ndarray, values: np.ndarray, keep: np.ndarray, threshold: float,
                  u0: int, v0: int, m: np.ndarray, partial: bool, dx: int, dy: int, dz: int) -> int:
    """PARTIAL / NONE: as :func:`_paste_fixed` in double precision (``m`` (3, 4) pixel to voxel), positions
    summed in PLUS's order for each (PARTIAL: ``(m3 + v m1) + u m0``; NONE: ``(m0 u + m1 v) + m3``, whose
    ``+ m2 * 0`` term changes no position) and igsioMath's Round/Floor."""
    rows, cols = values.shape
    inserted = 0
    off = _corner_offsets(dx, dy)
    w = np.empty(8, dtype=np.float64)
    for jv in range(rows):
        v = np.float64(v0 + jv)
        for ju in range(cols):
            vin = np.int64(values[jv, ju])
            if not keep[jv, ju] or not vin >= threshold:
                continue
            u = np.float64(u0 + ju)
            if partial:
                px = (m[0, 3] + v * m[0, 1]) + u * m[0, 0]
                py = (m[1, 3] + v * m[1, 1]) + u * m[1, 0]
                pz = (m[2, 3] + v * m[2, 1]) + u * m[2, 0]
            else:
                px = (m[0, 0] * u + m[0, 1] * v) + m[0, 3]
                py = (m[1, 0] * u + m[1, 1] * v) + m[1, 3]
                pz = (m[2, 0] * u + m[2, 1] * v) + m[2, 3]
            nx = np.floor(px + (MAGIC + 0.5)) - MAGIC
            ny = np.floor(py + (MAGIC + 0.5)) - MAGIC
            nz = np.floor(pz + (MAGIC + 0.5)) - MAGIC
            if nx < 0 or nx >= dx or ny < 0 or ny >= dy or nz < 0 or nz >= dz:
                continue
            lx = np.floor(px + MAGIC) - MAGIC
            ly = np.floor(py + MAGIC) - MAGIC
            lz = np.floor(pz + MAGIC) - MAGIC
            fx, fy, fz = px - lx, py - ly, pz - lz
            ix, iy, iz = np.int64(lx), np.int64(ly), np.int64(lz)
            if ix < 0 or iy < 0 or iz < 0 or ix + (fx != 0) >= dx or iy + (fy != 0) >= dy or iz + (fz != 0) >= dz:
                continue
            gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
            yz0, yz1, yz2, yz3 = gy * gz, gy * fz, fy * gz, fy * fz
            w[0], w[1], w[2], w[3] = fx * yz3, fx * yz2, fx * yz1, fx * yz0
            w[4], w[5], w[6], w[7] = gx * yz3, gx * yz2, gx * yz1, gx * yz0
            b = (iz * dy + iy) * dx + ix
            for c in range(8):
                f = w[c]
                if f == 0.0:  # a zero weight is no insertion
                    continue
                k = b + off[c]
                o = np.int64(out[k])
                r = np.float64(acc[k]) / 256.0
                s = f + r
                if vin != o:  # else the mean stays o exactly
                    y = np.floor((f * np.float64(vin) + r * np.float64(o)) / s + (MAGIC + 0.5)) - MAGIC
                    out[k] = np.uint8(np.int64(y) & 0xFF)
                s256 = s * 256.0
                if s256 < ACC_MAX:
                    acc[k] = np.uint16(np.int64(np.floor(s256 + (MAGIC + 0.5)) - MAGIC))
                else:
                    acc[k] = np.uint16(ACC_MAX)
                inserted += 1
    return inserted


def paste_linear_mean(out: np.ndarray, acc: np.ndarray, values: np.ndarray, keep: np.ndarray,
                      threshold: float | None, u0: int, v0: int, voxel_from_pixel: np.ndarray, optimization: str,
                      dims: tuple[int, int, int]) -> int:
    """Paste one frame's window with LINEAR MEAN into the flat ``out`` (uint8) and ``acc`` (uint16), in place.

    Parameters
    ----------
    values : uint8 (rows, cols), the clip window of the frame; its pixel (0, 0) is the frame's (u0, v0).
    keep : bool (rows, cols), the pixels inside the fan (all True without one).
    threshold : PLUS's PixelRejectionThreshold (pixels below it are left out), or None.
    voxel_from_pixel : (4, 4) pixel (u, v, 0, 1) to voxel coordinates.
    optimization : FULL (18.14 fixed point), PARTIAL or NONE (double).
    dims : grid (x, y, z).

    Returns the number of insertions (corners of weight > 0).
    """
    values = np.ascontiguousarray(values, dtype=np.uint8)
    keep = np.ascontiguousarray(keep, dtype=np.bool_)
    thr = -np.inf if threshold is None else float(threshold)
    dx, dy, dz = (int(d) for d in dims)
    m = np.ascontiguousarray(voxel_from_pixel[:3, :], dtype=np.float64)
    if optimization == "FULL":
        fm = fix(m)  # PLUS's fixed(): each entry to the nearest 1/16384
        return int(_paste_fixed(out, acc, values, keep, thr, int(u0), int(v0), fm, dx, dy, dz))
    return int(_paste_double(out, acc, values, keep, thr, int(u0), int(v0), m, optimization == "PARTIAL",
                             dx, dy, dz))
