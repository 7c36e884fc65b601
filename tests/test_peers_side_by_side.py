"""scripts/peers_side_by_side.py's own logic, without the peers: the torchvision stand-in's nms (what YOLO's
predict runs on), the stand-in's files, and the interleaved timing."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "peers_side_by_side.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("peers_side_by_side", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _reference_nms(boxes: torch.Tensor, scores: torch.Tensor, thr: float) -> list[int]:
    """Greedy NMS written out box by box."""
    def iou(a, b):
        iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
        ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
        inter = iw * ih
        union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
        return inter / union if union > 0 else 0.0

    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    keep: list[int] = []
    for i in order:
        if all(iou(boxes[i].tolist(), boxes[k].tolist()) <= thr for k in keep):
            keep.append(i)
    return keep


def test_nms_matches_greedy_reference(script):
    g = torch.Generator().manual_seed(0)
    for n, thr in itertools.product((1, 2, 7, 40), (0.0, 0.3, 0.5, 0.9)):
        xy = torch.rand(n, 2, generator=g) * 100
        wh = torch.rand(n, 2, generator=g) * 40 + 1
        boxes = torch.cat([xy, xy + wh], dim=1)
        scores = torch.rand(n, generator=g)
        got = script.nms(boxes, scores, thr)
        assert got.dtype == torch.int64
        assert got.tolist() == _reference_nms(boxes, scores, thr), (n, thr)


def test_nms_edge_cases(script):
    assert script.nms(torch.zeros((0, 4)), torch.zeros(0), 0.5).tolist() == []
    same = torch.tensor([[0.0, 0.0, 10.0, 10.0]] * 3)
    assert script.nms(same, torch.tensor([0.2, 0.9, 0.5]), 0.5).tolist() == [1]
    apart = torch.tensor([[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    assert script.nms(apart, torch.tensor([0.1, 0.8]), 0.5).tolist() == [1, 0]


def test_standin_installs_imports_and_refuses_a_real_torchvision(script, tmp_path, monkeypatch):
    pkg = script.install_torchvision_standin(tmp_path, "0.28.0")
    script.install_torchvision_standin(tmp_path, "0.28.0")  # again: replaces its own files
    assert sorted(p.name for p in tmp_path.glob("torchvision-*.dist-info")) == ["torchvision-0.28.0.dist-info"]
    meta = (tmp_path / "torchvision-0.28.0.dist-info" / "METADATA").read_text()
    assert "Name: torchvision" in meta and "Version: 0.28.0" in meta
    ns: dict = {}
    exec((pkg / "ops" / "__init__.py").read_text(), ns)
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [1.0, 1.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    assert ns["nms"](boxes, torch.tensor([0.5, 0.9, 0.1]), 0.5).tolist() == [1, 2]
    assert '__version__ = "0.28.0"' in (pkg / "__init__.py").read_text()

    real = tmp_path / "real"
    (real / "torchvision").mkdir(parents=True)
    (real / "torchvision" / "__init__.py").write_text("__version__ = '0.28.0'\n")
    with pytest.raises(FileExistsError, match="real torchvision"):
        script.install_torchvision_standin(real)


def test_interleaved_rounds_take_turns_and_rate_is_the_median_round(script):
    calls: list[str] = []
    ticks = iter(range(1000))
    per = script.interleaved({"a": (lambda: calls.append("a"), 2), "b": (lambda: calls.append("b"), 1)}, 3,
                             clock=lambda: float(next(ticks)))
    assert calls == ["a", "a", "b"] * 3
    assert per == {"a": [0.5] * 3, "b": [1.0] * 3}
    assert script.rate([0.1, 0.5, 0.2]) == pytest.approx(5.0)
    assert script.rate([0.1, 0.5, 0.2], 300) == pytest.approx(1500.0)
    line = script.ratio_line("ours", "peer", {"ours": 30.0, "peer": 20.0})
    assert line.endswith("30.0 / 20.0 = 1.50x")
    line = script.ratio_line("ours", "peer", {"ours": 30.0, "peer": 20.0}, {"ours": [0.04, 0.02], "peer": [0.05]})
    assert line.endswith("= 1.50x (fastest rounds: 2.50x)")
