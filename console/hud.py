"""The operator window: live B-mode with the detected CCA box, force gauge, state, scan progress, key help.

``Hud.render(model)`` draws one frame of the window onto a pygame surface from a plain ``HudModel``, so it
runs the same with a display, with ``SDL_VIDEODRIVER=dummy`` in tests, and for screenshots (``save``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from device.safety import DEFAULT_FORCE_LIMIT_N

WINDOW = (1280, 760)
STATE_COLOURS = {
    "CONNECT": (90, 90, 140),
    "TELEOP": (40, 120, 200),
    "AUTO_SCAN": (30, 160, 80),
    "ANALYZE": (150, 110, 30),
    "REVIEW": (110, 70, 160),
    "ESTOP": (210, 30, 30),
    "FAULT": (220, 110, 0),
}


@dataclass
class HudModel:
    state: str = "CONNECT"
    state_detail: str = ""
    image: np.ndarray | None = None
    box: tuple[float, float, float, float] | None = None
    box_score: float = 0.0
    detector_name: str = ""
    x_desire_px: float | None = None
    force_n: float = float("nan")
    target_force_n: float | None = None
    force_limit_n: float = DEFAULT_FORCE_LIMIT_N
    progress: float | None = None
    scan_phase: str = ""
    speed_scale: float = 1.0
    link: str = "no robot"
    frames_live_dropped: int = 0
    frames_disk_dropped: int = 0
    frames_recorded: int = 0
    recording: str = ""
    messages: list[str] = field(default_factory=list)
    help: list[tuple[str, str]] = field(default_factory=list)
    mm_per_px: float | None = None


def review_report(m: HudModel) -> Path | None:
    """In REVIEW, the session's report (``<recording>_analysis/report.html``, written after the analysis by
    ``console.app.write_session_report``) when it exists."""
    if m.state != "REVIEW" or not m.recording:
        return None
    rec = Path(m.recording)
    page = rec.with_name(rec.stem + "_analysis") / "report.html"
    return page if page.is_file() else None


class Hud:
    """Draws the operator window. Create after ``pygame.init()``."""

    def __init__(self, surface: Any = None) -> None:
        import pygame

        self.pg = pygame
        if not pygame.font.get_init():
            pygame.font.init()
        self.surface = surface if surface is not None else pygame.Surface(WINDOW)
        self.font = pygame.font.Font(None, 24)
        self.small = pygame.font.Font(None, 20)
        self.big = pygame.font.Font(None, 40)

    def _text(
        self, text: str, pos: tuple[int, int], *, font: Any = None, colour: tuple[int, int, int] = (230, 230, 230)
    ) -> int:
        img = (font or self.font).render(text, True, colour)
        self.surface.blit(img, pos)
        return int(img.get_height())

    def render(self, m: HudModel) -> Any:
        pg = self.pg
        s = self.surface
        s.fill((18, 18, 22))
        w, h = s.get_size()
        panel_x = w - 470
        # ---- B-mode with detection --------------------------------------------------------------
        area = pg.Rect(10, 10, panel_x - 20, h - 20)
        pg.draw.rect(s, (0, 0, 0), area)
        if m.image is not None:
            img = m.image
            rows, cols = img.shape[:2]
            scale = min(area.width / cols, area.height / rows)
            dw, dh = int(cols * scale), int(rows * scale)
            ox, oy = area.x + (area.width - dw) // 2, area.y
            rgb = np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img
            surf = pg.surfarray.make_surface(np.ascontiguousarray(rgb.transpose(1, 0, 2)))
            s.blit(pg.transform.smoothscale(surf, (dw, dh)), (ox, oy))
            if m.x_desire_px is not None:
                xd = ox + int(m.x_desire_px * scale)
                pg.draw.line(s, (0, 170, 255), (xd, oy), (xd, oy + dh), 1)
            if m.box is not None:
                x0, y0, x1, y1 = m.box
                r = pg.Rect(ox + int(x0 * scale), oy + int(y0 * scale), int((x1 - x0) * scale), int((y1 - y0) * scale))
                pg.draw.rect(s, (60, 255, 60), r, 3)
                self._text(f"CCA {m.box_score:.2f}", (r.x, max(r.y - 22, oy)), colour=(60, 255, 60))
            else:
                self._text("no CCA detected", (ox + 10, oy + dh - 30), colour=(255, 180, 60))
            if m.mm_per_px:
                bar = int(10.0 / m.mm_per_px * scale)  # a 10 mm scale bar
                pg.draw.line(s, (220, 220, 220), (ox + 12, oy + dh - 50), (ox + 12 + bar, oy + dh - 50), 3)
                self._text("10 mm", (ox + 12, oy + dh - 46), font=self.small)
            if m.detector_name:
                self._text(f"detector: {m.detector_name}", (ox + 10, oy + 8), font=self.small, colour=(180, 180, 180))
        else:
            self._text("waiting for images...", (area.x + 20, area.y + 20))
        # ---- state banner ---------------------------------------------------------------------------
        x, y = panel_x, 10
        colour = STATE_COLOURS.get(m.state, (80, 80, 80))
        pg.draw.rect(s, colour, pg.Rect(x, y, 460, 54), border_radius=6)
        self._text(m.state.replace("_", " "), (x + 14, y + 12), font=self.big, colour=(255, 255, 255))
        y += 62
        if m.state_detail:
            y += self._text(m.state_detail[:60], (x, y), colour=(255, 230, 150)) + 4
        # ---- force gauge ----------------------------------------------------------------------------
        y += 6
        self._text("contact force", (x, y))
        y += 24
        gauge = pg.Rect(x, y, 440, 26)
        pg.draw.rect(s, (50, 50, 58), gauge)
        full = max(m.force_limit_n * 1.25, 1.0)

        def fx(f: float) -> int:
            return gauge.x + int(np.clip(f / full, 0, 1) * gauge.width)

        if np.isfinite(m.force_n):
            over = m.force_n >= m.force_limit_n
            pg.draw.rect(
                s,
                (220, 40, 40) if over else (240, 190, 40),
                pg.Rect(gauge.x, gauge.y, fx(m.force_n) - gauge.x, gauge.height),
            )
        pg.draw.line(s, (255, 60, 60), (fx(m.force_limit_n), gauge.y - 4), (fx(m.force_limit_n), gauge.bottom + 4), 3)
        if m.target_force_n is not None:
            pg.draw.line(
                s, (0, 200, 255), (fx(m.target_force_n), gauge.y - 6), (fx(m.target_force_n), gauge.bottom + 6), 3
            )
        y = gauge.bottom + 6
        tgt = f"   target {m.target_force_n:.2f} N" if m.target_force_n is not None else ""
        y += (
            self._text(f"measured {m.force_n:.2f} N{tgt}   limit {m.force_limit_n:.0f} N", (x, y), font=self.small) + 10
        )
        # ---- progress -------------------------------------------------------------------------------
        self._text("scan progress" + (f" ({m.scan_phase})" if m.scan_phase else ""), (x, y))
        y += 24
        bar = pg.Rect(x, y, 440, 18)
        pg.draw.rect(s, (50, 50, 58), bar)
        if m.progress is not None:
            pg.draw.rect(
                s, (30, 170, 90), pg.Rect(bar.x, bar.y, int(bar.width * np.clip(m.progress, 0, 1)), bar.height)
            )
            self._text(f"{100 * m.progress:.0f} %", (bar.right - 50, bar.y + 1), font=self.small)
        y = bar.bottom + 12
        # ---- status lines ---------------------------------------------------------------------------
        for line in (
            f"robot: {m.link}",
            f"speed x{m.speed_scale:g}",
            f"recorded frames: {m.frames_recorded}   dropped live: {m.frames_live_dropped}   "
            f"disk: {m.frames_disk_dropped}",
            f"recording: {Path(m.recording).name}" if m.recording else "recording: -",
        ):
            y += self._text(line, (x, y), font=self.small) + 4
        report = review_report(m)
        if report is not None:
            y += self._text(f"report: {report.parent.name}/{report.name}", (x, y), font=self.small,
                            colour=(200, 170, 255)) + 2
            y += self._text("  open it in a browser (carotid report makes it again, --pdf to print)", (x, y),
                            font=self.small, colour=(170, 170, 190)) + 4
        for msg in m.messages[-4:]:
            y += self._text(msg[:64], (x, y), font=self.small, colour=(255, 200, 120)) + 3
        # ---- key help -------------------------------------------------------------------------------
        y = max(y + 8, h - 20 - 19 * min(len(m.help), 14))
        for key, what in m.help[:14]:
            self._text(key, (x, y), font=self.small, colour=(150, 200, 255))
            self._text(what, (x + 120, y), font=self.small, colour=(200, 200, 200))
            y += 19
        return s

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pg.image.save(self.surface, str(path))
        return path
