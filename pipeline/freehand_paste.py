"""Pasting one frame for :mod:`pipeline.freehand`: which pixels are pasted (clip rectangle, fan, rejection
threshold), their voxel positions and trilinear weights in PLUS's arithmetic, as events (voxel, value, weight)
in PLUS's order; LINEAR MEAN pastes straight into the buffers with the compiled loop of
:mod:`pipeline.freehand_mean`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.freehand_arith import FIX_BITS, FIX_HALF, FIX_ONE, MAGIC, fix, floor_d, fmul, round_d
from pipeline.freehand_config import ReconstructionConfig
from pipeline.freehand_grid import clip_bounds


def pixel_mask(frame_shape: tuple[int, int], config: ReconstructionConfig) -> np.ndarray:
    """bool (rows, cols): pixels inside the clip rectangle and the fan, as PLUS's insertion selects them."""
    rows, cols = frame_shape
    x0, x1, y0, y1 = clip_bounds(frame_shape, config)
    mask = np.zeros((rows, cols), dtype=bool)
    angles = config.fan_angles_deg or (0.0, 0.0)
    left, right = sorted(math.tan(math.radians(a)) for a in angles)  # in-plane spacing is 1 pixel
    fan = left != 0.0 or right != 0.0
    if not fan:
        mask[y0: y1 + 1, x0: x1 + 1] = True
        return mask
    fo = config.fan_origin_pixel or (0.0, 0.0)
    r0sq = config.fan_radius_start_pixel ** 2
    r1sq = config.fan_radius_stop_pixel ** 2
    if config.optimization == "NONE":
        # The unoptimised path tests every pixel.
        uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
        x = uu - fo[0]
        y = vv - fo[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = x / y
            out = (y < 0) | (t < left) | (t > right)
        d2 = x * x + y * y
        out |= (d2 < r0sq) | (d2 > r1sq)
        mask[y0: y1 + 1, x0: x1 + 1] = ~out[y0: y1 + 1, x0: x1 + 1]
        return mask

    def fl(v: float) -> int:  # igsioMath::Floor on a Python float (same IEEE arithmetic)
        return int(math.floor(v + MAGIC) - MAGIC)

    for row in range(rows):
        xs, xe = 0, cols - 1
        yr = row - fo[1]
        skip: tuple[int, int] | None = None
        xs = max(xs, -fl(-(left * yr + fo[0] + 1)))
        xe = min(xe, fl(right * yr + fo[0] - 1))
        depth2 = yr * yr
        if r1sq - depth2 < 0:
            continue
        dstop = math.sqrt(r1sq - depth2)
        xs = max(xs, -fl(-(fo[0] - dstop + 1)))
        xe = min(xe, fl(fo[0] + dstop - 1))
        if r0sq - depth2 > 0:
            dstart = math.sqrt(r0sq - depth2)
            skip = (-fl(-(fo[0] - dstart + 1)), fl(fo[0] + dstart - 1))
        xs, xe = max(xs, x0), min(xe, x1)
        if xs > xe or row < y0 or row > y1:
            continue
        if skip is not None:
            s0, s1 = skip
            if s0 < xs:
                if xs < s1 + 1:
                    xs = s1 + 1
                skip = None
            elif s1 > xe:
                if xe > s0 - 1:
                    xe = s0 - 1
                skip = None
        if xs > xe:
            continue
        mask[row, xs: xe + 1] = True
        if skip is not None:
            mask[row, skip[0]: skip[1] + 1] = False
    return mask


@dataclass
class Events:
    keys: np.ndarray  # int flat voxel index, (z, y, x) order
    values: np.ndarray  # int32 pixel value
    weights: np.ndarray | None  # LINEAR: fixed-point int32 (FULL) or float64 weights; None for NN
    order: np.ndarray | None = None  # PLUS's processing order (pixel * 8 + corner) when not listed in it
    blocks: list[np.ndarray] | None = None  # with ``order``: events come in 8 corner blocks of these pixels


@dataclass
class CornerEvents:
    """LINEAR MEAN events of one frame: pixel ``p``'s corner ``c`` (c-th in PLUS's corner order) adds
    ``values[p]`` with weight ``weights[c, p]`` to voxel ``base[p] + offsets[c]``; PLUS's order is
    ``p * 8 + c``. Zero weights are no events."""

    base: np.ndarray  # (n,) flat voxel index of the pixel's first corner
    values: np.ndarray  # (n,) int32
    weights: np.ndarray  # (8, n): fixed-point int (FULL) or float64
    offsets: np.ndarray  # (8,) flat voxel offsets of the corners


class Paster:
    """Maps frames to voxel events, in PLUS's order, for one grid and configuration."""

    def __init__(self, frame_shape: tuple[int, int], origin: np.ndarray, dims: tuple[int, int, int],
                 config: ReconstructionConfig) -> None:
        self.config = config
        self.dims = dims
        x0, x1, y0, y1 = clip_bounds(frame_shape, config)
        self.window = (slice(y0, y1 + 1), slice(x0, x1 + 1))
        mask = pixel_mask(frame_shape, config)[self.window]
        self.mask = None if mask.all() else mask.reshape(-1)
        self.v = np.arange(y0, y1 + 1, dtype=np.int64)
        self.u = np.arange(x0, x1 + 1, dtype=np.int64)
        spacing = np.asarray(config.output_spacing_mm, dtype=np.float64)
        t = np.eye(4)
        t[:3, 3] = origin
        s = np.diag([*spacing, 1.0])
        self.volume_from_reference = np.linalg.inv(t @ s)
        self.linear = config.interpolation == "LINEAR"
        self.fixed = config.optimization == "FULL"
        n_vox = dims[0] * dims[1] * dims[2]
        self.key_dtype = np.int32 if n_vox < 2**31 - 1 else np.int64
        # LINEAR MAXIMUM never changes a voxel (value or accumulation) with a 0 pixel: the volume starts at 0
        # and PLUS's test is ">". (NEAREST_NEIGHBOR MAXIMUM does set the accumulation for 0 pixels.)
        self.drop_zero = config.compounding == "MAXIMUM" and self.linear
        self._keep: np.ndarray | None = None  # the window's pixels to paste, (rows, cols), for LINEAR MEAN

    def _positions(self, m: np.ndarray) -> list[np.ndarray]:
        """Voxel coordinates of the window's pixels, (rows, cols) per axis: fixed-point int or float64."""
        v, u = self.v, self.u
        if self.fixed:
            f = fix(m[:3, :])
            big = np.abs(f[:, 3]) + abs(int(v[-1])) * np.abs(f[:, 1]) + abs(int(u[-1])) * np.abs(f[:, 0])
            dt = np.int32 if int(big.max()) < 2**30 else np.int64
            return [((f[i, 3] + v * f[i, 1]).astype(dt)[:, None] + (u * f[i, 0]).astype(dt)[None, :])
                    for i in range(3)]
        vf, uf = v.astype(np.float64), u.astype(np.float64)
        if self.config.optimization == "PARTIAL":
            return [(m[i, 3] + vf * m[i, 1])[:, None] + (uf * m[i, 0])[None, :] for i in range(3)]
        return [((m[i, 0] * uf)[None, :] + (m[i, 1] * vf)[:, None] + m[i, 2] * 0.0) + m[i, 3] for i in range(3)]

    def paste_linear_mean(self, frame: np.ndarray, image_to_reference: np.ndarray, out: np.ndarray,
                          acc: np.ndarray) -> int:
        """LINEAR MEAN: paste one frame into the flat ``out`` / ``acc`` in place with PLUS's insertion loop,
        compiled (:mod:`pipeline.freehand_mean`): positions, weights and running means exactly as
        :meth:`events` and ``Compounder`` compute them. Returns the number of insertions."""
        from pipeline.freehand_mean import paste_linear_mean

        if self._keep is None:
            shape = (len(self.v), len(self.u))
            self._keep = np.ones(shape, dtype=bool) if self.mask is None else self.mask.reshape(shape)
        m = self.volume_from_reference @ np.asarray(image_to_reference, dtype=np.float64)
        return paste_linear_mean(out, acc, frame[self.window], self._keep, self.config.pixel_rejection_threshold,
                                 int(self.u[0]), int(self.v[0]), m, self.config.optimization, self.dims)

    def events(self, frame: np.ndarray, image_to_reference: np.ndarray) -> Events | CornerEvents:
        """The frame's events in PLUS's order (LINEAR MEAN: :class:`CornerEvents`, which
        :meth:`paste_linear_mean` pastes without listing them)."""
        cfg = self.config
        vals = frame[self.window].reshape(-1).astype(np.int32)
        m = self.volume_from_reference @ np.asarray(image_to_reference, dtype=np.float64)
        pos = [p.reshape(-1) for p in self._positions(m)]
        keep = self.mask
        if cfg.pixel_rejection_threshold is not None:
            rej = vals >= cfg.pixel_rejection_threshold
            keep = rej if keep is None else keep & rej
        if self.drop_zero:
            nz = vals > 0
            keep = nz if keep is None else keep & nz
        if keep is not None:
            vals = vals[keep]
            pos = [p[keep] for p in pos]
        dx, dy, dz = self.dims
        kd = self.key_dtype
        if not self.linear:
            idx: list[Any] = ([(p + FIX_HALF) >> FIX_BITS for p in pos] if self.fixed
                              else [round_d(p) for p in pos])
            ok = _inside(idx, (dx, dy, dz))
            if ok is not None:
                idx = [i[ok] for i in idx]
                vals = vals[ok]
            keys = (idx[2].astype(kd) * dy + idx[1]) * dx + idx[0]
            return Events(keys=keys.astype(kd, copy=False), values=vals, weights=None)
        # Pixels that round outside the grid are skipped (vtkUltraFindExtent), then the trilinear bounds check
        # drops those whose 8 corners are not all inside.
        rnd: list[Any]
        i0: list[Any]
        fr: list[Any]
        if self.fixed:
            rnd = [(p + FIX_HALF) >> FIX_BITS for p in pos]
            i0 = [p >> FIX_BITS for p in pos]
            fr = [p & (FIX_ONE - 1) for p in pos]
        else:
            rnd = [round_d(p) for p in pos]
            i0 = [floor_d(p) for p in pos]
            fr = [p - i for p, i in zip(pos, i0, strict=True)]
        ok = _inside(rnd, (dx, dy, dz))
        ok1 = _inside(i0, (dx, dy, dz), upper=[i + (f != 0) for i, f in zip(i0, fr, strict=True)])
        if ok is not None or ok1 is not None:
            sel = ok1 if ok is None else (ok if ok1 is None else ok & ok1)
            vals = vals[sel]
            i0 = [i[sel] for i in i0]
            fr = [f[sel] for f in fr]
        mul: Callable[[Any, Any], Any]
        if self.fixed:
            rem = [FIX_ONE - f for f in fr]
            mul = fmul
        else:
            rem = [1.0 - f for f in fr]
            mul = np.multiply
        fx, fy, fz = fr
        rx, ry, rz = rem
        yz = {(0, 0): mul(ry, rz), (0, 1): mul(ry, fz), (1, 0): mul(fy, rz), (1, 1): mul(fy, fz)}
        base = (i0[2].astype(kd) * dy + i0[1]) * dx + i0[0]
        corners = range(7, -1, -1)  # PLUS loops over the corners from the last to the first
        offsets = [((j & 1) * dy + ((j >> 1) & 1)) * dx + ((j >> 2) & 1) for j in corners]
        ws = [mul(fx if (j >> 2) & 1 else rx, yz[((j >> 1) & 1, j & 1)]) for j in corners]
        if cfg.compounding == "MEAN":
            # Kept corner-major, (8, pixels): the compounder orders the events itself (pixel * 8 + corner).
            return CornerEvents(base=base.astype(kd, copy=False), values=vals, weights=np.stack(ws),
                                 offsets=np.array(offsets, dtype=kd))
        # MAXIMUM / LATEST use only corners weighing >= 1/8; listed corner by corner with PLUS's order alongside.
        thr = fix(np.array(0.125)) if self.fixed else 0.125
        sels = [np.flatnonzero(w >= thr) for w in ws]
        keys = np.concatenate([base[g] + off for g, off in zip(sels, offsets, strict=True)])
        order = np.concatenate([g * 8 + c for c, g in enumerate(sels)])
        return Events(keys=keys.astype(kd, copy=False), values=np.concatenate([vals[g] for g in sels]),
                       weights=np.concatenate([w[g] for w, g in zip(ws, sels, strict=True)]), order=order,
                       blocks=sels)


def _inside(idx: list[np.ndarray], dims: tuple[int, int, int], upper: list[np.ndarray] | None = None
            ) -> np.ndarray | None:
    """Mask of points with ``0 <= idx`` and ``upper <= dims - 1`` on every axis; None when all are inside."""
    up = idx if upper is None else upper
    if all(len(i) == 0 or (int(i.min()) >= 0 and int(u.max()) < n) for i, u, n in zip(idx, up, dims, strict=True)):
        return None
    ok = np.ones(len(idx[0]), dtype=bool)
    for i, u, n in zip(idx, up, dims, strict=True):
        ok &= (i >= 0) & (u < n)
    return ok
