"""PLUS's arithmetic for :mod:`pipeline.freehand`: the 18.14 fixed-point type of ``Optimization = FULL``, igsioMath's
fast rounding (add 1.5 * 2^36, truncate) and the accumulation buffer's units. Reproducing these bit for bit is
what makes the voxels PLUS's."""

from __future__ import annotations

import numpy as np

FIX_BITS = 14  # PLUS's fixed type: 18.14
FIX_ONE = 1 << FIX_BITS
FIX_HALF = 1 << (FIX_BITS - 1)
MAGIC = 103079215104.0  # 1.5 * 2**36: PLUS's fast floor/round add this and truncate
ACC_UNIT = 256
ACC_MAX = 65535
ACC_THRESHOLD = 65279


def round_d(x: np.ndarray) -> np.ndarray:
    """igsioMath::Round(double): add 1.5*2^36 + 0.5, truncate (ties and near-ties go up)."""
    return (np.floor(np.asarray(x, dtype=np.float64) + (MAGIC + 0.5)) - MAGIC).astype(np.int64)


def floor_d(x: np.ndarray) -> np.ndarray:
    """igsioMath::Floor(double): add 1.5*2^36, truncate (values just below an integer go up)."""
    return (np.floor(np.asarray(x, dtype=np.float64) + MAGIC) - MAGIC).astype(np.int64)


def fix(x: np.ndarray) -> np.ndarray:
    """fixed(double): round to the nearest 1/16384 (ties to even, as PLUS's 1.5*2^38 trick)."""
    return np.rint(np.asarray(x, dtype=np.float64) * FIX_ONE).astype(np.int64)


def fmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """fixed * fixed (PLUS's fast_multiply): ``(a*b + 2^13) >> 14``."""
    return (a * b + FIX_HALF) >> FIX_BITS
