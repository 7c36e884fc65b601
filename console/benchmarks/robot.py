"""``carotid bench robot``: kinematics speed and the serial link over the simulated robot's pseudo-terminal.

Prints: IK and FK solves per second (single poses drawn over the workspace; FK seeded by the previous pose
with a noisy IMU, as in tracking, and cold from home), the PING -> ACK and SETPOINT -> ACK round trips over
the pty, and the telemetry rate the host actually receives.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from device import frames
from device.kinematics import Kinematics, probe_offset

log = logging.getLogger(__name__)


def _workspace_poses(kin: Kinematics, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = np.array([-10, -25, -10, -0.17, -0.17, -0.17])
    hi = -lo
    home = kin.home_base_from_probe
    return [probe_offset(home, rng.uniform(lo, hi)) @ kin.probe_from_platform for _ in range(n)]


def _bench_kinematics(n: int) -> dict[str, float]:
    kin = Kinematics()
    poses = _workspace_poses(kin, n, 0)
    t0 = time.perf_counter()
    angles = [kin.inverse(T) for T in poses]
    ik_s = time.perf_counter() - t0

    # Tracking: a trajectory sampled at 250 Hz at 20 mm/s, FK seeded by the last pose, IMU with 2 mrad noise.
    rng = np.random.default_rng(1)
    home = kin.home_base_from_probe
    track = [
        probe_offset(
            home, [5 * np.sin(0.02 * i), -25 + 0.08 * (i % 625), 2 * np.cos(0.03 * i), 0.05, 0.0, 0.02]
        )
        @ kin.probe_from_platform
        for i in range(n)
    ]
    track_angles = [kin.inverse(T) for T in track]
    quats = [
        frames.quat_from_rotation(frames.rotation_from_rotvec(rng.normal(0, 0.002, 3)) @ T[:3, :3])
        for T in track
    ]
    kin.reset_seed(track[0])
    t0 = time.perf_counter()
    for th, q in zip(track_angles, quats, strict=True):
        kin.forward(th, imu_quat_xyzw=q)
    fk_track_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    for th in angles:
        kin.forward(th, seed_base_from_platform=kin.home_base_from_platform)
    fk_cold_s = time.perf_counter() - t0
    return {
        "ik_per_s": n / ik_s,
        "fk_tracking_per_s": n / fk_track_s,
        "fk_cold_per_s": n / fk_cold_s,
    }


def _bench_link(n_ping: int, telemetry_s: float) -> dict[str, float]:
    from device.serial import SerialRobot
    from device.sim.robot import SimRobot, SimRobotConfig

    with SimRobot(SimRobotConfig(subject=None)) as sim, SerialRobot(sim.serial_config()) as robot:
        for _ in range(20):  # warm up
            robot.ping()
        rtt = np.array([robot.ping() for _ in range(n_ping)])
        home_angles = robot.kinematics.home_motor_angles_rad
        sp = []
        for _ in range(n_ping // 2):
            t0 = time.perf_counter()
            robot.command_motor_angles(home_angles, wait_ack=True)
            sp.append(time.perf_counter() - t0)
        n0 = robot.stats.telemetry
        t0 = time.monotonic()
        time.sleep(telemetry_s)
        n1 = robot.stats.telemetry
        rate = (n1 - n0) / (time.monotonic() - t0)
        sp_arr = np.array(sp)
        return {
            "ping_median_ms": float(np.median(rtt) * 1e3),
            "ping_p99_ms": float(np.percentile(rtt, 99) * 1e3),
            "ping_max_ms": float(rtt.max() * 1e3),
            "setpoint_ack_median_ms": float(np.median(sp_arr) * 1e3),
            "setpoint_ack_p99_ms": float(np.percentile(sp_arr, 99) * 1e3),
            "telemetry_hz": rate,
            "telemetry_nominal_hz": float(sim.config.firmware.telemetry_hz),
            "frames_bad": float(robot.stats.decoder.frames_bad),
            "packets_missing": float(robot.stats.packets_missing),
        }


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench robot", description=__doc__, allow_abbrev=False)
    parser.add_argument("--solves", type=int, default=2000, help="IK and FK solves to time (default 2000)")
    parser.add_argument("--pings", type=int, default=500, help="round trips to time (default 500)")
    parser.add_argument(
        "--telemetry-s", type=float, default=2.0, help="seconds of telemetry to count (default 2)"
    )
    args = parser.parse_args(argv)
    if args.solves < 10 or args.pings < 10 or args.telemetry_s <= 0:
        raise ValueError("--solves and --pings must be >= 10 and --telemetry-s > 0")
    k = _bench_kinematics(args.solves)
    print(f"IK   {k['ik_per_s']:10.0f} solves/s  (closed form, {args.solves} poses over the workspace)")
    print(f"FK   {k['fk_tracking_per_s']:10.0f} solves/s  (tracking: seeded by the last pose, noisy IMU)")
    print(f"FK   {k['fk_cold_per_s']:10.0f} solves/s  (cold: seeded at home, no IMU)")
    link = _bench_link(args.pings, args.telemetry_s)
    print(
        f"PING -> ACK over the pty      median {link['ping_median_ms']:.3f} ms,"
        f" p99 {link['ping_p99_ms']:.3f} ms,"
        f" max {link['ping_max_ms']:.3f} ms  ({args.pings} round trips)"
    )
    print(
        f"SETPOINT -> ACK over the pty  median {link['setpoint_ack_median_ms']:.3f} ms,"
        f" p99 {link['setpoint_ack_p99_ms']:.3f} ms"
    )
    print(
        f"telemetry received  {link['telemetry_hz']:.1f} Hz"
        f" (firmware nominal {link['telemetry_nominal_hz']:.0f} Hz),"
        f" bad frames {int(link['frames_bad'])}, packets missing {int(link['packets_missing'])}"
    )
    return 0
