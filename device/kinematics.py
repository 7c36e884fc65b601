"""Kinematics of the 6-RSU parallel mechanism that carries the probe.

Six motors on the static platform turn cranks about axes tangential to the motor circle; a rod with a
spherical joint at the crank tip and a universal joint at the moving platform closes each leg, so each leg
imposes one constraint: the distance from crank tip to platform joint equals the rod length. Frames, units and
names are those of ``device.frames``.

Leg i (0-5): the motor axis passes through ``b_i = R_b (cos φ_i, sin φ_i, 0)`` in B, tangential to the motor
circle; the crank tip is ``c_i(θ) = b_i + a (cos θ r̂_i + sin θ ẑ)`` with ``r̂_i`` the outward radial unit
vector (``θ = 0``: crank horizontal and pointing outward, ``θ > 0``: tip toward the patient). The platform
joint is ``p_i = R_p (cos ψ_i, sin ψ_i, 0)`` in P. Leg closure: ``|base_from_platform · p_i - c_i(θ_i)| = L``.

Inverse kinematics is closed form per leg: ``A cos θ + B sin θ = C`` with, for ``d = p_i^B - b_i``,
``A = 2a d·r̂``, ``B = 2a d·ẑ``, ``C = |d|² + a² - L²``; one of its two roots (the crank "elbow" branch of
the home pose) is kept. Forward kinematics is a Levenberg-Marquardt solve of the six closure residuals, seeded
by the previous pose, with the IMU orientation as a weighted prior that picks the assembly mode and is then
released by Newton polishing, so the answer is exactly consistent with the motor angles.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from device import frames, kinematics_kernel
from device.base import ForwardKinematicsError, SingularPoseError, UnreachablePoseError
from device.frames import Array

log = logging.getLogger(__name__)
_EYE3 = np.eye(3)

N_LEGS = 6


def paired_angles_deg(centres_deg: tuple[float, float, float], half_spacing_deg: float) -> tuple[float, ...]:
    """Six angular positions: three pairs at ``centre ∓ half_spacing``, in leg order."""
    out: list[float] = []
    for c in centres_deg:
        out += [c - half_spacing_deg, c + half_spacing_deg]
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class Geometry:
    """Dimensions of the 6-RSU mechanism (mm, degrees where the name says so).

    The default reaches ±25 mm along ``y_E``, ±10 mm along ``x_E`` and ``z_E`` and ±10° about every axis
    from home, in combination (verified in ``tests/device/test_kinematics.py``).
    """

    base_radius_mm: float = 60.0
    """Distance of each motor axis from the centre of the static platform."""
    platform_radius_mm: float = 40.0
    """Distance of each platform joint from the centre of the moving platform."""
    base_angles_deg: tuple[float, ...] = paired_angles_deg((90.0, 210.0, 330.0), 20.0)
    """Angular position of each motor about ``z_B``, from ``x_B``, leg order."""
    platform_angles_deg: tuple[float, ...] = paired_angles_deg((90.0, 210.0, 330.0), 45.0)
    """Angular position of each platform joint about ``z_P``, from ``x_P``, leg order."""
    crank_mm: float = 40.0
    rod_mm: float = 115.0
    home_height_mm: float = 100.0
    """``z_B`` of the platform frame's origin at home."""
    probe_length_mm: float = 60.0
    """From the platform frame's origin to the probe tip along ``z_P`` (``platform_from_probe``)."""
    motor_min_rad: float = math.radians(-80.0)
    motor_max_rad: float = math.radians(80.0)
    min_transmission_deg: float = 15.0
    """Smallest angle allowed between the crank and the rod (0° and 180° are the serial singularities)."""
    max_joint_deflection_deg: float = 50.0
    """Largest angle allowed between a rod and its home direction, seen from the moving platform: the
    universal joints are mounted along the home rod direction and have this range."""

    def __post_init__(self) -> None:
        for name in ("base_radius_mm", "platform_radius_mm", "crank_mm", "rod_mm", "home_height_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Geometry.{name} must be a positive length in mm, got {v!r}")
        if not (math.isfinite(self.probe_length_mm) and self.probe_length_mm >= 0):
            raise ValueError(f"Geometry.probe_length_mm must be >= 0 mm, got {self.probe_length_mm!r}")
        for name in ("base_angles_deg", "platform_angles_deg"):
            v = getattr(self, name)
            if len(v) != N_LEGS or not all(math.isfinite(x) for x in v):
                raise ValueError(f"Geometry.{name} needs {N_LEGS} finite angles in degrees, got {v!r}")
        if not self.motor_min_rad < self.motor_max_rad:
            raise ValueError(
                f"Geometry.motor_min_rad ({self.motor_min_rad}) must be below motor_max_rad "
                f"({self.motor_max_rad})"
            )
        if not 0 <= self.min_transmission_deg < 90:
            raise ValueError(
                f"Geometry.min_transmission_deg must be in [0, 90), got {self.min_transmission_deg}"
            )
        if not 0 < self.max_joint_deflection_deg <= 90:
            raise ValueError(
                f"Geometry.max_joint_deflection_deg must be in (0, 90], got {self.max_joint_deflection_deg}"
            )
        if self.rod_mm <= self.crank_mm:
            raise ValueError(
                f"Geometry.rod_mm ({self.rod_mm}) must be longer than crank_mm ({self.crank_mm})"
            )


@dataclass(frozen=True, kw_only=True)
class FKConfig:
    """Settings of the forward-kinematics solve."""

    max_iterations: int = 100
    """Levenberg-Marquardt iterations at most (the robust path)."""
    fast_iterations: int = 6
    """Newton iterations tried from the seed first (the tracking path)."""
    imu_gate_rad: float = 0.15
    """A fast-path solution further than this from the IMU orientation is redone by the robust path."""
    tolerance_mm: float = 1e-10
    """Converged when every leg-closure residual is below this (mm)."""
    imu_weight_mm_per_rad: float = 2.0
    """Weight of the IMU orientation prior: mm of leg residual worth one radian of disagreement."""
    condition_warn: float = 200.0
    """Jacobian condition number above which a pose is reported near-singular (``FKResult.near_singular``)."""
    condition_max: float = 1e5
    """Above this the pose is treated as singular and ``SingularPoseError`` is raised."""
    max_residual_mm: float = 1e-6
    """A solution whose leg residual stays above this after polishing is rejected."""

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError(f"FKConfig.max_iterations must be >= 1, got {self.max_iterations}")
        if not self.tolerance_mm > 0:
            raise ValueError(f"FKConfig.tolerance_mm must be > 0, got {self.tolerance_mm}")
        if not self.imu_weight_mm_per_rad >= 0:
            raise ValueError(f"FKConfig.imu_weight_mm_per_rad must be >= 0, got {self.imu_weight_mm_per_rad}")
        if not 1 < self.condition_warn < self.condition_max:
            raise ValueError("FKConfig needs 1 < condition_warn < condition_max")
        if not self.max_residual_mm > self.tolerance_mm:
            raise ValueError("FKConfig.max_residual_mm must exceed tolerance_mm")


@dataclass(frozen=True, kw_only=True, eq=False)
class FKResult:
    """Forward-kinematics solution: the pose, how well it closes the legs, and how well it is conditioned."""

    base_from_platform: Array
    base_from_probe: Array
    residual_mm: float
    """Largest leg-closure error at the solution."""
    iterations: int
    condition: float
    """Condition number of the leg Jacobian (rotation columns scaled by the platform radius)."""
    near_singular: bool = False
    imu_disagreement_rad: float | None = None
    """Angle between the solved orientation and the IMU's, where an IMU reading was given."""


@dataclass(frozen=True, kw_only=True, eq=False)
class IKResult:
    motor_angles_rad: Array
    transmission_deg: Array
    """Angle between crank and rod per leg (90° is best, 0° / 180° singular)."""
    joint_deflection_deg: Array
    """Angle between each rod and its home direction, seen from the platform (0 at home)."""


@dataclass(eq=False)
class _Cache:
    fk_seed: Array = field(default_factory=lambda: np.eye(4))
    near_singular: bool = False  # so that entering a near-singular region warns once, not per sample


class Kinematics:
    """Inverse and forward kinematics of one ``Geometry``. Stateless but for the last FK pose (the seed)."""

    def __init__(self, geometry: Geometry | None = None, fk: FKConfig | None = None) -> None:
        self.geometry = geometry or Geometry()
        self.fk_config = fk or FKConfig()
        g = self.geometry
        phi = np.radians(np.asarray(g.base_angles_deg, dtype=np.float64))
        psi = np.radians(np.asarray(g.platform_angles_deg, dtype=np.float64))
        self._b = np.stack([g.base_radius_mm * np.cos(phi), g.base_radius_mm * np.sin(phi), np.zeros(6)], 1)
        self._r = np.stack([np.cos(phi), np.sin(phi), np.zeros(6)], 1)
        self._p = np.stack(
            [g.platform_radius_mm * np.cos(psi), g.platform_radius_mm * np.sin(psi), np.zeros(6)], 1
        )
        self._a = g.crank_mm
        self._L = g.rod_mm
        self._cos_tx_max = math.cos(math.radians(g.min_transmission_deg))
        self._cos_defl_max = math.cos(math.radians(g.max_joint_deflection_deg))
        self._home_rod_p: Array | None = None  # unit rod directions in P at home, set below
        self.platform_from_probe = frames.platform_from_probe(g.probe_length_mm)
        self.probe_from_platform = frames.invert(self.platform_from_probe)
        self.home_base_from_platform = frames.translation(0.0, 0.0, g.home_height_mm)
        self.home_base_from_probe = self.home_base_from_platform @ self.platform_from_probe
        # The elbow branch of each leg is the one the home pose uses; branches only meet at a singularity.
        self._branch = np.ones(6)
        try:
            A, B, C = self._abc(self.platform_joints_base(self.home_base_from_platform))
            rho = np.hypot(A, B)
            if np.any(np.abs(C) >= rho):
                raise UnreachablePoseError("the rods cannot reach the home pose")
            base = np.arctan2(B, A)
            off = np.arccos(C / rho)
            plus, minus = _wrap(base + off), _wrap(base - off)
            self._branch = np.where(np.abs(plus) <= np.abs(minus), 1.0, -1.0)
            self.home_motor_angles_rad = self.inverse(self.home_base_from_platform)
            home_rod = self.platform_joints_base(self.home_base_from_platform) - self.crank_tips(
                self.home_motor_angles_rad
            )
            self._home_rod_p = home_rod / self._L
        except UnreachablePoseError as exc:
            raise ValueError(
                f"Geometry has an unreachable home pose ({exc}); change home_height_mm, rod_mm or crank_mm"
            ) from exc
        self._cache = _Cache(fk_seed=self.home_base_from_platform.copy())
        kinematics_kernel.warm()  # before any link starts (device/kinematics_kernel.py)

    # ------------------------------------------------------------------------------------------ helpers
    def platform_joints_base(self, base_from_platform: Array) -> Array:
        """Platform joint centres in B, (6, 3)."""
        return self._p @ base_from_platform[:3, :3].T + base_from_platform[:3, 3]

    def crank_tips(self, motor_angles_rad: ArrayLike) -> Array:
        """Crank tip (spherical joint) centres in B, (6, 3)."""
        th = np.asarray(motor_angles_rad, dtype=np.float64)
        c, s = np.cos(th), np.sin(th)
        tips = self._b + self._a * (c[:, None] * self._r)
        tips[:, 2] += self._a * s
        return tips

    def _abc(self, platform_joints_b: Array) -> tuple[Array, Array, Array]:
        """Coefficients of ``A cos θ + B sin θ = C`` per leg for platform joints at ``platform_joints_b``."""
        d = platform_joints_b - self._b
        A = 2.0 * self._a * np.einsum("ij,ij->i", d, self._r)
        B = 2.0 * self._a * d[:, 2]
        C = np.einsum("ij,ij->i", d, d) + self._a**2 - self._L**2
        return A, B, C

    # ------------------------------------------------------------------------------------------ inverse
    def inverse(self, base_from_platform: ArrayLike) -> Array:
        """Motor angles (6,) in rad that put the platform at ``base_from_platform``.

        Raises ``UnreachablePoseError`` naming the first leg that cannot make it and why (rod too short or
        too long, motor range, crank and rod too close to aligned, universal joint out of range).
        """
        return self.inverse_detail(base_from_platform).motor_angles_rad

    def inverse_probe(self, base_from_probe: ArrayLike) -> Array:
        """Motor angles (6,) for a probe-end pose ``base_from_probe``."""
        return self.inverse(np.asarray(base_from_probe, dtype=np.float64) @ self.probe_from_platform)

    def inverse_detail(self, base_from_platform: ArrayLike) -> IKResult:
        T = np.asarray(base_from_platform, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise UnreachablePoseError(
                f"pose must be a finite 4x4 transform, got shape {T.shape}", reason="bad pose"
            )
        g = self.geometry
        pj = self.platform_joints_base(T)
        d = pj - self._b
        A, B, C = self._abc(pj)
        rho = np.hypot(A, B)
        ratio = C / np.maximum(rho, 1e-300)
        bad = np.abs(ratio) > 1.0
        if bad.any():
            i = int(np.argmax(bad))
            dist = float(np.linalg.norm(d[i]))
            what = "too far from" if C[i] > 0 else "too close to"
            raise UnreachablePoseError(
                f"leg {i}: platform joint is {what} its motor for the rod ({dist:.1f} mm from the motor axis "
                f"centre; crank {self._a:g} mm, rod {self._L:g} mm); move the pose back toward home",
                leg=i,
                reason="rod cannot reach",
            )
        theta = _wrap(np.arctan2(B, A) + self._branch * np.arccos(ratio))
        out_of_range = (theta < g.motor_min_rad) | (theta > g.motor_max_rad)
        if out_of_range.any():
            i = int(np.argmax(out_of_range))
            raise UnreachablePoseError(
                f"leg {i}: needs motor angle {math.degrees(theta[i]):.1f}°, outside its range "
                f"[{math.degrees(g.motor_min_rad):.1f}°, {math.degrees(g.motor_max_rad):.1f}°]",
                leg=i,
                reason="motor limit",
            )
        tips = self.crank_tips(theta)
        rod = pj - tips
        crank = tips - self._b
        cos_tx = np.einsum("ij,ij->i", rod, crank) / (self._L * self._a)
        near_aligned = np.abs(cos_tx) > self._cos_tx_max
        if near_aligned.any():
            i = int(np.argmax(near_aligned))
            ang = math.degrees(math.acos(min(1.0, abs(float(cos_tx[i])))))
            raise UnreachablePoseError(
                f"leg {i}: crank and rod within {ang:.1f}° of aligned (limit {g.min_transmission_deg:g}°): "
                "too close to a singular configuration",
                leg=i,
                reason="near singular",
            )
        if self._home_rod_p is None:
            cos_defl = np.ones(6)
        else:
            rod_p = rod @ T[:3, :3]  # rod directions in P
            cos_defl = np.einsum("ij,ij->i", rod_p, self._home_rod_p) / self._L
        deflected = cos_defl < self._cos_defl_max
        if deflected.any():
            i = int(np.argmax(deflected))
            ang = math.degrees(math.acos(max(-1.0, min(1.0, float(cos_defl[i])))))
            raise UnreachablePoseError(
                f"leg {i}: rod turned {ang:.1f}° from its home direction at the platform joint, beyond the "
                f"joint range of {g.max_joint_deflection_deg:g}°",
                leg=i,
                reason="joint range",
            )
        return IKResult(
            motor_angles_rad=theta,
            transmission_deg=np.degrees(np.arccos(np.clip(cos_tx, -1.0, 1.0))),
            joint_deflection_deg=np.degrees(np.arccos(np.clip(cos_defl, -1.0, 1.0))),
        )

    def reachable(self, base_from_probe: ArrayLike) -> bool:
        try:
            self.inverse_probe(base_from_probe)
        except UnreachablePoseError:
            return False
        return True

    # ------------------------------------------------------------------------------------------ forward
    def _residuals_jacobian(self, T: Array, tips: Array) -> tuple[Array, Array]:
        """Leg residuals (|d|² - L²)/(2L) ≈ |d| - L (mm), and their Jacobian wrt (δt, δω)."""
        pj = self.platform_joints_base(T)
        d = pj - tips
        f = (np.einsum("ij,ij->i", d, d) - self._L**2) / (2.0 * self._L)
        J = np.empty((6, 6))
        J[:, :3] = d / self._L
        r = pj - T[:3, 3]  # lever arms; the cross product r x d written out (np.cross costs 40 µs here)
        J[:, 3] = r[:, 1] * d[:, 2] - r[:, 2] * d[:, 1]
        J[:, 4] = r[:, 2] * d[:, 0] - r[:, 0] * d[:, 2]
        J[:, 5] = r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]
        J[:, 3:] /= self._L
        return f, J

    def jacobian(self, base_from_platform: ArrayLike, motor_angles_rad: ArrayLike | None = None) -> Array:
        """6x6 Jacobian of the leg-closure residuals wrt the platform twist (δt in mm, δω in rad)."""
        T = np.asarray(base_from_platform, dtype=np.float64)
        th = self.inverse(T) if motor_angles_rad is None else np.asarray(motor_angles_rad, dtype=np.float64)
        return self._residuals_jacobian(T, self.crank_tips(th))[1]

    def condition(self, base_from_platform: ArrayLike, motor_angles_rad: ArrayLike | None = None) -> float:
        """Condition number of the leg Jacobian with rotation columns scaled by the platform radius."""
        J = self.jacobian(base_from_platform, motor_angles_rad).copy()
        return self._condition(J)

    def _condition(self, J: Array) -> float:
        return float(kinematics_kernel.condition(np.ascontiguousarray(J, dtype=np.float64),
                                                 float(self.geometry.platform_radius_mm)))

    def forward(
        self,
        motor_angles_rad: ArrayLike,
        *,
        imu_quat_xyzw: ArrayLike | None = None,
        seed_base_from_platform: ArrayLike | None = None,
    ) -> FKResult:
        """Platform pose from the six motor angles.

        Parameters
        ----------
        motor_angles_rad : (6,) measured motor angles, rad.
        imu_quat_xyzw : (4,) optional IMU orientation of P in B, scalar last; used to seed the rotation and
            as a weighted prior while converging, then released so the result closes the legs exactly.
        seed_base_from_platform : (4, 4) optional seed; default the last solution (home at first).

        Raises ``ForwardKinematicsError`` when the solve does not converge and ``SingularPoseError`` when the
        leg Jacobian's condition number exceeds ``FKConfig.condition_max``.
        """
        cfg = self.fk_config
        th = np.asarray(motor_angles_rad, dtype=np.float64)
        if th.shape != (6,) or not np.all(np.isfinite(th)):
            raise ForwardKinematicsError(f"need 6 finite motor angles, got {th!r}")
        tips = kinematics_kernel.crank_tips(np.ascontiguousarray(th), self._b, self._r, float(self._a))
        T = (
            self._cache.fk_seed.copy()
            if seed_base_from_platform is None
            else np.array(seed_base_from_platform, dtype=np.float64)
        )
        R_imu = None if imu_quat_xyzw is None else frames.rotation_from_quat(imu_quat_xyzw)
        # Fast path (tracking): Newton from the seed, kept if it closes the legs and agrees with the IMU.
        T1, f, J, it = self._newton(T, tips, cfg.fast_iterations)
        ok = float(np.max(np.abs(f))) < cfg.tolerance_mm
        if ok and R_imu is not None:
            ok = frames.rotation_angle(T1[:3, :3] @ R_imu.T) < cfg.imu_gate_rad
        if ok:
            T = T1
        else:
            # Robust path: Levenberg-Marquardt with the IMU orientation as seed and prior, then Newton
            # on the closure alone so IMU noise does not bias the pose.
            if R_imu is not None:
                T[:3, :3] = R_imu
            T, it_lm = self._levenberg_marquardt(T, tips, R_imu)
            T, f, J, it_n = self._newton(T, tips, 8)
            it += it_lm + it_n
        residual = float(np.max(np.abs(f)))
        if not residual <= cfg.max_residual_mm:
            raise ForwardKinematicsError(
                f"forward kinematics did not converge (leg residual {residual:.3g} mm after {it} iterations) "
                f"for motor angles {np.round(np.degrees(th), 3).tolist()}°; the angles may be corrupt or the "
                "mechanism outside its workspace"
            )
        cond = self._condition(J)
        if not cond <= cfg.condition_max:
            raise SingularPoseError(
                f"the mechanism is at a singular configuration (Jacobian condition {cond:.3g}); its pose is "
                "not "
                "determined by the motor angles there: move back toward home"
            )
        near = cond > cfg.condition_warn
        if near and not self._cache.near_singular:
            log.warning("pose near a singular configuration: Jacobian condition %.1f", cond)
        elif near:
            log.debug("still near a singular configuration: Jacobian condition %.1f", cond)
        self._cache.near_singular = near
        disagreement = None
        if R_imu is not None:
            disagreement = frames.rotation_angle(T[:3, :3] @ R_imu.T)
        # Re-orthonormalise when repeated small-angle retractions (~1e-16 each) have drifted measurably.
        R = T[:3, :3]
        if float(np.max(np.abs(R.T @ R - _EYE3))) > 1e-12:
            U, _, Vt = np.linalg.svd(R)
            T[:3, :3] = U @ Vt
        self._cache.fk_seed = T.copy()
        return FKResult(
            base_from_platform=T,
            base_from_probe=T @ self.platform_from_probe,
            residual_mm=residual,
            iterations=it,
            condition=cond,
            near_singular=near,
            imu_disagreement_rad=disagreement,
        )

    def _newton(self, T: Array, tips: Array, max_iterations: int) -> tuple[Array, Array, Array, int]:
        """Newton on the leg closures from ``T`` (compiled: ``device.kinematics_kernel.newton``)."""
        T, f, J, it = kinematics_kernel.newton(
            np.ascontiguousarray(T, dtype=np.float64), tips, self._p, float(self._L), int(max_iterations),
            float(self.fk_config.tolerance_mm),
        )
        return T, f, J, int(it)

    def _levenberg_marquardt(self, T: Array, tips: Array, R_imu: Array | None) -> tuple[Array, int]:
        cfg = self.fk_config
        w = cfg.imu_weight_mm_per_rad if R_imu is not None else 0.0
        lam = 1e-3
        f, J = self._residuals_jacobian(T, tips)
        cost = self._cost(f, T, R_imu, w)
        it = 0
        while it < cfg.max_iterations:
            it += 1
            JtJ = J.T @ J
            g = J.T @ f
            if R_imu is not None and w > 0:
                JtJ[3:, 3:] += w * w * np.eye(3)
                g[3:] += w * w * frames.rotvec_from_rotation(T[:3, :3] @ R_imu.T)
            H = JtJ + lam * np.diag(np.diag(JtJ) + 1e-9)
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            T_new = _retract(T, step)
            f_new, J_new = self._residuals_jacobian(T_new, tips)
            cost_new = self._cost(f_new, T_new, R_imu, w)
            if cost_new <= cost:
                T, f, J, cost = T_new, f_new, J_new, cost_new
                lam = max(lam / 3.0, 1e-12)
                if float(np.max(np.abs(step))) < 1e-7:
                    break
            else:
                lam *= 4.0
                if lam > 1e12:
                    break
        return T, it

    @staticmethod
    def _cost(f: Array, T: Array, R_imu: Array | None, w: float) -> float:
        c = float(f @ f)
        if R_imu is not None and w > 0:
            e = frames.rotvec_from_rotation(T[:3, :3] @ R_imu.T)
            c += w * w * float(e @ e)
        return c

    def reset_seed(self, base_from_platform: ArrayLike | None = None) -> None:
        """Forget the last FK solution (next solve starts at home, or at the given pose)."""
        self._cache.fk_seed = (
            self.home_base_from_platform.copy()
            if base_from_platform is None
            else np.array(base_from_platform, dtype=np.float64)
        )


def _wrap(a: Array) -> Array:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _retract(T: Array, step: NDArray[np.floating[Any]]) -> Array:
    out = T.copy()
    out[:3, 3] += step[:3]
    out[:3, :3] = frames.rotation_from_rotvec(step[3:]) @ T[:3, :3]
    return out


def probe_offset(home_base_from_probe: Array, pose: ArrayLike) -> Array:
    """``base_from_probe`` for a pose vector ``(tx, ty, tz, rx, ry, rz)`` relative to home, in probe axes."""
    return np.asarray(home_base_from_probe, dtype=np.float64) @ frames.pose_from_vector(pose)
