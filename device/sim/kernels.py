"""The simulation's compiled steps: the scanner's two gathers (the speckle lattice's trilinear sample and the
anatomy's table lookups along the artery) and the simulated firmware's motor physics (:func:`motor_steps`).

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

import math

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
            if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
                out_re[i, j] = np.nan  # (an index from a NaN would be undefined: memory outside the lattice)
                out_im[i, j] = np.nan
                continue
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
        f = (np.float64(y[i]) - y0) * inv_dy
        if f != f:  # NaN in, NaN out (as np.interp); an index from it would read outside the table
            out[i] = np.nan
            continue
        f = min(max(f, 0.0), top)  # clamped, as np.interp is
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


@njit(nogil=False)
def motor_steps(theta, target, tau, vmax, dt, n):  # type: ignore[no-untyped-def]
    """``n`` physics steps of the six motors toward ``target`` (a new array; compiled: a tick's 4 steps were some
    40 numpy calls on 6-vectors, about 5 % of the simulated firmware's tick).

    First-order lag toward the setpoint; the velocity limit scales the whole vector, so the motors keep to the
    straight line in joint space that the setpoint check walked (``unassemblable``); never overshooting the
    setpoint in one step (a real driver's position loop does not). The same arithmetic, in the same order, as
    the numpy it replaced (``tests/device/test_firmware_contract.py`` compares them). Keeps the interpreter lock
    (microseconds a call, from the firmware's busy thread: :func:`device.jit.njit`).
    """
    th = theta.copy()
    v = np.empty(6)
    for _ in range(n):
        fastest = 0.0
        for i in range(6):
            v[i] = (target[i] - th[i]) / tau
            fastest = max(fastest, abs(v[i]))
        limited = fastest > vmax
        scale = vmax / fastest if limited else 1.0
        for i in range(6):
            step = (v[i] * scale if limited else v[i]) * dt
            err = target[i] - th[i]
            if abs(step) > abs(err):
                step = err
            th[i] = th[i] + step
    return th


def warm() -> None:
    """Compile (or load from the cache) every kernel here for the argument types the simulation passes
    (``scripts/setup.sh`` calls it once after installing)."""
    a = np.zeros((2, 2), dtype=np.float32)
    sample_lattice(a, a, a, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), np.zeros((2, 2, 2, 2), dtype=np.float32))
    interp_uniform(a, 0.0, 1.0, np.zeros((1, 3)))
    motor_steps(np.zeros(6), np.zeros(6), 1.0, 1.0, 0.0, 1)
