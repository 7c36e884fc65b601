"""PLUS ``VolumeReconstruction`` settings for :mod:`pipeline.freehand`: the configuration and its hole filling
elements, checked when made (names and defaults as in PLUS's XML; :mod:`pipeline.plus` reads them)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

log = logging.getLogger(__name__)

INTERPOLATIONS = ("NEAREST_NEIGHBOR", "LINEAR")
OPTIMIZATIONS = ("FULL", "PARTIAL", "NONE")
COMPOUNDINGS = ("LATEST", "MEAN", "MAXIMUM")
EXTENT_RULES = ("nearest", "truncate", "ceil")
HOLE_FILLING_TYPES = ("STICK", "GAUSSIAN", "GAUSSIAN_ACCUMULATION", "DISTANCE_WEIGHT_INVERSE", "NEAREST_NEIGHBOR")


@dataclass(frozen=True, kw_only=True)
class HoleFillingElement:
    """One ``HoleFillingElement`` of a PLUS configuration.

    Attributes
    ----------
    type : one of ``HOLE_FILLING_TYPES``.
    size : kernel width in voxels (odd), kernels only.
    stdev : Gaussian standard deviation in voxels (GAUSSIAN, GAUSSIAN_ACCUMULATION).
    min_ratio : the fraction of known voxels in the kernel that must be exceeded (kernels only).
    stick_length_limit : STICK: the longest stick, in voxels, counting both ends and the hole.
    number_of_sticks_to_use : STICK: how many of the shortest sticks are averaged (ties all count).
    """

    type: str
    size: int = 0
    stdev: float = 0.0
    min_ratio: float = 0.0
    stick_length_limit: int = 0
    number_of_sticks_to_use: int = 1

    def __post_init__(self) -> None:
        if self.type not in HOLE_FILLING_TYPES:
            raise ValueError(f"hole filling type {self.type!r} is not one of {', '.join(HOLE_FILLING_TYPES)}")
        if self.type == "STICK":
            if self.stick_length_limit < 1 or self.number_of_sticks_to_use < 1:
                raise ValueError("STICK needs StickLengthLimit >= 1 and NumberOfSticksToUse >= 1")
        elif self.size < 1:
            raise ValueError(f"{self.type} needs Size >= 1 voxel, got {self.size}")
        if self.type.startswith("GAUSSIAN") and not self.stdev > 0:
            raise ValueError(f"{self.type} needs Stdev > 0, got {self.stdev}")


@dataclass(frozen=True, kw_only=True)
class ReconstructionConfig:
    """PLUS ``VolumeReconstruction`` settings (names as in the XML; defaults are PLUS's).

    ``clip_rectangle_*`` are in pixels (origin: column, row); ``fan_*`` in pixels and degrees; the
    reconstruction grid's origin and extent always come from the frames (as PLUS's VolumeReconstructor
    computes them), so ``OutputOrigin``/``OutputExtent`` in an XML are not used. ``extent_rule`` (not a PLUS
    attribute) picks how the last voxel index is rounded from the frames' bounding box (module docstring).
    """

    output_spacing_mm: tuple[float, float, float] = (1.0, 1.0, 1.0)
    interpolation: str = "NEAREST_NEIGHBOR"
    optimization: str = "FULL"
    compounding: str = "MEAN"
    fill_holes: bool = False
    hole_filling: tuple[HoleFillingElement, ...] = ()
    clip_rectangle_origin: tuple[int, int] | None = None
    clip_rectangle_size: tuple[int, int] | None = None
    fan_angles_deg: tuple[float, float] | None = None
    fan_origin_pixel: tuple[float, float] | None = None
    fan_radius_start_pixel: float = 0.0
    fan_radius_stop_pixel: float = 500.0
    pixel_rejection_threshold: float | None = None
    skip_interval: int = 1
    image_frame: str = "Image"
    reference_frame: str = "Reference"
    number_of_threads: int | None = None
    importance_mask_file: str | None = None
    extent_rule: str = "nearest"

    def __post_init__(self) -> None:
        if self.extent_rule not in EXTENT_RULES:
            raise ValueError(f"extent rule {self.extent_rule!r} is not one of {', '.join(EXTENT_RULES)}")
        if len(self.output_spacing_mm) != 3 or not all(s > 0 and math.isfinite(s) for s in self.output_spacing_mm):
            raise ValueError(f"OutputSpacing must be 3 positive numbers (mm), got {self.output_spacing_mm}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"Interpolation {self.interpolation!r} is not one of {', '.join(INTERPOLATIONS)}")
        if self.optimization not in OPTIMIZATIONS:
            raise ValueError(f"Optimization {self.optimization!r} is not one of {', '.join(OPTIMIZATIONS)}")
        if self.compounding == "IMPORTANCE_MASK":
            raise ValueError("CompoundingMode IMPORTANCE_MASK is not supported; use MEAN, MAXIMUM or LATEST")
        if self.compounding not in COMPOUNDINGS:
            raise ValueError(f"CompoundingMode {self.compounding!r} is not one of {', '.join(COMPOUNDINGS)}")
        if self.skip_interval < 1:
            raise ValueError(f"SkipInterval must be >= 1, got {self.skip_interval}")
        if self.fill_holes and not self.hole_filling:
            log.warning("FillHoles is ON without HoleFillingElement: holes will stay 0")
