"""What a CCA detector answers: :class:`Detection`, one box and a score (or None: no CCA in view).

Its own module, without torch, so that the classical stand-in (``console.standin``), which runs where the
learned detector (``pipeline.detect``, which re-exports it) cannot be loaded, returns the same type.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np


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


class CCADetector(Protocol):
    """What the console steers by: a callable from a B-mode frame (uint8, (H, W) or (H, W, 3)) to the CCA's
    box or None. The learned detector (``pipeline.detect.Detector``), its frame-rate wrapper
    (``pipeline.tracking.TrackingDetector``) and the classical stand-in (``console.standin``) all are; a
    ``name`` attribute, where there is one, is shown to the operator."""

    def __call__(self, image: np.ndarray) -> Detection | None: ...
