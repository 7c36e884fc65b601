"""``device`` never imports ``pipeline`` or ``console`` (the one-direction rule of DESIGN.md)."""

from __future__ import annotations

import ast
from pathlib import Path

DEVICE = Path(__file__).resolve().parents[2] / "device"


def test_device_imports_neither_pipeline_nor_console() -> None:
    offenders = []
    for path in DEVICE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("pipeline", "console")]
    assert not offenders, offenders
