"""The device interfaces: ``Robot`` and ``FrameSource``, the data they yield, and the errors a user can cause.

Every robot (``device.serial.SerialRobot`` on real hardware or on the simulated firmware, ``device.safety.
SafeRobot`` around either) and every frame source (``device.capture.CaptureFrameSource``,
``device.sim.frame_source.SimFrameSource``) follows the same small contract: no I/O in ``__init__``,
``connect()`` / ``disconnect()`` / ``is_connected``, and context-manager support. Frames and units are those
of ``device.frames``.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from device.kinematics import Kinematics

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


# --------------------------------------------------------------------------------------------- errors
class DeviceError(RuntimeError):
    """A device could not do what was asked; the message names the device and what to check."""


class DeviceNotFoundError(DeviceError):
    """The port, capture device or file does not exist."""


class DevicePermissionError(DeviceError):
    """The operating system refused access to the device (e.g. the user is not in the dialout group)."""


class ProtocolError(DeviceError):
    """The device answered, but not in a protocol version or form this console speaks."""


class RobotLostError(DeviceError):
    """No telemetry within the watchdog time: the robot's state is unknown, commands are refused."""


class NoPoseError(RobotLostError):
    """Telemetry arrives but its motor angles have no platform pose (motor zero or sign wrong, an encoder
    fault): where the probe is is unknown, so commands are refused as for a lost robot."""


class EStopError(DeviceError):
    """The emergency stop is active: commands are refused until it is reset."""


class SafetyStopError(DeviceError):
    """The safety envelope stopped the robot (force limit, lost link): clear the fault before commanding."""


class ForwardKinematicsError(DeviceError):
    """Forward kinematics did not converge for the measured motor angles."""


class SingularPoseError(ForwardKinematicsError):
    """The mechanism is at or near a singular configuration: its pose is ill-determined there."""


class StaleFrameError(DeviceError):
    """The newest frame is older than the caller allows (the source stalled or is too slow)."""


class EndOfStreamError(DeviceError):
    """A finite frame source (a video file not looped) has no more frames."""


class PoseTimeError(DeviceError):
    """No pose is known at the requested time (before the first or after the last sample)."""


class UnreachablePoseError(ValueError):
    """A pose the mechanism cannot take; ``leg`` (0-5, or None) and ``reason`` say why."""

    def __init__(self, message: str, *, leg: int | None = None, reason: str = "") -> None:
        super().__init__(message)
        self.leg = leg
        self.reason = reason


# --------------------------------------------------------------------------------------------- data
class StatusFlags(enum.IntFlag):
    """Device status bits carried by every telemetry message (see docs/protocol.md)."""

    NONE = 0
    ESTOP = 0x0001  # e-stop latched (any cause): motors hold, setpoints refused
    ESTOP_HOST = 0x0002  # latched by an ESTOP message from the host
    ESTOP_LOCAL = 0x0004  # latched by the device itself (button, its own force or limit check)
    HOST_LOST = 0x0008  # no host heartbeat within the device's timeout
    FORCE_OVERLOAD = 0x0010  # the device's own (hardware) force limit was exceeded
    MOTOR_LIMIT = 0x0020  # a setpoint was clipped to a motor's range
    MOTOR_FAULT = 0x0040  # a motor driver reports a fault
    IMU_FAULT = 0x0080  # IMU data invalid
    MOVING = 0x0100  # motors not yet at their setpoints
    NO_SETPOINT = 0x0200  # no SETPOINT accepted since boot or the last HELLO: last_setpoint_seq means nothing
    HELLO_NEEDED = 0x0400  # no protocol version agreed (boot, refused HELLO, or HOST_LOST): motion refused


class EventKind(enum.Enum):
    """What a robot tells its listeners about (besides telemetry)."""

    CONNECTED = "connected"
    LOST = "lost"  # watchdog: no telemetry in time
    RECOVERED = "recovered"  # telemetry back after LOST
    RECONNECTING = "reconnecting"  # the port went away; trying to reopen it
    DISCONNECTED = "disconnected"
    ESTOP = "estop"
    ESTOP_CLEARED = "estop_cleared"
    SAFETY_STOP = "safety_stop"  # the safety envelope stopped the robot
    FAULT_CLEARED = "fault_cleared"


@dataclass(frozen=True, kw_only=True)
class RobotEvent:
    kind: EventKind
    message: str
    t_s: float = field(default_factory=time.monotonic)


@dataclass(frozen=True, kw_only=True, eq=False)
class RobotState:
    """One telemetry sample, with the pose from forward kinematics.

    ``t_s`` is host monotonic time of arrival; ``device_t_s`` the device's own clock. ``motor_angles_rad``
    (6,), ``imu_quat_xyzw`` (4,) as measured; ``base_from_platform`` and ``base_from_probe`` (4, 4) from
    forward kinematics; ``fk_condition`` the condition number of the leg Jacobian at that pose.
    """

    t_s: float
    device_t_s: float
    seq: int
    motor_angles_rad: Array
    imu_quat_xyzw: Array
    force_n: float
    status: StatusFlags
    base_from_platform: Array
    base_from_probe: Array
    fk_condition: float
    acked_setpoint_seq: int = 0

    @property
    def estopped(self) -> bool:
        return bool(self.status & StatusFlags.ESTOP)


@dataclass(frozen=True, kw_only=True, eq=False)
class SentCommand:
    """What a command actually sent after every limit: compare ``base_from_probe`` with ``requested``.

    ``clamps`` names each limit that changed the command (empty when it went out as requested).
    """

    t_s: float
    requested_base_from_probe: Array
    base_from_probe: Array
    motor_angles_rad: Array
    seq: int
    clamps: tuple[str, ...] = ()

    @property
    def clamped(self) -> bool:
        return bool(self.clamps)


@dataclass(frozen=True, kw_only=True, eq=False)
class Frame:
    """One image from a frame source.

    ``image`` is uint8, (rows, cols) = (axial, lateral), or (rows, cols, 3) for colour capture. ``t_s`` is
    host monotonic time of acquisition; ``index`` counts frames from 0 per connection. ``mm_per_row`` /
    ``mm_per_col`` are the pixel spacing where the source knows it; ``truth`` carries simulation ground truth
    (``device.sim.neck.FrameTruth``) and ``device_t_s`` the simulation time.
    """

    image: NDArray[np.uint8]
    t_s: float
    index: int
    source: str
    mm_per_row: float | None = None
    mm_per_col: float | None = None
    device_t_s: float | None = None
    truth: Any = None
    true_base_from_probe: Array | None = None
    """Simulation only: the exact probe pose the frame was rendered at."""


StateListener = Callable[[RobotState], None]
EventListener = Callable[[RobotEvent], None]


class Listeners:
    """Callbacks told about something, the one fan-out of the project (robot states and events, the safety
    envelope's events, the session's transitions): ``add`` returns the function that removes the listener;
    ``notify`` calls each with the given arguments on the calling thread, and a listener that raises is logged
    and skipped (a listener's bug must not stop telemetry or the session). Thread-safe."""

    def __init__(self, what: str) -> None:
        self.what = what
        self._fns: list[Callable[..., Any]] = []
        self._lock = threading.Lock()

    def add(self, fn: Callable[..., Any]) -> Callable[[], None]:
        with self._lock:
            self._fns.append(fn)

        def remove() -> None:
            with self._lock:
                if fn in self._fns:
                    self._fns.remove(fn)

        return remove

    def notify(self, *args: Any) -> None:
        with self._lock:
            fns = list(self._fns)
        for fn in fns:
            try:
                fn(*args)
            except Exception:
                logging.getLogger(__name__).exception("%s: listener %r failed", self.what, fn)

    def __len__(self) -> int:
        return len(self._fns)


class _Connectable(ABC):
    """connect / disconnect / is_connected / context manager, the guard and the log in one place."""

    name: str = "device"

    def connect(self) -> None:
        if self.is_connected:
            raise DeviceError(f"{self.name} is already connected; disconnect() it first")
        self._connect()
        log.info("%s connected", self.name)

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        self._disconnect()
        log.info("%s disconnected", self.name)

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.disconnect()


class Robot(_Connectable):
    """The probe robot: telemetry in, pose commands out."""

    name = "robot"

    @property
    @abstractmethod
    def kinematics(self) -> Kinematics: ...

    @property
    def home_base_from_probe(self) -> Array:
        return self.kinematics.home_base_from_probe

    @abstractmethod
    def state(self) -> RobotState:
        """The newest telemetry sample; raises ``RobotLostError`` when the link is lost."""

    @abstractmethod
    def wait_state(self, timeout_s: float = 0.5) -> RobotState:
        """Block until a telemetry sample newer than the last one returned arrives."""

    @abstractmethod
    def command(self, base_from_probe: Array) -> SentCommand:
        """Send a pose setpoint for the probe end; returns what was actually sent."""

    @abstractmethod
    def estop(self, reason: str = "") -> None:
        """Latch the emergency stop: motors hold, setpoints are refused until ``reset_estop()``."""

    @abstractmethod
    def reset_estop(self) -> None: ...

    @property
    @abstractmethod
    def lost(self) -> bool:
        """True while the watchdog considers the link lost."""

    @abstractmethod
    def add_state_listener(self, listener: StateListener) -> Callable[[], None]:
        """Call ``listener(state)`` on each telemetry sample (from the reader thread: keep it short)."""

    @abstractmethod
    def add_event_listener(self, listener: EventListener) -> Callable[[], None]:
        """Call ``listener(event)`` on each ``RobotEvent``; returns a function that removes it."""


class FrameSource(_Connectable):
    """A stream of timestamped images with a blocking read and a freshness-checked read."""

    name = "frame source"
    time_offset_s: float = 0.0

    @abstractmethod
    def read(self, timeout_s: float = 1.0) -> Frame:
        """Block until a frame newer than the last one returned arrives (``DeviceError`` on timeout)."""

    @abstractmethod
    def latest(self, max_age_ms: float) -> Frame:
        """The newest frame; raises ``StaleFrameError`` if it is older than ``max_age_ms``."""


class ThreadedFrameSource(FrameSource):
    """A frame source whose frames come from a background thread calling ``_grab()``.

    Subclasses implement ``_open()``, ``_grab() -> Frame | None`` (None: end of stream) and ``_close()``.
    """

    _backpressure = False
    """True: the grabber waits until each frame was read before grabbing the next (offline replay)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned_index = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ended = False
        self._error: BaseException | None = None
        self._frames_grabbed = 0

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _grab(self) -> Frame | None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def _connect(self) -> None:
        self._open()
        self._stop.clear()
        self._ended = False
        self._error = None
        self._latest = None
        self._returned_index = -1
        self._thread = threading.Thread(target=self._run, name=f"{self.name} grabber", daemon=True)
        self._thread.start()

    def _disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None
        self._close()
        with self._cond:
            self._cond.notify_all()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._grab()
                if frame is None:
                    break
                with self._cond:
                    self._latest = frame
                    self._frames_grabbed += 1
                    self._cond.notify_all()
                    while self._backpressure and not self._stop.is_set() and self._returned_index < frame.index:
                        self._cond.wait(0.05)
        except BaseException as exc:  # kept and re-raised to the reader, which is where it can be acted on
            log.error("%s: grabbing stopped: %s", self.name, exc)
            self._error = exc
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def _check_alive(self) -> None:
        if self._thread is None:
            raise DeviceError(f"{self.name} is not connected; call connect() first")
        if self._error is not None:
            raise DeviceError(f"{self.name} failed: {self._error}") from self._error

    def read(self, timeout_s: float = 1.0) -> Frame:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                self._check_alive()
                f = self._latest
                if f is not None and f.index > self._returned_index:
                    self._returned_index = f.index
                    self._cond.notify_all()  # a grabber under backpressure may go on
                    return f
                if self._ended:
                    raise EndOfStreamError(f"{self.name}: no more frames (end of stream)")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(
                        f"{self.name}: no new frame within {timeout_s:.3f} s; is the source running?"
                    )
                self._cond.wait(left)

    def latest(self, max_age_ms: float) -> Frame:
        with self._cond:
            self._check_alive()
            f = self._latest
        now = time.monotonic()
        if f is None:
            raise StaleFrameError(f"{self.name}: no frame yet (asked for one no older than {max_age_ms} ms)")
        age_ms = (now - f.t_s) * 1e3
        if age_ms > max_age_ms:
            raise StaleFrameError(
                f"{self.name}: newest frame is {age_ms:.1f} ms old, more than the {max_age_ms} ms allowed;"
                " is the source stalled or its frame rate too low?"
            )
        with self._cond:
            self._returned_index = max(self._returned_index, f.index)
            self._cond.notify_all()
        return f

    @property
    def frames_grabbed(self) -> int:
        return self._frames_grabbed
