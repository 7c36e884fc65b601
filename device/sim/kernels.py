"""The simulated scanner's two gather-heavy steps, compiled: the speckle lattice's trilinear sample and the
anatomy's table lookups along the artery.

Both are memory gathers with little arithmetic, which numpy does in many passes over whole frames (``np.interp``
a binary search per sample in float64; the lattice as ``cv2.remap`` per elevational plane, and, for a probe
tilted out of the plane, per band of rows that reach each plane). Here each sample is one pass of scalar code.
On the 2-core machine a frame's (500 x 160 line samples) lattice sample took 7.1-7.6 ms through ``cv2.remap``
and takes 2.2-3.2 ms here; the tables' lookups, about a sixth of a tilted frame's rendering through
``np.interp``, take a fraction of a millisecond (``docs/simulator.md``, *What a frame costs*).

The kernels release the interpreter lock (:func:`device.jit.njit`'s default): training renders row blocks on
two threads.

Functions whose arithmetic uses exp, sin or pow stay in numpy: without Intel's SVML numba calls the scalar
libm for each sample, and numpy's SIMD loops are faster (``SimNeck._reference_coords`` compiled ran at a third
of numpy's speed).
"""

from __future__ import annotations

import numpy as np

from device.jit import njit


@njit
def _lattice_kernel(x, y, z, ox, oy, oz, sx, sy, sz, planes, out_re, out_im):  # type: ignore[no-untyped-def]
    ny, nz, nx = planes.shape[0], planes.shape[1], planes.shape[2]
    one = np.float32(1.0)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            fx = (x[i, j] + ox) * sx
            fy = (y[i, j] + oy) * sy
            fz = (z[i, j] + oz) * sz
            ix = np.floor(fx)
            iy = np.floor(fy)
            iz = np.floor(fz)
            wx = fx - ix
            wy = fy - iy
            wz = fz - iz
            ix0 = int(ix) % nx
            iy0 = int(iy) % ny
            iz0 = int(iz) % nz
            ix1 = (ix0 + 1) % nx
            iy1 = (iy0 + 1) % ny
            iz1 = (iz0 + 1) % nz
            re = np.float32(0.0)
            im = np.float32(0.0)
            for a in range(2):
                py = iy1 if a else iy0
                wa = wy if a else one - wy
                for b in range(2):
                    pz = iz1 if b else iz0
                    wb = wa * (wz if b else one - wz)
                    w0 = wb * (one - wx)
                    w1 = wb * wx
                    re += w0 * planes[py, pz, ix0, 0] + w1 * planes[py, pz, ix1, 0]
                    im += w0 * planes[py, pz, ix0, 1] + w1 * planes[py, pz, ix1, 1]
            # Trilinear interpolation lowers the variance between lattice nodes; normalising by the local weight
            # energy keeps the speckle statistics stationary (no faint lattice pattern).
            energy = ((one - wx) ** 2 + wx * wx) * ((one - wy) ** 2 + wy * wy) * ((one - wz) ** 2 + wz * wz)
            norm = one / np.sqrt(energy)
            out_re[i, j] = re * norm
            out_im[i, j] = im * norm


def sample_lattice(x: np.ndarray, y: np.ndarray, z: np.ndarray, offset: tuple[float, float, float],
                   spacing_mm: tuple[float, float, float], planes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Trilinear, periodic, energy-normalised sample of a complex lattice at tissue points (mm).

    ``planes`` is the lattice as (y, z, x, re/im) float32 (:func:`device.sim.bmode._lattice_planes`); ``x``,
    ``y``, ``z`` arrays of one shape. Returns the real and imaginary parts, float32, of that shape.
    """
    shape = np.shape(x)
    f32 = np.float32

    def grid(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(a, dtype=f32).reshape(-1, shape[-1] if len(shape) else 1))

    gx, gy, gz = grid(x), grid(y), grid(z)
    out_re = np.empty(gx.shape, dtype=f32)
    out_im = np.empty(gx.shape, dtype=f32)
    _lattice_kernel(gx, gy, gz, f32(offset[0]), f32(offset[1]), f32(offset[2]), f32(1.0 / spacing_mm[0]),
                    f32(1.0 / spacing_mm[1]), f32(1.0 / spacing_mm[2]), planes, out_re, out_im)
    return out_re.reshape(shape), out_im.reshape(shape)


@njit
def _uniform_interp_kernel(y, y0, inv_dy, tab, out):  # type: ignore[no-untyped-def]
    top = tab.shape[0] - 1.000001  # the last step's start, less rounding
    for i in range(y.shape[0]):
        f = min(max((np.float64(y[i]) - y0) * inv_dy, 0.0), top)  # clamped, as np.interp is
        k = int(f)
        out[i] = tab[k] + (f - k) * (tab[k + 1] - tab[k])


def interp_uniform(y: np.ndarray, y0: float, dy: float, tables: np.ndarray) -> np.ndarray:
    """Linear interpolation of float64 ``tables`` (k, n), sampled at ``y0 + i * dy``, at every ``y`` (mm).

    ``np.interp`` on a uniform grid (clamped to the end values as np.interp is), without its binary search.
    Returns float32 (k, *y.shape).
    """
    ya = np.asarray(y)
    flat = np.ascontiguousarray(ya.reshape(-1))
    out = np.empty((tables.shape[0], flat.size), dtype=np.float32)
    for t in range(tables.shape[0]):
        _uniform_interp_kernel(flat, float(y0), 1.0 / float(dy), tables[t], out[t])
    return out.reshape((tables.shape[0], *ya.shape))


def warm() -> None:
    """Compile (or load from the cache) both kernels for the scanner's argument types."""
    a = np.zeros((2, 2), dtype=np.float32)
    sample_lattice(a, a, a, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), np.zeros((2, 2, 2, 2), dtype=np.float32))
    interp_uniform(a, 0.0, 1.0, np.zeros((1, 3)))
