"""The one-direction rule for ``pipeline`` and ``layouts`` (DESIGN.md, docs/architecture.md).

* ``pipeline`` (the analysis) imports nothing of ``console`` or ``layouts``, and of ``device`` at most
  ``device.frames`` (pure SE(3) and pixel-mapping maths): it runs on recordings and files, without hardware or
  simulator.
* ``pipeline/train`` renders its training data with the simulator: it may also import ``device.sim``.
* ``layouts`` (Rerun blueprints) may read the recording schema in ``pipeline`` but nothing of ``device`` or
  ``console``.

``device``'s own rule (imports nothing above it) is in tests/device/test_device_layering.py. Imports inside
functions and ``importlib.import_module`` with a literal name count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _imports(path: Path) -> list[str]:
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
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


def _offenders(folder: Path, allowed: tuple[str, ...], forbidden_roots: tuple[str, ...]) -> list[str]:
    out = []
    for path in sorted(folder.rglob("*.py")):
        for name in _imports(path):
            if name.split(".")[0] not in forbidden_roots:
                continue
            if any(name == a or name.startswith(a + ".") for a in allowed):
                continue
            out.append(f"{path.relative_to(folder.parent).as_posix()}: {name}")
    return out


def test_the_analysis_imports_no_console_and_only_device_frames() -> None:
    offenders = [o for o in _offenders(ROOT / "pipeline", ("device.frames",), ("console", "device", "layouts"))
                 if not o.startswith("pipeline/train/")]
    assert not offenders, offenders


def test_training_may_use_the_simulator_but_not_the_console() -> None:
    assert not _offenders(ROOT / "pipeline" / "train", ("device.frames", "device.sim"),
                          ("console", "device", "layouts"))


def test_layouts_read_the_schema_only() -> None:
    assert not _offenders(ROOT / "layouts", (), ("console", "device"))


def test_the_rule_finds_an_offender(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "bad.py").write_text("from console.cli import main\nimport device.serial\nfrom device.frames import x\n"
                                "from .sibling import y\nimport numpy\nimport importlib\n\n"
                                "def f():\n    import device.sim.neck\n"
                                "    return importlib.import_module('device.safety')\n")
    found = _offenders(pkg, ("device.frames",), ("console", "device"))
    assert found == ["pkg/bad.py: console.cli", "pkg/bad.py: device.serial", "pkg/bad.py: device.sim.neck",
                     "pkg/bad.py: device.safety"]
