"""The one-direction rule for ``pipeline`` and ``layouts`` (DESIGN.md, docs/architecture.md).

* ``pipeline`` (the analysis) imports nothing of ``console`` or ``layouts``, and of ``device`` at most
  ``device.frames`` (pure SE(3) and pixel-mapping maths) and ``device.jit`` (numba as the project compiles): it
  runs on recordings and files, without hardware or simulator.
* ``pipeline/train`` renders its training data with the simulator: it may also import ``device.sim``.
* ``layouts`` (Rerun blueprints) may read the recording schema in ``pipeline`` but nothing of ``device`` or
  ``console``.

``device``'s own rule (imports nothing above it) is in tests/device/test_device_layering.py. Imports inside
functions and ``importlib.import_module`` with a literal name count too (the scanner: tests/_imports.py).
"""

from __future__ import annotations

from pathlib import Path

from _imports import offenders

ROOT = Path(__file__).resolve().parents[2]


def test_the_analysis_imports_no_console_and_only_device_frames() -> None:
    found = [o for o in offenders(ROOT / "pipeline", ("console", "device", "layouts"), ("device.frames", "device.jit"))
             if not o.startswith("pipeline/train/")]
    assert not found, found


def test_training_may_use_the_simulator_but_not_the_console() -> None:
    allowed = ("device.frames", "device.jit", "device.sim")
    assert not offenders(ROOT / "pipeline" / "train", ("console", "device", "layouts"), allowed)


def test_layouts_read_the_schema_only() -> None:
    assert not offenders(ROOT / "layouts", ("console", "device"))


def test_the_rule_finds_an_offender(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "bad.py").write_text("from console.cli import main\nimport device.serial\nfrom device.frames import x\n"
                                "from .sibling import y\nimport numpy\nimport importlib\n\n"
                                "def f():\n    import device.sim.neck\n"
                                "    return importlib.import_module('device.safety')\n")
    found = offenders(pkg, ("console", "device"), ("device.frames",))
    assert found == ["pkg/bad.py: console.cli", "pkg/bad.py: device.serial", "pkg/bad.py: device.sim.neck",
                     "pkg/bad.py: device.safety"]
