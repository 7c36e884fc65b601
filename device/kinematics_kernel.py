"""The tracking path of forward kinematics, compiled: Newton on the six leg closures from a seed pose.

The link reader solves forward kinematics for every telemetry packet (250 a second) and the simulated firmware
for every physics tick and every setpoint it checks; in numpy the tracking path cost about 0.45 ms a solve on the
2-core machine (some 40 calls on 6-vectors, each a few microseconds), about a quarter of a core for the two
together (docs/console.md, *Where the time goes*). Here it is the same arithmetic in scalars, compiled with numba
(:mod:`device.jit`), a few microseconds a solve. The kernels keep the interpreter lock: they are too short
for releasing it to pay (taking it back can wait for another thread's 5 ms switch interval).

It is the arithmetic of ``Kinematics._residuals_jacobian`` (kept in numpy for Levenberg-Marquardt, the robust
path), ``Kinematics.crank_tips`` and ``device.frames.rotation_from_rotvec``, and the 6x6 solve is Gaussian
elimination with partial pivoting, as LAPACK's ``gesv`` that ``np.linalg.solve`` calls: the pose agrees with the
numpy path to rounding (``tests/device/test_kinematics.py`` compares them), well below the 1e-10 mm closure
tolerance.
"""

from __future__ import annotations

import math

import numpy as np

from device.jit import njit


@njit(nogil=False)
def _residuals_jacobian(T, tips, p, L, f, J):  # type: ignore[no-untyped-def]
    """Leg residuals ``(|d|² - L²) / 2L`` into ``f`` and their Jacobian wrt ``(δt, δω)`` into ``J``."""
    for i in range(6):
        px = p[i, 0] * T[0, 0] + p[i, 1] * T[0, 1] + p[i, 2] * T[0, 2]
        py = p[i, 0] * T[1, 0] + p[i, 1] * T[1, 1] + p[i, 2] * T[1, 2]
        pz = p[i, 0] * T[2, 0] + p[i, 1] * T[2, 1] + p[i, 2] * T[2, 2]
        dx = px + T[0, 3] - tips[i, 0]
        dy = py + T[1, 3] - tips[i, 1]
        dz = pz + T[2, 3] - tips[i, 2]
        f[i] = (dx * dx + dy * dy + dz * dz - L * L) / (2.0 * L)
        J[i, 0] = dx / L
        J[i, 1] = dy / L
        J[i, 2] = dz / L
        # lever arm r = p_i in B minus the platform origin, then (r x d) / L
        J[i, 3] = (py * dz - pz * dy) / L
        J[i, 4] = (pz * dx - px * dz) / L
        J[i, 5] = (px * dy - py * dx) / L


@njit(nogil=False)
def _solve6(J, f, step):  # type: ignore[no-untyped-def]
    """``step = -J⁻¹ f`` by Gaussian elimination with partial pivoting; False where a pivot is exactly zero."""
    A = np.empty((6, 7))
    for i in range(6):
        for j in range(6):
            A[i, j] = J[i, j]
        A[i, 6] = -f[i]
    for c in range(6):
        piv = c
        best = abs(A[c, c])
        for i in range(c + 1, 6):
            if abs(A[i, c]) > best:
                best = abs(A[i, c])
                piv = i
        if best == 0.0:
            return False
        if piv != c:
            for j in range(7):
                A[c, j], A[piv, j] = A[piv, j], A[c, j]
        for i in range(c + 1, 6):
            m = A[i, c] / A[c, c]
            if m != 0.0:
                for j in range(c, 7):
                    A[i, j] -= m * A[c, j]
    for i in range(5, -1, -1):
        s = A[i, 6]
        for j in range(i + 1, 6):
            s -= A[i, j] * step[j]
        step[i] = s / A[i, i]
    return True


@njit(nogil=False)
def _retract(T, step):  # type: ignore[no-untyped-def]
    """``T`` moved by the twist ``step``: translation added, rotation ``exp(step[3:]) R`` (Rodrigues)."""
    x, y, z = step[3], step[4], step[5]
    t2 = x * x + y * y + z * z
    theta = math.sqrt(t2)
    if theta < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    Q = np.empty((3, 3))
    Q[0, 0], Q[0, 1], Q[0, 2] = 1.0 + b * (xx - t2), -a * z + b * xy, a * y + b * xz
    Q[1, 0], Q[1, 1], Q[1, 2] = a * z + b * xy, 1.0 + b * (yy - t2), -a * x + b * yz
    Q[2, 0], Q[2, 1], Q[2, 2] = -a * y + b * xz, a * x + b * yz, 1.0 + b * (zz - t2)
    out = T.copy()
    for i in range(3):
        out[i, 3] = T[i, 3] + step[i]
        for j in range(3):
            out[i, j] = Q[i, 0] * T[0, j] + Q[i, 1] * T[1, j] + Q[i, 2] * T[2, j]
    return out


@njit(nogil=False)
def crank_tips(theta, b, r, a):  # type: ignore[no-untyped-def]
    """Crank tip centres in B, (6, 3), for motor angles ``theta`` (``Kinematics.crank_tips``)."""
    tips = np.empty((6, 3))
    for i in range(6):
        c, s = math.cos(theta[i]), math.sin(theta[i])
        for k in range(3):
            tips[i, k] = b[i, k] + a * (c * r[i, k])
        tips[i, 2] += a * s
    return tips


@njit(nogil=False)
def newton(T, tips, p, L, max_iterations, tolerance_mm):  # type: ignore[no-untyped-def]
    """Newton from ``T`` on the closures of the legs ending at ``tips``: ``(T, f, J, iterations)``.

    Stops at ``max_iterations``, when every residual is below ``tolerance_mm``, or where a step cannot be taken
    (a singular Jacobian, a step that is not finite or over 50 mm: diverging, left to Levenberg-Marquardt).
    """
    f = np.empty(6)
    J = np.empty((6, 6))
    step = np.empty(6)
    _residuals_jacobian(T, tips, p, L, f, J)
    it = 0
    while it < max_iterations:
        worst = 0.0
        for i in range(6):
            worst = max(worst, abs(f[i]))
        if worst < tolerance_mm:
            break
        if not _solve6(J, f, step):
            break
        big = 0.0
        finite = True
        for i in range(6):
            if not math.isfinite(step[i]):
                finite = False
            big = max(big, abs(step[i]))
        if not finite or big > 50.0:
            break
        T = _retract(T, step)
        _residuals_jacobian(T, tips, p, L, f, J)
        it += 1
    return T, f, J, it


@njit(nogil=False)
def condition(J, platform_radius_mm):  # type: ignore[no-untyped-def]
    """Condition number of ``J`` with its rotation columns scaled by the platform radius (``Kinematics._condition``).

    The singular values come from LAPACK's ``gesdd``, as ``np.linalg.svd`` computes them.
    """
    Js = J.copy()
    for i in range(6):
        for j in range(3, 6):
            Js[i, j] /= platform_radius_mm
    s = np.linalg.svd(Js)[1]
    return s[0] / s[-1] if s[-1] > 0 else math.inf


_warm = False


def warm() -> None:
    """Load (or compile) every kernel now, once per process: ``Kinematics()`` calls it.

    The first call of a numba function loads its machine code from the cache (or compiles it, seconds on a new
    machine), holding the interpreter lock meanwhile. Done where a ``Kinematics`` is made, that happens before a
    link starts; done in the link reader's first packet it stalled every thread of the console and the device's
    watchdog saw the host silent (HELLO_NEEDED, then "no telemetry for 100 ms").
    """
    global _warm
    if _warm:
        return
    T = np.eye(4)
    T[2, 3] = 1.0
    p = np.zeros((6, 3))
    p[:, 0] = 1.0
    tips = crank_tips(np.zeros(6), np.zeros((6, 3)), p, 1.0)
    newton(T, tips, p, 1.0, 1, 1e-10)
    condition(np.eye(6), 1.0)
    _warm = True
