"""``device`` imports nothing of the project above it: neither ``pipeline`` nor ``console`` nor ``layouts``
(the one-direction rule of docs/architecture.md). ``pipeline``'s and ``layouts``' rules are in
tests/pipeline/test_pipeline_layering.py.

Imports are found in the syntax tree, also those inside functions and ``importlib.import_module("...")`` with a
literal name, so a lazy import cannot hide a dependency (the scanner, shared with the pipeline's test, is
tests/_imports.py).
"""

from __future__ import annotations

from pathlib import Path

from _imports import offenders

DEVICE = Path(__file__).resolve().parents[2] / "device"
ABOVE = ("pipeline", "console", "layouts")


def test_device_imports_nothing_above_it() -> None:
    found = offenders(DEVICE, ABOVE)
    assert not found, found


def test_the_rule_finds_lazy_and_dynamic_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "device"
    (pkg / "sim").mkdir(parents=True)
    (pkg / "sim" / "bad.py").write_text(
        "import importlib\nimport numpy\nfrom device import frames\n\n"
        "def f():\n    from pipeline.detect import Detection\n    import layouts.blueprints\n"
        "    return importlib.import_module('console.cli')\n")
    assert offenders(pkg, ABOVE) == ["device/sim/bad.py: pipeline.detect", "device/sim/bad.py: layouts.blueprints",
                                     "device/sim/bad.py: console.cli"]
