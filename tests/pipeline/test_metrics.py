"""Accuracy measures: IMT statistics and recall, Bland-Altman, cardiac-band power, masks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.metrics import (
    band_power,
    bland_altman,
    bland_altman_plot,
    cardiac_band,
    heart_rate_hz,
    imt_stats,
    power_removed,
    relative_error,
    table,
)
from pipeline.metrics_detect import dice, iou


def test_imt_stats() -> None:
    truth = np.array([0.5, 0.6, 0.7, np.nan, 0.8])
    pred = np.array([0.55, 0.6, np.nan, 0.4, 0.5])
    s = imt_stats(pred, truth, pred_positive=np.array([1, 1, 0, 1, 1], bool),
                  truth_positive=np.array([1, 1, 1, 0, 1], bool))
    assert (s.frames, s.truth_positive, s.predicted_positive, s.both_positive) == (5, 4, 4, 3)
    assert s.recall == pytest.approx(0.75) and s.precision == pytest.approx(0.75)
    err = np.array([0.05, 0.0, -0.3])
    assert s.mae_mm == pytest.approx(np.abs(err).mean()) and s.mse_mm2 == pytest.approx((err**2).mean())
    assert s.max_abs_error_mm == pytest.approx(0.3) and s.share_below_0_1_mm == pytest.approx(2 / 3)
    assert s.bias_mm == pytest.approx(err.mean())
    empty = imt_stats(np.zeros(2), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool))
    assert np.isnan(empty.recall) and np.isnan(empty.mae_mm)
    with pytest.raises(ValueError, match="shapes differ"):
        imt_stats(np.zeros(2), np.zeros(3), np.zeros(2, bool), np.zeros(2, bool))


def test_bland_altman_and_its_plot(tmp_path: Path) -> None:
    truth = np.array([0.4, 0.6, 0.8, 1.0])
    pred = truth + np.array([0.02, -0.02, 0.04, 0.0])
    ba = bland_altman(pred, truth)
    assert ba.bias == pytest.approx(0.01)
    assert ba.sd == pytest.approx(np.std([0.02, -0.02, 0.04, 0.0], ddof=1))
    assert ba.upper - ba.lower == pytest.approx(2 * 1.96 * ba.sd)
    assert np.allclose(ba.mean, (pred + truth) / 2)
    img = bland_altman_plot({"a": (pred[:2], truth[:2]), "b": (pred[2:], truth[2:])}, path=tmp_path / "ba.png",
                            size=(640, 480))
    assert img.shape == (480, 640, 3)
    back = cv2.imread(str(tmp_path / "ba.png"))
    assert back is not None and back.shape == img.shape and (back < 250).any()


def test_cardiac_band_power() -> None:
    t = np.arange(600) / 30.0
    beat = np.sin(2 * np.pi * 1.2 * t)
    breath = 2 * np.sin(2 * np.pi * 0.25 * t)
    band = cardiac_band(1.2)
    assert band == pytest.approx((0.84, 3.0))
    assert cardiac_band(None) == (0.8, 2.0) and cardiac_band(float("nan")) == (0.8, 2.0)
    p = band_power(beat + breath, 30.0, band)
    assert p == pytest.approx(0.5, rel=0.1)  # a unit sinusoid has power 1/2
    assert power_removed(beat + breath, 0.05 * beat + breath, 30.0, band) == pytest.approx(1 - 0.05**2, abs=0.01)
    assert np.isnan(band_power(np.ones(4), 30.0, band))


def test_heart_rate_from_phase() -> None:
    t = np.arange(300) / 30.0
    phase = np.mod(t * 1.25 + 0.3, 1.0)
    assert heart_rate_hz(phase, t) == pytest.approx(1.25, rel=0.01)
    assert np.isnan(heart_rate_hz(np.array([0.1, 0.2]), np.array([0.0, 0.1])))


def test_masks_and_helpers() -> None:
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True
    b[1:3] = True
    assert dice(a, b) == pytest.approx(0.5) and iou(a, b) == pytest.approx(1 / 3)
    assert dice(np.zeros(3, bool), np.zeros(3, bool)) == 1.0  # one rule: pipeline.metrics_detect
    assert relative_error(105.0, 100.0) == pytest.approx(0.05)
    text = table([["1", "x"]], ["a", "bb"])
    assert text.splitlines()[0] == "| a | bb |" and len(text.splitlines()) == 3
