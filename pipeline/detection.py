"""What a CCA detector answers: :class:`Detection`, one box and a score (or None: no CCA in view).

Its own module, without torch, so that the classical stand-in (``console.standin``), which runs where the
learned detector (``pipeline.detect``, which re-exports it) cannot be loaded, returns the same type.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Detection:
    """A detected CCA: box in input-image pixels (pixel edges; covers columns x0..x1, rows y0..y1) and score."""

    x0: float
    y0: float
    x1: float
    y1: float
    score: float

    @property
    def centre(self) -> tuple[float, float]:
        """Box centre (x, y) = (col, row) in pixels."""
        return (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0

    def box(self) -> tuple[float, float, float, float]:
        return (self.x0, self.y0, self.x1, self.y1)
