"""Voxel volumes from a sweep by stacking (seed §II.D.3): each frame becomes a slice at its probe position.

The paper does not use a freehand reconstruction algorithm: the probe's in-plane motion is known from its
pose and the frames (after motion compensation) are "directly stacked to form 3D voxel data". Here that is
:class:`StackReconstructor`, which also serves live use: ``add(frame, pose)`` places one frame and returns
what changed (:class:`SliceUpdate`); ``volume()`` assembles the grid at any time. A PLUS-style freehand
(pixel-nearest-neighbour / hole-filling) reconstructor can live beside it in this module.

Volume frame V (mm). Its axes are those of a reference probe pose ``R`` (frame 0 of a sweep): x along x_e
(image columns, lateral), y along y_e (the scan, out of plane), z along z_e (image rows, depth). Voxel
``data[i, k, j]`` (row i, slice k, column j) is centred at V = (j * mm_per_col, k * slice_mm, i * mm_per_row),
and ``base_from_volume`` maps V to the robot base B. Array order (z, y, x) is also MetaImage's order, so
``write_mha`` writes it as is.

Placement of a frame with pose P: the probe frame E maps into the reference frame by ``inv(R) @ P``; the
in-plane part (x, z) is an affine map of the pixel grid, applied with bilinear interpolation (labels: nearest),
and the slice is the nearest one to the frame centre's y. A slice keeps the frame closest to its centre;
slices no frame reached are interpolated from their neighbours (linearly; labels: nearest) when the gap is at
most ``max_gap_mm``. Tilts out of the image plane are not modelled (a stack assumes parallel frames); the
reconstructor warns when a frame's plane spans more than one slice.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from device.frames import centre_col, probe_from_pixel
from pipeline import volumes

log = logging.getLogger(__name__)


@dataclass
class StackVolume:
    """The stacked sweep: a voxel grid in the volume frame V, placed in the robot base (see the module docstring).

    Not :class:`pipeline.volumes.Volume`, an image file's content (2-D or 3-D, components, header fields, in
    the file's world frame): this one is always 3-D, rigidly posed in the base frame B and knows which slices
    got a frame. Both index ``data`` (z, y, x) with ``spacing_mm`` (x, y, z); :meth:`as_image` gives the file
    image.

    Attributes
    ----------
    data : (rows, slices, cols) voxels, array order (z, y, x).
    spacing_mm : (x, y, z) voxel spacing = (mm_per_col, slice_mm, mm_per_row).
    base_from_volume : 4x4, maps V (mm) into the base frame B.
    filled : bool (slices,) slices that received a frame (the others were interpolated or are empty).
    """

    data: np.ndarray
    spacing_mm: tuple[float, float, float]
    base_from_volume: np.ndarray
    filled: np.ndarray

    @property
    def origin_mm(self) -> np.ndarray:
        """Position in B of the centre of voxel (0, 0, 0), mm."""
        return self.base_from_volume[:3, 3].copy()

    @property
    def direction(self) -> np.ndarray:
        """3x3 direction cosines: columns are the x, y, z axes of V in B."""
        return self.base_from_volume[:3, :3].copy()

    @property
    def voxel_volume_mm3(self) -> float:
        sx, sy, sz = self.spacing_mm
        return float(sx * sy * sz)

    def as_image(self) -> volumes.Volume:
        """This grid as a :class:`pipeline.volumes.Volume` (what MetaImage and NRRD files hold), in the base frame."""
        return volumes.make_volume(self.data, self.spacing_mm, self.origin_mm, self.direction)

    def voxel_to_base(self, ijk: np.ndarray) -> np.ndarray:
        """Base-frame positions (M, 3) mm of voxel indices (M, 3) given as (i=row, k=slice, j=col)."""
        ijk = np.asarray(ijk, dtype=np.float64)
        sx, sy, sz = self.spacing_mm
        v = np.stack([ijk[:, 2] * sx, ijk[:, 1] * sy, ijk[:, 0] * sz, np.ones(len(ijk))], -1)
        return (v @ self.base_from_volume.T)[:, :3]





@dataclass(frozen=True)
class SliceUpdate:
    """What one :meth:`StackReconstructor.add` changed.

    Attributes
    ----------
    slice_index : index of the slice along the scan, relative to the reference pose (may be negative).
    position_mm : the frame's position along the scan (y of V relative to the reference pose), mm.
    stored : whether the frame became the slice's content (it is the closest frame to the slice centre).
    image : uint8 (rows, cols) the slice's in-plane content after placement (the grid's rows and columns).
    labels : uint8 (rows, cols) or None: label slice (e.g. 1 lumen, 2 intima-media).
    """

    slice_index: int
    position_mm: float
    stored: bool
    image: np.ndarray
    labels: np.ndarray | None


class StackReconstructor:
    """Stacks frames into a voxel grid by their probe poses (paper §II.D.3); incremental.

    Parameters
    ----------
    image_shape : (rows, cols) of the frames.
    mm_per_row, mm_per_col : pixel spacing, mm (also the in-plane voxel spacing).
    reference_base_from_probe : 4x4 pose that defines the volume's axes (usually the first frame's).
    slice_mm : voxel spacing along the scan, mm.
    x_range_mm, z_range_mm : in-plane extent of the grid in the reference image plane, (min, max) mm of x_e
        and z_e; default: the reference image plus ``margin_mm`` on every side (live use, where the sweep is
        not known yet). :meth:`for_poses` computes them from a whole sweep.
    max_gap_mm : empty slices between filled ones are interpolated when the gap is at most this long.
    """

    def __init__(
        self, *, image_shape: tuple[int, int], mm_per_row: float, mm_per_col: float,
        reference_base_from_probe: np.ndarray, slice_mm: float,
        x_range_mm: tuple[float, float] | None = None, z_range_mm: tuple[float, float] | None = None,
        margin_mm: float = 5.0, max_gap_mm: float = 1.0,
    ) -> None:
        rows, cols = (int(image_shape[0]), int(image_shape[1]))
        if rows < 1 or cols < 1:
            raise ValueError(f"image_shape must be positive, got {image_shape}")
        if not (mm_per_row > 0 and mm_per_col > 0 and slice_mm > 0):
            raise ValueError("pixel spacing and slice_mm must be > 0 mm")
        ref = np.asarray(reference_base_from_probe, dtype=np.float64)
        if ref.shape != (4, 4):
            raise ValueError(f"reference_base_from_probe must be 4x4, got {ref.shape}")
        self.image_shape = (rows, cols)
        self.mm_per_row = float(mm_per_row)
        self.mm_per_col = float(mm_per_col)
        self.slice_mm = float(slice_mm)
        self.max_gap_mm = float(max_gap_mm)
        self.reference = ref
        self._ref_from_base = np.linalg.inv(ref)
        half_w = centre_col(cols) * mm_per_col
        xr = x_range_mm if x_range_mm is not None else (-half_w - margin_mm, half_w + margin_mm)
        zr = z_range_mm if z_range_mm is not None else (-margin_mm, (rows - 1) * mm_per_row + margin_mm)
        if not (xr[1] > xr[0] and zr[1] > zr[0]):
            raise ValueError(f"empty in-plane range x {xr}, z {zr}")
        self.x_min = float(xr[0])
        self.z_min = float(zr[0])
        self.grid_cols = int(np.ceil((xr[1] - xr[0]) / mm_per_col - 1e-6)) + 1
        self.grid_rows = int(np.ceil((zr[1] - zr[0]) / mm_per_row - 1e-6)) + 1
        self._slices: dict[int, tuple[float, np.ndarray | None, np.ndarray | None]] = {}
        # Slices k0..k0 + n - 1 written straight into the volume's arrays (for_poses knows them in advance):
        # (k0, B-mode planes (rows, n, cols), label planes); the dict then keeps only each slice's distance.
        self._reserved: tuple[int, np.ndarray, np.ndarray] | None = None
        self._reserved_labels = False
        self._warned_tilt = False
        self._warned_clip = False

    def _reserve(self, k0: int, k1: int) -> None:
        """Place the slices k0..k1 straight into preallocated volume arrays: no slice is held twice (np.zeros
        takes no memory until written, so a label array no frame fills costs nothing)."""
        shape = (self.grid_rows, k1 - k0 + 1, self.grid_cols)
        self._reserved = (k0, np.zeros(shape, dtype=np.uint8), np.zeros(shape, dtype=np.uint8))

    def _unreserve(self) -> None:
        """Back to one array per slice (a frame fell outside the reserved slices)."""
        if self._reserved is None:
            return
        k0, img, lab = self._reserved
        for k, (dist, _, _) in list(self._slices.items()):
            self._slices[k] = (dist, img[:, k - k0, :].copy(),
                               lab[:, k - k0, :].copy() if self._reserved_labels else None)
        self._reserved = None

    @classmethod
    def for_poses(
        cls, base_from_probe: np.ndarray, *, image_shape: tuple[int, int], mm_per_row: float, mm_per_col: float,
        slice_mm: float | None = None, max_gap_mm: float = 1.0,
    ) -> StackReconstructor:
        """A reconstructor whose grid covers every frame of a sweep; ``slice_mm`` defaults to the median
        frame step along the scan."""
        poses = np.asarray(base_from_probe, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
            raise ValueError(f"base_from_probe must be (N, 4, 4), got {poses.shape}")
        rows, cols = image_shape
        ref_from_base = np.linalg.inv(poses[0])
        half_w = centre_col(cols) * mm_per_col
        corners = np.array([[-half_w, 0, 0, 1], [half_w, 0, 0, 1], [-half_w, 0, (rows - 1) * mm_per_row, 1],
                            [half_w, 0, (rows - 1) * mm_per_row, 1]], dtype=np.float64)
        pts = np.einsum("ij,njk,mk->nmi", ref_from_base, poses, corners)[..., :3]
        x = pts[..., 0]
        z = pts[..., 2]
        y = (ref_from_base[None] @ poses)[:, 1, 3]
        if slice_mm is None:
            steps = np.abs(np.diff(y))
            steps = steps[steps > 1e-6]
            slice_mm = float(np.median(steps)) if steps.size else min(mm_per_row, mm_per_col)
            slice_mm = max(slice_mm, 0.25 * min(mm_per_row, mm_per_col))
        rec = cls(image_shape=image_shape, mm_per_row=mm_per_row, mm_per_col=mm_per_col,
                  reference_base_from_probe=poses[0], slice_mm=slice_mm, max_gap_mm=max_gap_mm,
                  x_range_mm=(float(x.min()), float(x.max())), z_range_mm=(float(z.min()), float(z.max())))
        # The sweep's slices are known: frames go straight into the volume (its memory once, not twice).
        ks = [int(np.round(rec._placement(pose)[1] / rec.slice_mm)) for pose in poses]
        rec._reserve(min(ks), max(ks))
        return rec

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of a slice."""
        return self.grid_rows, self.grid_cols

    def _placement(self, base_from_probe: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Affine 2x3 from frame pixel (col, row) to grid (col, row); the frame centre's y; its y span."""
        rows, cols = self.image_shape
        rel = self._ref_from_base @ np.asarray(base_from_probe, dtype=np.float64)
        rot, t = rel[:3, :3], rel[:3, 3]
        sx, sz = self.mm_per_col, self.mm_per_row
        # Probe coordinates (x_e, z_e) of pixel (c, r, 1): rows x and z, columns col, row and 1 of the mapping.
        to_probe = probe_from_pixel(cols, sz, sx)[np.ix_([0, 2], [0, 1, 3])]
        a = rot[np.ix_([0, 2], [0, 2])] @ to_probe
        a[:, 2] += t[[0, 2]]
        to_grid = np.array([[1.0 / sx, 0.0, -self.x_min / sx], [0.0, 1.0 / sz, -self.z_min / sz]])
        mat = to_grid[:, :2] @ a
        mat[:, 2] += to_grid[:, 2]
        centre = rot @ np.array([0.0, 0.0, (rows - 1) / 2.0 * sz]) + t
        span = abs(rot[1, 0]) * (cols - 1) * sx + abs(rot[1, 2]) * (rows - 1) * sz
        return mat, float(centre[1]), float(span)

    def add(self, image: np.ndarray, base_from_probe: np.ndarray, *, labels: np.ndarray | None = None) -> SliceUpdate:
        """Place one frame (uint8 (rows, cols)) with its pose; ``labels`` uint8 (rows, cols) travel with it."""
        image = np.asarray(image)
        if image.shape != self.image_shape or image.dtype != np.uint8:
            raise ValueError(f"frame must be uint8 {self.image_shape}, got {image.dtype} {image.shape}")
        if labels is not None and np.asarray(labels).shape != self.image_shape:
            raise ValueError(f"labels must be {self.image_shape}, got {np.asarray(labels).shape}")
        mat, y, span = self._placement(base_from_probe)
        if span > self.slice_mm and not self._warned_tilt:
            log.warning("a frame's plane spans %.2f mm along the scan (> one %.2f mm slice): the probe is tilted "
                        "out of plane, which stacking does not model", span, self.slice_mm)
            self._warned_tilt = True
        k = int(np.round(y / self.slice_mm))
        dist = abs(y - k * self.slice_mm)
        size = (self.grid_cols, self.grid_rows)
        placed = cv2.warpAffine(image, mat, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
        placed_labels = None
        if labels is not None:
            placed_labels = cv2.warpAffine(np.asarray(labels, dtype=np.uint8), mat, size, flags=cv2.INTER_NEAREST,
                                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if not self._warned_clip:
            corners = mat @ np.array([[0, 0, 1], [image.shape[1] - 1, image.shape[0] - 1, 1]], dtype=float).T
            outside = corners[0].max() > self.grid_cols - 0.5 or corners[1].max() > self.grid_rows - 0.5
            if corners.min() < -0.5 or outside:
                log.warning("a frame reaches outside the volume's in-plane extent and is clipped; "
                            "widen margin_mm or build the reconstructor with for_poses()")
                self._warned_clip = True
        old = self._slices.get(k)
        stored = old is None or dist < old[0]
        if self._reserved is not None and not 0 <= k - self._reserved[0] < self._reserved[1].shape[1]:
            self._unreserve()
        if self._reserved is not None:
            k0, img, lab = self._reserved
            if stored:
                img[:, k - k0, :] = placed
                if placed_labels is not None:
                    lab[:, k - k0, :] = placed_labels
                    self._reserved_labels = True
                self._slices[k] = (dist, None, None)
            else:
                placed = img[:, k - k0, :].copy()
                placed_labels = lab[:, k - k0, :].copy() if self._reserved_labels else None
        elif stored:
            self._slices[k] = (dist, placed, placed_labels)
        else:
            assert old is not None and old[1] is not None
            placed, placed_labels = old[1], old[2]
        return SliceUpdate(slice_index=k, position_mm=y, stored=stored, image=placed, labels=placed_labels)

    def __len__(self) -> int:
        return len(self._slices)

    def _assemble(self, which: int, fill_gaps: bool, consume: bool = False) -> StackVolume:
        if not self._slices:
            raise ValueError("no frames added: the volume is empty")
        keys = sorted(self._slices)
        k0, k1 = keys[0], keys[-1]
        n = k1 - k0 + 1
        filled = np.zeros(n, dtype=bool)
        if self._reserved is not None:
            if which == 2 and not self._reserved_labels:
                raise ValueError("no labels were added with the frames")
            r0, planes = self._reserved[0], (self._reserved[1] if which == 1 else self._reserved[2])
            whole = k0 == r0 and n == planes.shape[1]
            data = planes if consume and whole else np.ascontiguousarray(planes[:, k0 - r0:k1 - r0 + 1, :].copy())
            filled[np.asarray(keys) - k0] = True
            keys = []  # nothing left to copy
        else:
            data = np.zeros((self.grid_rows, n, self.grid_cols), dtype=np.uint8)
        for k in keys:
            plane = self._slices[k][which]
            if plane is None:
                raise ValueError("no labels were added with the frames")
            data[:, k - k0, :] = plane
            filled[k - k0] = True
            if consume:  # the slice is in the volume now: let it go (the volume at the peak, not twice it)
                entry = self._slices[k]
                self._slices[k] = (entry[0], None, entry[2]) if which == 1 else (entry[0], entry[1], None)
        if fill_gaps:
            max_gap = int(np.floor(self.max_gap_mm / self.slice_mm))
            idx = np.flatnonzero(filled)
            for a, b in itertools.pairwise(idx):
                if 1 < b - a <= max_gap + 1:
                    for m in range(a + 1, b):
                        w = (m - a) / (b - a)
                        if which == 1:
                            data[:, m, :] = np.rint((1 - w) * data[:, a, :] + w * data[:, b, :]).astype(np.uint8)
                        else:
                            data[:, m, :] = data[:, a if w < 0.5 else b, :]
        offset = np.eye(4)
        offset[:3, 3] = (self.x_min, k0 * self.slice_mm, self.z_min)
        return StackVolume(data=data, spacing_mm=(self.mm_per_col, self.slice_mm, self.mm_per_row),
                      base_from_volume=self.reference @ offset, filled=filled)

    def volume(self, *, fill_gaps: bool = True) -> StackVolume:
        """The B-mode volume so far (uint8, see :class:`StackVolume`)."""
        return self._assemble(1, fill_gaps)

    def label_volume(self, *, fill_gaps: bool = True) -> StackVolume:
        """The label volume so far (uint8), on the same grid as :meth:`volume`."""
        return self._assemble(2, fill_gaps)

    def take_volumes(self, *, fill_gaps: bool = True) -> tuple[StackVolume, StackVolume | None]:
        """:meth:`volume` and :meth:`label_volume` (None when no labels were added) at the end of a sweep,
        each slice let go as it is copied in, so that the peak memory is the volumes', not twice theirs; the
        reconstructor is empty afterwards."""
        has_labels = self._reserved_labels if self._reserved is not None else \
            any(entry[2] is not None for entry in self._slices.values())
        volume = self._assemble(1, fill_gaps, consume=True)
        labels = self._assemble(2, fill_gaps, consume=True) if has_labels else None
        self._slices.clear()
        self._reserved = None
        return volume, labels


def stack_sweep(
    frames: np.ndarray, base_from_probe: np.ndarray, *, mm_per_row: float, mm_per_col: float,
    labels: np.ndarray | None = None, slice_mm: float | None = None, max_gap_mm: float = 1.0,
) -> tuple[StackVolume, StackVolume | None]:
    """Stack a whole sweep: (B-mode volume, label volume or None). Frames uint8 (N, rows, cols)."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (N, rows, cols), got {frames.dtype} {frames.shape}")
    if len(base_from_probe) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(base_from_probe)} poses")
    rec = StackReconstructor.for_poses(base_from_probe, image_shape=frames.shape[1:], mm_per_row=mm_per_row,
                                       mm_per_col=mm_per_col, slice_mm=slice_mm, max_gap_mm=max_gap_mm)
    for i in range(len(frames)):
        rec.add(frames[i], base_from_probe[i], labels=None if labels is None else labels[i])
    return rec.volume(), (rec.label_volume() if labels is not None else None)
