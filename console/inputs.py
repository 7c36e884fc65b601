"""Keyboard and gamepad (pygame) to teleoperation velocity commands in the probe frame, and operator actions.

Controller layouts are data: ``console/profiles/*.json`` (keyboard, Xbox, PlayStation). A gamepad is matched
to a profile by its name (``match`` substrings); an unknown pad gets the Xbox layout and a warning. Gamepads
may be plugged and unplugged at any time (hot-plug): a removed pad's axes go to zero at once.

State comes from events only (``KEYDOWN``/``KEYUP``, ``JOYAXISMOTION``, ``JOYHATMOTION``,
``JOYBUTTONDOWN``), so posted events drive it exactly as real ones do.
"""

from __future__ import annotations

import enum
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from device.control import TeleopCommand

log = logging.getLogger(__name__)

PROFILES = Path(__file__).resolve().parent / "profiles"
AXES = ("vx", "vy", "vz", "wx", "wy", "wz")
SPEED_LEVELS = (0.25, 0.5, 1.0, 1.5, 2.0)


class Action(enum.Enum):
    START_SCAN = "start_scan"
    PAUSE = "pause"
    ABORT = "abort"
    ESTOP = "estop"
    RESET = "reset"
    SPEED_UP = "speed_up"
    SPEED_DOWN = "speed_down"
    HOME = "home"
    QUIT = "quit"


@dataclass(frozen=True, kw_only=True)
class TeleopConfig:
    """Full-stick speeds at speed level 1.0 (the middle of ``SPEED_LEVELS``)."""

    max_speed_mm_s: float = 4.0
    max_rate_deg_s: float = 6.0
    deadzone: float | None = None
    """Overrides the profiles' deadzone when set."""

    def __post_init__(self) -> None:
        if not 0 < self.max_speed_mm_s <= 20:
            raise ValueError(f"max_speed_mm_s must be within 0..20 mm/s, got {self.max_speed_mm_s}")
        if not 0 < self.max_rate_deg_s <= 30:
            raise ValueError(f"max_rate_deg_s must be within 0..30 deg/s, got {self.max_rate_deg_s}")
        if self.deadzone is not None and not 0 <= self.deadzone < 0.9:
            raise ValueError("deadzone must be within 0..0.9")


def load_profile(name: str) -> dict[str, Any]:
    """A controller profile from ``console/profiles/<name>.json``."""
    try:
        text = (PROFILES / f"{name}.json").read_text()
    except FileNotFoundError:
        raise ValueError(f"no controller profile {name!r} in console/profiles") from None
    profile: dict[str, Any] = json.loads(text)
    _validate(profile, name)
    return profile


def _validate(p: dict[str, Any], name: str) -> None:
    unknown = set(p.get("axes", {})) - set(AXES)
    if unknown:
        raise ValueError(f"profile {name}: unknown axes {sorted(unknown)}; use {AXES}")
    actions = set(p.get("actions", {})) | set(p.get("buttons", {}))
    bad = actions - {a.value for a in Action}
    if bad:
        raise ValueError(f"profile {name}: unknown actions {sorted(bad)}")


def gamepad_profiles() -> list[dict[str, Any]]:
    return [load_profile("xbox"), load_profile("playstation")]


def profile_for(joystick_name: str, profiles: list[dict[str, Any]]) -> dict[str, Any]:
    lname = joystick_name.lower()
    for p in profiles:
        if any(m in lname for m in p.get("match", [])):
            return p
    log.warning("gamepad %r matches no profile; using the %s layout", joystick_name, profiles[0]["name"])
    return profiles[0]


def _deadzone(v: float, dz: float) -> float:
    if abs(v) <= dz:
        return 0.0
    return (abs(v) - dz) / (1.0 - dz) * (1.0 if v > 0 else -1.0)


@dataclass
class _Pad:
    instance_id: int
    name: str
    profile: dict[str, Any]
    axes: dict[int, float] = field(default_factory=dict)
    hats: dict[int, tuple[int, int]] = field(default_factory=dict)
    joystick: Any = None


class InputMapper:
    """Turns pygame events into operator actions and a held velocity command."""

    def __init__(
        self,
        config: TeleopConfig | None = None,
        *,
        keyboard: dict[str, Any] | None = None,
        gamepads: list[dict[str, Any]] | None = None,
    ) -> None:
        import pygame

        self._pg = pygame
        self.config = config or TeleopConfig()
        self.keyboard = keyboard or load_profile("keyboard")
        self.gamepad_profiles = gamepads or gamepad_profiles()
        self.pads: dict[int, _Pad] = {}
        self.speed_index = 2
        self._held: set[int] = set()
        self._key_axes: dict[str, tuple[int, int]] = {}
        for axis, spec in self.keyboard.get("axes", {}).items():
            self._key_axes[axis] = (pygame.key.key_code(spec["positive"]), pygame.key.key_code(spec["negative"]))
        self._key_actions = {pygame.key.key_code(k): Action(a) for a, k in self.keyboard.get("actions", {}).items()}

    @property
    def speed_scale(self) -> float:
        return SPEED_LEVELS[self.speed_index]

    # ------------------------------------------------------------------------------------------ events
    def handle(self, event: Any) -> list[Action]:
        """Update from one pygame event; returns the discrete actions it triggered."""
        pg = self._pg
        out: list[Action] = []
        if event.type == pg.KEYDOWN:
            self._held.add(event.key)
            if event.key in self._key_actions:
                out.append(self._key_actions[event.key])
        elif event.type == pg.KEYUP:
            self._held.discard(event.key)
        elif event.type == pg.JOYDEVICEADDED:
            self._add_pad(event.device_index)
        elif event.type == pg.JOYDEVICEREMOVED:
            pad = self.pads.pop(event.instance_id, None)
            if pad:
                log.warning("gamepad %r unplugged: its inputs are zeroed", pad.name)
        elif event.type == pg.JOYAXISMOTION:
            pad = self._pad(event)
            if pad:
                pad.axes[event.axis] = float(event.value)
        elif event.type == pg.JOYHATMOTION:
            pad = self._pad(event)
            if pad:
                pad.hats[event.hat] = (int(event.value[0]), int(event.value[1]))
        elif event.type == pg.JOYBUTTONDOWN:
            pad = self._pad(event)
            if pad:
                for action, button in pad.profile.get("buttons", {}).items():
                    if button == event.button:
                        out.append(Action(action))
        elif event.type == pg.QUIT:
            out.append(Action.QUIT)
        for a in out:
            if a is Action.SPEED_UP:
                self.speed_index = min(self.speed_index + 1, len(SPEED_LEVELS) - 1)
            elif a is Action.SPEED_DOWN:
                self.speed_index = max(self.speed_index - 1, 0)
        return out

    def _pad(self, event: Any) -> _Pad | None:
        iid = getattr(event, "instance_id", getattr(event, "joy", None))
        pad = self.pads.get(iid) if iid is not None else None
        if pad is None and iid is not None:
            # A pad whose JOYDEVICEADDED we did not see (opened before us): adopt it with the default layout.
            pad = _Pad(instance_id=iid, name=f"gamepad {iid}", profile=self.gamepad_profiles[0])
            self.pads[iid] = pad
        return pad

    def _add_pad(self, device_index: int) -> None:
        pg = self._pg
        try:
            js = pg.joystick.Joystick(device_index)
            js.init()
        except pg.error as exc:
            log.warning("a gamepad was plugged in but could not be opened: %s", exc)
            return
        name = js.get_name()
        profile = profile_for(name, self.gamepad_profiles)
        self.pads[js.get_instance_id()] = _Pad(
            instance_id=js.get_instance_id(), name=name, profile=profile, joystick=js
        )
        log.info("gamepad %r connected (%s layout)", name, profile["name"])

    # ------------------------------------------------------------------------------------------ command
    def axes(self) -> dict[str, float]:
        """Each axis in -1..1 after deadzones, keyboard and all pads combined (clipped)."""
        vals = dict.fromkeys(AXES, 0.0)
        for axis, (pos, neg) in self._key_axes.items():
            vals[axis] += (1.0 if pos in self._held else 0.0) - (1.0 if neg in self._held else 0.0)
        for pad in self.pads.values():
            dz = self.config.deadzone if self.config.deadzone is not None else float(pad.profile.get("deadzone", 0.1))
            for axis, spec in pad.profile.get("axes", {}).items():
                v = _deadzone(pad.axes.get(int(spec["axis"]), 0.0), dz)
                vals[axis] += -v if spec.get("invert") else v
            for axis, spec in pad.profile.get("hat", {}).items():
                v = float(pad.hats.get(int(spec["hat"]), (0, 0))[int(spec["component"])])
                vals[axis] += -v if spec.get("invert") else v
        return {k: max(-1.0, min(1.0, v)) for k, v in vals.items()}

    def command(self) -> TeleopCommand:
        """The held velocity command in the probe frame, scaled by the speed level."""
        import math

        a = self.axes()
        s = self.speed_scale
        v = self.config.max_speed_mm_s * s
        w = math.radians(self.config.max_rate_deg_s) * s
        return TeleopCommand(
            vx_mm_s=a["vx"] * v,
            vy_mm_s=a["vy"] * v,
            vz_mm_s=a["vz"] * v,
            wx_rad_s=a["wx"] * w,
            wy_rad_s=a["wy"] * w,
            wz_rad_s=a["wz"] * w,
        )

    def help_lines(self) -> list[tuple[str, str]]:
        lines = [(str(k), str(v)) for k, v in self.keyboard.get("help", [])]
        if self.pads:
            lines += [(str(k), str(v)) for k, v in next(iter(self.pads.values())).profile.get("help", [])]
        return lines
