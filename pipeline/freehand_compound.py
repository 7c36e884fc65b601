"""Compounding for :mod:`pipeline.freehand`: a frame's events applied to the output and accumulation buffers in
PLUS's order (MEAN, MAXIMUM, LATEST), vectorised across voxels; LINEAR MEAN is pasted by the compiled loop
instead (:meth:`~pipeline.freehand_paste.Paster.paste_linear_mean`), and its numpy formulation here is what the
tests check that loop against."""

from __future__ import annotations

import numpy as np

from pipeline.freehand_arith import ACC_MAX, ACC_THRESHOLD, ACC_UNIT, FIX_BITS, FIX_HALF, FIX_ONE, round_d
from pipeline.freehand_config import ReconstructionConfig
from pipeline.freehand_paste import CornerEvents, Events


def _stable_order(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")``, by one (SIMD) sort of key and index packed into an int64.

    Numpy's stable sort of int32/int64 is a timsort; packing makes every element unique, so the faster
    unstable sort gives the same order (measured 2.7x faster on 4 M keys).
    """
    n = len(keys)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    k = keys.astype(np.int64)
    lo = int(k.min())
    ib = max(1, (n - 1).bit_length())
    if ib + max(1, (int(k.max()) - lo).bit_length()) > 62:
        return np.argsort(keys, kind="stable")
    k -= lo
    k <<= ib
    k |= np.arange(n, dtype=np.int64)
    k.sort()
    k &= (1 << ib) - 1
    return k


def _groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Events grouped by voxel, order kept within a group; groups sorted by size, largest first.

    Returns (order, starts, counts, voxels): ``order[starts[g] + k]`` is the k-th event of voxel ``voxels[g]``.
    """
    order = _stable_order(keys)
    sk = keys[order]
    brk = np.empty(len(sk), dtype=bool)
    brk[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=brk[1:])
    starts = np.flatnonzero(brk)
    counts = np.diff(np.append(starts, len(sk)))
    g = np.argsort(-counts, kind="stable")
    return order, starts[g], counts[g], sk[starts[g]]


class Compounder:
    """Applies events to the output and accumulation buffers (flat), frame after frame, as PLUS does."""

    def __init__(self, n_voxels: int, config: ReconstructionConfig) -> None:
        self.out = np.zeros(n_voxels, dtype=np.uint8)
        self.acc = np.zeros(n_voxels, dtype=np.uint16)
        self.mode = config.compounding
        self.linear = config.interpolation == "LINEAR"
        self.fixed = config.optimization == "FULL"
        self.optimized = config.optimization != "NONE"
        self.rounds = 0

    def add(self, ev: Events | CornerEvents) -> None:
        if isinstance(ev, CornerEvents):
            self._mean_linear(ev)
            return
        if len(ev.keys) == 0:
            return
        if self.mode == "MEAN":
            self._mean(ev)
        elif self.mode == "MAXIMUM":
            self._maximum(ev)
        else:
            self._latest(ev)

    def _acc_of_weight(self, w: np.ndarray) -> np.ndarray:
        """round(256 * w), the accumulation a LINEAR MAXIMUM/LATEST insertion leaves."""
        if self.fixed:
            a = w.astype(np.int64) * ACC_UNIT
            return np.where(a < (ACC_MAX << FIX_BITS), (a + FIX_HALF) >> FIX_BITS, ACC_MAX)
        a = w * ACC_UNIT
        return np.where(a < ACC_MAX, round_d(a), ACC_MAX)

    def _nn_acc(self, keys: np.ndarray) -> None:
        if self.optimized:
            self.acc[keys] = ACC_UNIT
        else:  # the unoptimised path adds 256 per insertion, saturating
            acc = self.acc.astype(np.int64)
            np.add.at(acc, keys, ACC_UNIT)
            self.acc[:] = np.minimum(acc, ACC_MAX)

    def _positions(self, ev: Events) -> np.ndarray:
        return np.arange(len(ev.keys), dtype=np.int64) if ev.order is None else ev.order.astype(np.int64)

    @staticmethod
    def _event_at(ev: Events, wanted: np.ndarray) -> np.ndarray:
        """Indices of the events at PLUS order positions ``wanted``."""
        if ev.order is None or ev.blocks is None:
            return wanted
        corner, pixel = wanted & 7, wanted >> 3
        out = np.empty(len(wanted), dtype=np.int64)
        start = 0
        for c, block in enumerate(ev.blocks):
            m = np.flatnonzero(corner == c)
            out[m] = start + np.searchsorted(block, pixel[m])
            start += len(block)
        return out

    def _maximum(self, ev: Events) -> None:
        if not self.linear:
            np.maximum.at(self.out, ev.keys, ev.values.astype(np.uint8))
            self._nn_acc(ev.keys)
            return
        assert ev.weights is not None
        old = self.out[ev.keys]
        np.maximum.at(self.out, ev.keys, ev.values.astype(np.uint8))
        new = self.out[ev.keys]
        # The accumulation is set by the last event that raised the voxel: the first event (in PLUS's order)
        # that carries the final maximum.
        hit = np.flatnonzero((new > old) & (ev.values == new))
        if len(hit) == 0:
            return
        pos = self._positions(ev)[hit]
        hk = ev.keys[hit]
        first = self._scratch(np.iinfo(np.int64).max)
        np.minimum.at(first, hk, pos)
        voxels = np.unique(hk)
        idx = self._event_at(ev, first[voxels])
        self.acc[voxels] = self._acc_of_weight(ev.weights[idx]).astype(np.uint16)
        first[voxels] = np.iinfo(np.int64).max  # keep the scratch array clean for the next frame

    def _latest(self, ev: Events) -> None:
        last = self._scratch(-1)
        np.maximum.at(last, ev.keys, self._positions(ev))
        touched = np.flatnonzero(last >= 0)
        li = self._event_at(ev, last[touched])
        self.out[touched] = ev.values[li].astype(np.uint8)
        if not self.linear:
            self._nn_acc(ev.keys)
        else:
            assert ev.weights is not None
            self.acc[touched] = self._acc_of_weight(ev.weights[li]).astype(np.uint16)
        last[touched] = -1

    def _scratch(self, fill: int) -> np.ndarray:
        """A per-voxel int64 array holding ``fill`` (reused across frames; callers restore what they change)."""
        key = f"_scratch{fill}"
        arr = getattr(self, key, None)
        if arr is None:
            arr = np.full(len(self.out), fill, dtype=np.int64)
            setattr(self, key, arr)
        return arr

    def _mean_linear(self, ce: CornerEvents) -> None:
        """LINEAR MEAN events in PLUS's order (pixel by pixel, corner after corner), vectorised: the numpy
        formulation the tests check the compiled :meth:`Paster.paste_linear_mean` against (far slower)."""
        live = (ce.weights != 0).T  # pixel-major: PLUS's order; a zero weight is no insertion
        keys = (ce.base[:, None] + ce.offsets[None, :])[live]
        if len(keys):
            vals = np.broadcast_to(ce.values[:, None], live.shape)[live]
            self._mean(Events(keys=keys, values=vals, weights=ce.weights.T[live]))

    # --- MEAN: sequential per voxel, vectorised across voxels (the k-th insertion of every voxel at once) ---
    def _mean(self, ev: Events) -> None:
        order, starts, counts, voxels = _groups(ev.keys)
        vals = ev.values[order].astype(np.int64)
        o = self.out[voxels].astype(np.int64)
        a = self.acc[voxels].astype(np.int64)
        neg_counts = -counts
        kmax = int(counts[0])
        n_at = np.searchsorted(neg_counts, -np.arange(kmax), side="left")  # groups with more than k events
        if ev.weights is None:
            # NN: acc grows by 256 per insertion until it passes 65279, then PLUS's recursive filter takes over.
            safe = bool(np.all(a + ACC_UNIT * (counts - 1) <= ACC_THRESHOLD))
            for k in range(kmax):
                n = int(n_at[k])
                vin = vals[starts[:n] + k]
                on, an = o[:n], a[:n]
                if safe:
                    o[:n] = (vin * ACC_UNIT + on * an) // (an + ACC_UNIT)
                    a[:n] = an + ACC_UNIT
                else:
                    ok = an <= ACC_THRESHOLD
                    mean = (vin * ACC_UNIT + on * an) // (an + ACC_UNIT)
                    over = (0.99609375 * vin + 0.00390625 * on).astype(np.int64)
                    o[:n] = np.where(ok, mean, over)
                    a[:n] = np.where(ok, an + ACC_UNIT, an)
        else:
            w = ev.weights[order]
            for k in range(kmax):
                n = int(n_at[k])
                e = starts[:n] + k
                vin = vals[e]
                f = w[e]
                on, an = o[:n], a[:n]
                if self.fixed:
                    r = an * (FIX_ONE // ACC_UNIT)  # fixed(acc / 256) is exact
                    s = f + r
                    q = np.rint((f * vin + r * on) / s.astype(np.float64) * FIX_ONE).astype(np.int64)
                    o[:n] = (q + FIX_HALF) >> FIX_BITS
                    s256 = s * ACC_UNIT
                    a[:n] = np.where(s256 < (ACC_MAX << FIX_BITS), (s256 + FIX_HALF) >> FIX_BITS, ACC_MAX)
                else:
                    r = an / float(ACC_UNIT)
                    s = f + r
                    o[:n] = round_d((f * vin + r * on) / s)
                    s256 = s * ACC_UNIT
                    a[:n] = np.where(s256 < ACC_MAX, round_d(s256), ACC_MAX)
        self.rounds += kmax
        self.out[voxels] = (o & 0xFF).astype(np.uint8)
        self.acc[voxels] = a.astype(np.uint16)
