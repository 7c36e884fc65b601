"""The simulated firmware in its own process, as a real robot's firmware runs on its own microcontroller.

In one process the firmware's 1 kHz physics and 250 Hz telemetry share the interpreter lock with the
console's rendering, detection and logging, and under load they miss the 100 ms watchdog. Here the firmware
(and its copy of the neck, for the contact force) runs in a child process; the parent keeps the pty and hands
the child the master side's file descriptor. The child publishes the true probe pose into shared memory,
from which ``SimFrameSource`` renders the parent's identical copy of the neck (same seed, same physiology
clock: ``time.monotonic()`` is system-wide).

``FirmwareProcess`` offers the parts of ``SimFirmware``'s interface that the host side uses.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import threading
import time
from multiprocessing.connection import Connection
from multiprocessing.reduction import recv_handle, send_handle
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from device.priority import raise_thread_priority

log = logging.getLogger(__name__)

_SLOTS = 1 + 16 + 1  # sequence counter, base_from_probe (4x4), force


def _child(conn: Connection, shm_name: str, parent_pid: int) -> None:
    import pickle

    from device.lifeline import die_with_parent

    die_with_parent(parent_pid)  # even when the console is killed with SIGKILL (its clean-up never runs)
    from device.sim.firmware import SimFirmware

    fw_config, geometry, neck_args = pickle.loads(conn.recv_bytes())

    contact = None
    if neck_args is not None:
        from device.sim.neck import SimNeck

        contact = SimNeck(**neck_args)
    fw = SimFirmware(fw_config, geometry=geometry, contact=contact)
    fw.realtime = True
    # What exists now (numba's compiler among it, some 30,000 objects) lives as long as the process: out of the
    # garbage collector's sight, or every full collection walks it, a 25-50 ms pause of the 250 Hz telemetry
    # (the conformance check saw 50 ms gaps, C6).
    gc.freeze()
    shm = SharedMemory(name=shm_name)
    try:  # the parent owns (and unlinks) the block: keep this process's resource tracker off it
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    except Exception:
        pass
    arr = np.ndarray((_SLOTS,), dtype=np.float64, buffer=shm.buf)
    stop = threading.Event()
    fw.start()
    conn.send(("started", fw.start_monotonic_s))

    def publish() -> None:
        # As the firmware loop, at real-time priority when allowed: the two share this process's interpreter
        # lock, and a publisher starved while holding it would stall the firmware's telemetry.
        raise_thread_priority("the simulated firmware's pose publisher", fifo_priority=29)
        while not stop.is_set():
            state = fw.true_state()
            arr[0] += 1.0  # odd: writing
            arr[1:17] = state.base_from_probe.reshape(-1)
            arr[17] = state.force_n
            arr[0] += 1.0  # even: consistent
            if os.getppid() != parent_pid:  # the console died: so does its simulated robot
                os._exit(0)
            time.sleep(0.002)

    threading.Thread(target=publish, name="sim-pose-publisher", daemon=True).start()
    wire: Any = None  # the faulty cable (device.sim.faults), here with the device, away from the console's lock
    host_fd: int | None = None
    try:
        while True:
            msg = conn.recv()
            kind = msg[0]
            reply: Any = ("ok",)
            if kind == "wire":
                from device.sim.faults import FaultyWire

                wire = FaultyWire(msg[1])
            elif kind == "attach":
                fd = recv_handle(conn)
                if wire is None:
                    fw.attach(fd)
                else:  # the firmware keeps its end of the wire for good; the wire's far end follows the pty
                    os.set_blocking(fd, False)
                    if wire.running:
                        wire.set_host_fd(fd)
                    else:
                        fw.attach(wire.device_fd)
                        wire.start(fd)
                    if host_fd is not None:
                        with contextlib.suppress(OSError):
                            os.close(host_fd)
                    host_fd = fd
            elif kind == "detach":
                if wire is None:
                    fw.detach()
                else:
                    wire.set_host_fd(None)
                    if host_fd is not None:
                        with contextlib.suppress(OSError):
                            os.close(host_fd)
                    host_fd = None
            elif kind == "wire_report":
                reply = ("ok", None if wire is None else wire.report())
            elif kind == "pull":
                if wire is not None:
                    wire.pull_now(float(msg[1]), float(msg[2]))
            elif kind == "estop":
                fw.press_estop()
            elif kind == "link":
                fw.set_link(bool(msg[1]))
            elif kind == "force":
                fw.add_force_disturbance(float(msg[1]), float(msg[2]), delay_s=float(msg[3]))
            elif kind == "inject":
                fw.inject_bytes(bytes(msg[1]))
            elif kind == "stop":
                break
            conn.send(reply)
    except (EOFError, OSError):
        pass
    finally:
        stop.set()
        if wire is not None:
            wire.stop()
        fw.stop()  # the shared block is the parent's to unlink; this process just ends


class FirmwareProcess:
    """``SimFirmware`` in a child process (see the module docstring). No process until ``start()``."""

    def __init__(self, config: Any, *, geometry: Any, neck_args: dict[str, Any] | None) -> None:
        self.config = config
        self.geometry = geometry
        self.neck_args = neck_args
        self._proc: Any = None
        self._conn: Connection | None = None
        self._shm: SharedMemory | None = None
        self._arr: np.ndarray | None = None
        self._start_monotonic_s = 0.0
        self._lock = threading.Lock()

    def start(self) -> None:
        # A fresh interpreter (not fork: the console runs threads; not multiprocessing's spawn: that re-imports
        # the caller's __main__), talking over a Unix socket pair passed as a file descriptor.
        import pickle
        import socket
        import subprocess
        import sys

        from device.lifeline import new_shared_memory

        self._shm = new_shared_memory(_SLOTS * 8)  # named after this process: reclaimable if it is killed
        self._arr = np.ndarray((_SLOTS,), dtype=np.float64, buffer=self._shm.buf)
        self._arr[:] = 0.0
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "device.sim.process", str(theirs.fileno()), self._shm.name, str(os.getpid())],
            pass_fds=(theirs.fileno(),),
            close_fds=True,
        )
        theirs.close()
        self._sock = ours
        self._conn = Connection(os.dup(ours.fileno()))
        self._conn.send_bytes(pickle.dumps((self.config, self.geometry, self.neck_args)))
        try:
            if not self._conn.poll(60.0):
                raise EOFError
            _, self._start_monotonic_s = self._conn.recv()
        except (EOFError, OSError):
            code = self._proc.poll()
            self.stop()
            raise RuntimeError(
                f"the simulated firmware process failed to start (exit code {code}); see its error output above"
            ) from None
        log.info("simulated firmware running in process %d", self._proc.pid)

    def _call(self, *msg: Any, handle: int | None = None) -> Any:
        with self._lock:
            if self._conn is None or self._proc is None:
                raise RuntimeError("the simulated firmware process is not running")
            self._conn.send(msg)
            if handle is not None:
                send_handle(self._conn, handle, self._proc.pid)
            if not self._conn.poll(10.0):
                raise RuntimeError(f"the simulated firmware process did not answer {msg[0]!r}")
            reply = self._conn.recv()
        return reply[1] if len(reply) > 1 else None

    def set_wire(self, spec: Any) -> None:
        """Put a faulty cable (``device.sim.faults.FaultSpec``) between the firmware and the pty, in this
        process: a relay thread in the console's process shares its interpreter lock, and a console busy for
        100 ms would starve the cable, which no real cable does. Call before the first ``attach``."""
        self._call("wire", spec)

    def wire_report(self) -> dict[str, Any] | None:
        """The faulty cable's counts and pull times (``FaultyWire.report``), None without one."""
        return self._call("wire_report")

    def pull(self, duration_s: float, after_s: float = 0.0) -> None:
        """Pull the faulty cable ``after_s`` from now for ``duration_s``."""
        self._call("pull", duration_s, after_s)

    def stop(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.send(("stop",))
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout=3.0)
            except Exception:
                self._proc.kill()
                self._proc.wait(timeout=3.0)
            self._proc = None
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.close()
            del self._sock
        if self._shm is not None:
            self._arr = None
            with contextlib.suppress(Exception):
                self._shm.close()
                self._shm.unlink()
            self._shm = None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def attach(self, fd: int) -> None:
        self._call("attach", handle=fd)

    def detach(self) -> None:
        if self.running:
            self._call("detach")

    @property
    def pose_shm_name(self) -> str:
        """The shared block the true pose is published in (``device.sim.scanner`` renders from it)."""
        if self._shm is None:
            raise RuntimeError("the simulated firmware process is not running")
        return self._shm.name

    @property
    def start_monotonic_s(self) -> float:
        return self._start_monotonic_s

    def sim_time_s(self) -> float:
        return time.monotonic() - self._start_monotonic_s

    def _read(self) -> np.ndarray:
        arr = self._arr
        if arr is None:
            raise RuntimeError("the simulated firmware process is not running")
        for _ in range(1000):
            c0 = arr[0]
            if c0 % 2 == 0 and c0 > 0:
                snap = arr.copy()
                if arr[0] == c0:
                    return snap
            time.sleep(0.0002)
        raise RuntimeError("no pose from the simulated firmware process")

    def true_base_from_probe(self) -> np.ndarray:
        return self._read()[1:17].reshape(4, 4).copy()

    def true_force_n(self) -> float:
        return float(self._read()[17])

    def press_estop(self) -> None:
        self._call("estop")

    def set_link(self, up: bool) -> None:
        self._call("link", up)

    def add_force_disturbance(self, force_n: float, duration_s: float, *, delay_s: float = 0.0) -> None:
        self._call("force", force_n, duration_s, delay_s)

    def inject_bytes(self, data: bytes) -> None:
        self._call("inject", data)


if __name__ == "__main__":  # the child: python -m device.sim.process FD SHM_NAME PARENT_PID
    import sys

    _child(Connection(int(sys.argv[1])), sys.argv[2], int(sys.argv[3]))
