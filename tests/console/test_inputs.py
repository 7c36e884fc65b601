"""Keyboard and gamepad mapping: posted events, a virtual SDL gamepad, profiles as data, hot-plug."""

from __future__ import annotations

import ctypes
import glob
import os

import pytest

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"
os.environ["SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS"] = "1"

import pygame

from console.inputs import Action, InputMapper, TeleopConfig, load_profile, profile_for


@pytest.fixture
def pg():
    pygame.init()
    pygame.display.set_mode((64, 64))
    pygame.event.clear()
    yield pygame
    pygame.quit()


def _pump(mapper: InputMapper) -> list[Action]:
    out: list[Action] = []
    for e in pygame.event.get():
        out += mapper.handle(e)
    return out


def test_keyboard_keys_map_to_velocities_and_actions(pg) -> None:  # type: ignore[no-untyped-def]
    m = InputMapper(TeleopConfig(max_speed_mm_s=4.0))
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_RIGHT))
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_w))
    _pump(m)
    c = m.command()
    assert c.vx_mm_s == pytest.approx(4.0) and c.vz_mm_s == pytest.approx(4.0) and c.vy_mm_s == 0.0
    pg.event.post(pg.event.Event(pg.KEYUP, key=pg.K_RIGHT))
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_SPACE))
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_RETURN))
    actions = _pump(m)
    assert actions == [Action.ESTOP, Action.START_SCAN]
    assert m.command().vx_mm_s == 0.0
    pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_EQUALS))
    _pump(m)
    assert m.speed_scale == 1.5 and m.command().vz_mm_s == pytest.approx(6.0)


def test_posted_gamepad_events_follow_the_profile(pg) -> None:  # type: ignore[no-untyped-def]
    m = InputMapper(TeleopConfig(max_speed_mm_s=4.0))
    # Left stick pushed up (negative SDL y): +y along the neck (the profile inverts it); inside deadzone: 0.
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, instance_id=7, joy=7, axis=1, value=-1.0))
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, instance_id=7, joy=7, axis=0, value=0.05))
    pg.event.post(pg.event.Event(pg.JOYBUTTONDOWN, instance_id=7, joy=7, button=1))
    actions = _pump(m)
    c = m.command()
    assert c.vy_mm_s == pytest.approx(4.0) and c.vx_mm_s == 0.0
    assert actions == [Action.ESTOP]  # B on the Xbox layout


@pytest.mark.expect_log(r"matches no profile")
def test_profiles_are_data_and_match_by_name() -> None:
    xbox, ps = load_profile("xbox"), load_profile("playstation")
    assert profile_for("Xbox Wireless Controller", [xbox, ps])["name"] == xbox["name"]
    assert profile_for("Sony Interactive Entertainment Wireless Controller", [xbox, ps])["name"] == ps["name"]
    assert profile_for("Some Unknown Pad", [xbox, ps])["name"] == xbox["name"]
    assert xbox["buttons"]["estop"] != xbox["buttons"]["start_scan"]
    with pytest.raises(ValueError, match="no controller profile"):
        load_profile("nintendo64")


def _sdl():  # type: ignore[no-untyped-def]
    libs = glob.glob(os.path.join(os.path.dirname(pygame.__file__), "..", "pygame.libs", "libSDL2-2*"))
    if not libs:
        pytest.skip("pygame's bundled SDL library not found")
    return ctypes.CDLL(libs[0])


@pytest.mark.expect_log(r"matches no profile", r"unplugged: its inputs are zeroed")
def test_virtual_gamepad_through_sdl_and_hot_unplug(pg) -> None:  # type: ignore[no-untyped-def]
    sdl = _sdl()
    sdl.SDL_JoystickAttachVirtual.restype = ctypes.c_int
    index = sdl.SDL_JoystickAttachVirtual(1, 6, 12, 1)  # SDL_JOYSTICK_TYPE_GAMECONTROLLER, 6 axes, 12 buttons, 1 hat
    if index < 0:
        pytest.skip("SDL could not attach a virtual joystick here")
    sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
    handle = ctypes.c_void_p(sdl.SDL_JoystickOpen(index))
    m = InputMapper(TeleopConfig(max_speed_mm_s=4.0))
    try:
        _pump(m)  # JOYDEVICEADDED
        assert m.pads, "the virtual gamepad was not seen as plugged in"
        sdl.SDL_JoystickSetVirtualAxis(handle, 0, ctypes.c_int16(32767))  # left stick full right
        sdl.SDL_JoystickSetVirtualButton(handle, 0, 1)  # A
        sdl.SDL_JoystickUpdate()
        actions = _pump(m)
        assert m.command().vx_mm_s == pytest.approx(4.0, rel=0.01)
        assert Action.START_SCAN in actions
    finally:
        sdl.SDL_JoystickClose(handle)
        sdl.SDL_JoystickDetachVirtual(index)
    _pump(m)  # JOYDEVICEREMOVED
    assert not m.pads and m.command().vx_mm_s == 0.0
