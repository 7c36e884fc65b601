"""``device`` imports nothing of the project above it: neither ``pipeline`` nor ``console`` nor ``layouts``
(the one-direction rule of docs/architecture.md). ``pipeline``'s and ``layouts``' rules are in
tests/pipeline/test_pipeline_layering.py.

Imports are found in the syntax tree, also those inside functions and ``importlib.import_module("...")`` with a
literal name, so a lazy import cannot hide a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

DEVICE = Path(__file__).resolve().parents[2] / "device"
ABOVE = ("pipeline", "console", "layouts")


def _imports(source: str, filename: str = "<test>") -> list[str]:
    names: list[str] = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            names.append(node.args[0].value)
    return names


def _offenders(folder: Path) -> list[str]:
    out = []
    for path in sorted(folder.rglob("*.py")):
        for name in _imports(path.read_text(), str(path)):
            if name.split(".")[0] in ABOVE:
                out.append(f"{path.relative_to(folder.parent).as_posix()}: {name}")
    return out


def test_device_imports_nothing_above_it() -> None:
    offenders = _offenders(DEVICE)
    assert not offenders, offenders


def test_the_rule_finds_lazy_and_dynamic_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "device"
    (pkg / "sim").mkdir(parents=True)
    (pkg / "sim" / "bad.py").write_text(
        "import importlib\nimport numpy\nfrom device import frames\n\n"
        "def f():\n    from pipeline.detect import Detection\n    import layouts.blueprints\n"
        "    return importlib.import_module('console.cli')\n")
    assert _offenders(pkg) == ["device/sim/bad.py: pipeline.detect", "device/sim/bad.py: layouts.blueprints",
                               "device/sim/bad.py: console.cli"]
