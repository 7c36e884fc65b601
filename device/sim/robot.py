"""The simulated robot on a pseudo-terminal: firmware on the master side, a serial port path for the host.

``SimRobot`` is a context manager. Entering it creates a pty, starts ``SimFirmware`` on the master side and
publishes the slave as a stable path (``port``, a symlink in a private temporary folder), so the console opens
it with ``device.serial.SerialRobot`` exactly as it would open ``/dev/ttyUSB0``. ``unplug()`` / ``replug()``
make the path vanish and come back on a fresh pty, as a USB cable does. The simulated neck (``neck``) is
placed so that the probe at home indents the skin by ``indentation_mm``; the firmware reads its contact force,
and ``device.sim.frame_source.SimFrameSource`` renders it at the firmware's true probe pose.

Example::

    with SimRobot() as sim, SerialRobot(sim.serial_config()) as robot:
        robot.command(robot.home_base_from_probe)
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import tty
from dataclasses import dataclass, field
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from device.kinematics import Geometry
from device.sim.firmware import ContactModel, FirmwareConfig, SimFirmware

if TYPE_CHECKING:
    from device.serial import SerialRobot, SerialRobotConfig
    from device.sim.faults import FaultSpec, FaultyWire
    from device.sim.neck import NeckConfig, SimNeck

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SimRobotConfig:
    """The simulated device: mechanism, firmware behaviour and the patient under the probe."""

    geometry: Geometry = field(default_factory=Geometry)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    subject: int | None = 3
    """Seed of the simulated subject; ``None``: no neck (no contact force, no images)."""
    indentation_mm: float = 5.0
    """How far the probe at home presses into the resting skin."""
    neck: NeckConfig | None = None
    separate_process: bool = False
    """Run the firmware (and its copy of the neck) in a child process, isolated from the host's interpreter
    lock as a real robot's microcontroller is (``device.sim.process``). The console's demo does."""
    faults: FaultSpec | None = None
    """Damage the link on purpose (``device.sim.faults``): a relay between the firmware and the pty drops,
    corrupts, duplicates and delays packets and pulls the cable, as the spec says."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.indentation_mm <= 15.0:
            raise ValueError(f"SimRobotConfig.indentation_mm must be 0..15 mm, got {self.indentation_mm}")
        if self.subject is not None and self.subject < 0:
            raise ValueError(f"SimRobotConfig.subject must be a seed >= 0 or None, got {self.subject}")


class SimRobot:
    """Simulated firmware on a pty. No I/O until ``start()`` (or ``with``)."""

    def __init__(self, config: SimRobotConfig | None = None, *, contact: ContactModel | None = None) -> None:
        self.config = config or SimRobotConfig()
        self._contact_override = contact
        self.neck: SimNeck | None = None
        self.firmware: SimFirmware | None = None
        self._dir: str | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._port: str | None = None
        self.wire: FaultyWire | None = None
        self._local_wire = False
        """The faulty cable runs in this process (else in the firmware's, seen through ``RemoteWire``)."""
        """The faulty link between firmware and pty (``config.faults``), else None."""

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self.firmware is not None:
            return
        home = _home_base_from_probe(self.config.geometry)
        contact: Any = self._contact_override
        if self.config.subject is not None:
            from device.sim.neck import SimNeck, patient_placement  # heavy: only when a neck is wanted

            self.neck = SimNeck(
                subject=self.config.subject,
                config=self.config.neck,
                base_from_patient=patient_placement(home, self.config.indentation_mm),
            )
            if contact is None:
                contact = self.neck
        if self.config.separate_process:
            if self._contact_override is not None:
                raise ValueError("SimRobot: a contact override cannot cross into a separate firmware process")
            from device.sim.process import FirmwareProcess

            neck_args = None
            if self.neck is not None:
                neck_args = {"subject": self.config.subject, "config": self.neck.config,
                             "base_from_patient": self.neck.base_from_patient}
            self.firmware = FirmwareProcess(self.config.firmware, geometry=self.config.geometry,  # type: ignore[assignment]
                                            neck_args=neck_args)
        else:
            self.firmware = SimFirmware(self.config.firmware, geometry=self.config.geometry, contact=contact)
        remote_wire = self.config.faults is not None and self.config.separate_process
        if self.config.faults is not None and not remote_wire:
            from device.sim.faults import FaultyWire

            self.wire = FaultyWire(self.config.faults)
            self._local_wire = True
        self._dir = tempfile.mkdtemp(prefix="carotid-sim-")
        self._port = os.path.join(self._dir, "robot.tty")
        firmware = self.firmware
        assert firmware is not None
        if self.config.separate_process:  # the process must run before it can take the pty's descriptor
            firmware.start()
            if remote_wire:  # the faulty cable runs in the firmware's process, clear of the console's lock
                from device.sim.faults import RemoteWire

                firmware.set_wire(self.config.faults)  # type: ignore[attr-defined]
                self.wire = RemoteWire(firmware)  # type: ignore[assignment]
            self._open_pty()
        else:
            self._open_pty()
            firmware.start()
        log.info("simulated robot on %s (pty %s)", self._port, os.readlink(self._port))

    def stop(self) -> None:
        if self.firmware is not None:
            self.firmware.stop()
        self._close_pty()
        if self.wire is not None and self._local_wire:
            self.wire.stop()
        self.wire = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
        self._dir = None
        self.firmware = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------------------------------ pty
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        # Raw on both ends: no echo, no line editing, no CR/LF translation of the binary stream.
        tty.setraw(master)
        tty.setraw(slave)
        self._master, self._slave = master, slave
        assert self._port is not None
        tmp = self._port + ".new"
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self._port)
        assert self.firmware is not None
        if not self._local_wire:  # no faulty cable, or one in the firmware's process (it takes the pty there)
            self.firmware.attach(master)
            return
        assert self.wire is not None
        # The firmware keeps its end of the faulty wire for good; the wire's far end follows the pty.
        os.set_blocking(master, False)
        if self.wire.running:
            self.wire.set_host_fd(master)
        else:
            self.firmware.attach(self.wire.device_fd)
            self.wire.start(master)

    def _close_pty(self) -> None:
        if self.wire is not None and self._local_wire:
            self.wire.set_host_fd(None)
        elif self.firmware is not None:
            self.firmware.detach()
        if self._port is not None and os.path.lexists(self._port):
            os.unlink(self._port)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def unplug(self) -> None:
        """The cable comes out: the port path disappears and the host's open port reports an error."""
        log.info("simulated robot: unplugged")
        self._close_pty()

    def replug(self) -> None:
        """The cable goes back in: the same path, a fresh pty (the firmware kept running meanwhile)."""
        if self._master is not None:
            return
        self._open_pty()
        log.info("simulated robot: plugged back in on %s", self.port)

    # ------------------------------------------------------------------------------------------ access
    @property
    def port(self) -> str:
        if self._port is None:
            raise RuntimeError("SimRobot is not started; use it as a context manager or call start()")
        return self._port

    def _fw(self) -> SimFirmware:
        if self.firmware is None:
            raise RuntimeError("SimRobot is not started; use it as a context manager or call start()")
        return self.firmware

    def sim_time_s(self) -> float:
        return self._fw().sim_time_s()

    def fault_summary(self) -> str:
        """What the faulty wire did so far, per direction ('' without faults)."""
        return "" if self.wire is None else self.wire.summary()

    def true_base_from_probe(self) -> np.ndarray:
        return self._fw().true_base_from_probe()

    def serial_config(self, **overrides: Any) -> SerialRobotConfig:
        """A ``SerialRobotConfig`` for this simulated device (same geometry), with ``overrides`` applied."""
        from device.serial import SerialRobotConfig

        kw: dict[str, Any] = {"port": self.port, "geometry": self.config.geometry}
        kw.update(overrides)
        return SerialRobotConfig(**kw)

    def robot(self, **overrides: Any) -> SerialRobot:
        """A (not yet connected) ``SerialRobot`` on this simulated device."""
        from device.serial import SerialRobot

        return SerialRobot(self.serial_config(**overrides))


def _home_base_from_probe(geometry: Geometry) -> np.ndarray:
    from device.kinematics import Kinematics

    return Kinematics(geometry).home_base_from_probe
