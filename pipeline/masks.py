"""A sweep's masks kept small: each frame's bounding box and the pixels inside it.

A CCA lumen or an intima-media band covers a few per cent of a transverse frame, so a dense bool stack (N,
rows, cols) of them costs a whole frame's memory per frame for nearly nothing but zeros; the analysis holds
six of them (the CCA masks used, the intima-media, both compensated, and a simulated sweep's two truth masks).
:class:`MaskStack` keeps only each frame's box, about 2-5 % of that, and gives a frame back dense on indexing.

>>> masks = MaskStack(len(frames), frames.shape[1:])
>>> masks[i] = mask                 # bool (rows, cols), stored cropped to its box
>>> m = masks[i]                    # bool (rows, cols), a fresh dense copy
>>> masks.areas()                   # (N,) pixels per frame, without building a frame
>>> dense = np.asarray(masks)       # the dense (N, rows, cols) stack, where a caller wants one

Functions here (:func:`mask_areas`, :func:`to_stack`) take either a :class:`MaskStack` or a dense array, so
callers need not know which one they hold.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np


class MaskStack:
    """Bool masks of N frames of ``shape`` (rows, cols), each stored as its bounding box and the box's pixels.

    Supports ``len``, ``shape`` (N, rows, cols), ``dtype`` (bool), ``masks[i]`` (dense bool (rows, cols)),
    ``masks[i] = m``, slices and index or bool arrays (a new :class:`MaskStack`), iteration, ``np.asarray``
    (the dense stack), ``sum()`` and ``any()`` over everything, and per frame :meth:`areas` and
    :meth:`nonempty`.
    """

    dtype = np.dtype(bool)
    ndim = 3

    def __init__(self, n: int, shape: tuple[int, int]) -> None:
        if n < 0:
            raise ValueError(f"a mask stack needs n >= 0 frames, got {n}")
        self._shape = (int(shape[0]), int(shape[1]))
        self._boxes = np.zeros((int(n), 4), dtype=np.int32)  # r0, r1, c0, c1 (empty frame: all 0)
        self._crops: list[np.ndarray | None] = [None] * int(n)

    @classmethod
    def from_masks(cls, masks: Iterable[np.ndarray], shape: tuple[int, int]) -> MaskStack:
        """A stack of the given frames' masks (anything iterable over bool (rows, cols) arrays)."""
        out = cls(0, shape)
        for m in masks:  # one frame at a time: a generator of frames is never held whole
            out._boxes = np.concatenate([out._boxes, np.zeros((1, 4), dtype=np.int32)])
            out._crops.append(None)
            out[len(out) - 1] = m
        return out

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self._crops), *self._shape)

    @property
    def nbytes(self) -> int:
        """Bytes held by the boxes' pixels (the dense stack would take ``N * rows * cols``)."""
        return int(sum(c.nbytes for c in self._crops if c is not None) + self._boxes.nbytes)

    def __len__(self) -> int:
        return len(self._crops)

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def _index(self, i: Any) -> int:
        k = int(i)
        n = len(self)
        if not -n <= k < n:
            raise IndexError(f"frame {k} out of range for {n} masks")
        return k % n if n else k

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, int | np.integer):
            k = self._index(i)
            out = np.zeros(self._shape, dtype=bool)
            crop = self._crops[k]
            if crop is not None:
                r0, r1, c0, c1 = self._boxes[k]
                out[r0:r1, c0:c1] = crop
            return out
        if isinstance(i, tuple):  # masks[i, rows, cols]: the frame first, then numpy's indexing of it
            return self[i[0]][i[1:]] if isinstance(i[0], int | np.integer) else np.asarray(self)[i]
        idx = np.arange(len(self))[i]
        sub = MaskStack(len(idx), self._shape)
        for j, k in enumerate(idx):
            sub._boxes[j] = self._boxes[k]
            sub._crops[j] = self._crops[k]  # shared: stored crops are never written in place
        return sub

    def __setitem__(self, i: Any, mask: np.ndarray) -> None:
        k = self._index(i)
        m = np.asarray(mask, dtype=bool)
        if m.shape != self._shape:
            raise ValueError(f"mask {m.shape} does not match the stack's frames {self._shape}")
        rows = np.flatnonzero(m.any(axis=1))
        if rows.size == 0:
            self._boxes[k] = 0
            self._crops[k] = None
            return
        cols = np.flatnonzero(m.any(axis=0))
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        self._boxes[k] = (r0, r1, c0, c1)
        self._crops[k] = m[r0:r1, c0:c1].copy()

    def put(self, i: int, r0: int, c0: int, window: np.ndarray) -> None:
        """Set frame ``i`` to ``window`` (bool) placed at row ``r0``, column ``c0``, zero elsewhere; the same as
        ``masks[i] = frame`` without building the dense frame."""
        k = self._index(i)
        w = np.asarray(window, dtype=bool)
        rows = np.flatnonzero(w.any(axis=1))
        if rows.size == 0:
            self._boxes[k] = 0
            self._crops[k] = None
            return
        cols = np.flatnonzero(w.any(axis=0))
        a0, a1, b0, b1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        self._boxes[k] = (r0 + a0, r0 + a1, c0 + b0, c0 + b1)
        self._crops[k] = w[a0:a1, b0:b1].copy()

    def window(self, i: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """Frame ``i``'s mask inside rows r0:r1, columns c0:c1 (bool, that window's shape), without building the
        dense frame."""
        k = self._index(i)
        out = np.zeros((r1 - r0, c1 - c0), dtype=bool)
        crop = self._crops[k]
        if crop is not None:
            br0, br1, bc0, bc1 = (int(v) for v in self._boxes[k])
            a0, a1, b0, b1 = max(br0, r0), min(br1, r1), max(bc0, c0), min(bc1, c1)
            if a1 > a0 and b1 > b0:
                out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = crop[a0 - br0:a1 - br0, b0 - bc0:b1 - bc0]
        return out

    def box(self, i: int) -> tuple[int, int, int, int] | None:
        """Frame ``i``'s bounding box (r0, r1, c0, c1), pixel edges, or None when its mask is empty."""
        k = self._index(i)
        return None if self._crops[k] is None else tuple(int(v) for v in self._boxes[k])  # type: ignore[return-value]

    def areas(self) -> np.ndarray:
        """Pixels of each frame's mask, int64 (N,)."""
        return np.array([0 if c is None else int(np.count_nonzero(c)) for c in self._crops], dtype=np.int64)

    def nonempty(self) -> np.ndarray:
        """bool (N,): frames with any mask pixel."""
        return self.areas() > 0

    def union(self, select: np.ndarray | None = None) -> np.ndarray:
        """bool (rows, cols): the union of the frames' masks (of those ``select`` marks)."""
        out = np.zeros(self._shape, dtype=bool)
        for k, crop in enumerate(self._crops):
            if crop is not None and (select is None or select[k]):
                r0, r1, c0, c1 = self._boxes[k]
                out[r0:r1, c0:c1] |= crop
        return out

    def sum(self) -> int:
        """Mask pixels over every frame."""
        return int(self.areas().sum())

    def any(self) -> bool:
        return bool(self.nonempty().any())

    def copy(self) -> MaskStack:
        out: MaskStack = self[:]
        return out

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = np.zeros(self.shape, dtype=bool)
        for k, crop in enumerate(self._crops):
            if crop is not None:
                r0, r1, c0, c1 = self._boxes[k]
                out[k, r0:r1, c0:c1] = crop
        return out if dtype is None else out.astype(dtype)

    def __repr__(self) -> str:
        n, h, w = self.shape
        return f"MaskStack({n} frames of {h}x{w}, {self.nbytes / 1e6:.1f} MB)"


def to_stack(masks: MaskStack | np.ndarray) -> MaskStack:
    """``masks`` as a :class:`MaskStack` (itself when it is one; a dense bool (N, rows, cols) array is cropped)."""
    if isinstance(masks, MaskStack):
        return masks
    a = np.asarray(masks)
    if a.ndim != 3:
        raise ValueError(f"masks must be (N, rows, cols), got shape {a.shape}")
    out = MaskStack(len(a), (a.shape[1], a.shape[2]))
    for i in range(len(a)):
        out[i] = a[i]
    return out


def mask_areas(masks: MaskStack | np.ndarray) -> np.ndarray:
    """Pixels of each frame's mask (N,), int64, for a :class:`MaskStack` or a dense stack."""
    if isinstance(masks, MaskStack):
        return masks.areas()
    a = np.asarray(masks, dtype=bool)
    return a.reshape(len(a), -1).sum(axis=1).astype(np.int64)
