"""The import scanner of the layering tests (``tests/device/test_device_layering.py``,
``tests/pipeline/test_pipeline_layering.py``; the rule is docs/architecture.md's).

Imports are read from the syntax tree, also those inside functions and ``importlib.import_module("...")`` /
``__import__("...")`` with a literal name, so a lazy import cannot hide a dependency. Relative imports stay
inside their package and are not reported.
"""

from __future__ import annotations

import ast
from pathlib import Path


def imports(source: str, filename: str = "<test>") -> list[str]:
    """The absolute module names ``source`` imports, in the order of the syntax tree's walk."""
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


def offenders(folder: Path, forbidden_roots: tuple[str, ...], allowed: tuple[str, ...] = ()) -> list[str]:
    """``"<folder name>/<file>: <module>"`` for each import under ``folder`` of a package in ``forbidden_roots``,
    except the modules in ``allowed`` and their submodules."""
    out = []
    for path in sorted(folder.rglob("*.py")):
        for name in imports(path.read_text(), str(path)):
            if name.split(".")[0] not in forbidden_roots:
                continue
            if any(name == a or name.startswith(a + ".") for a in allowed):
                continue
            out.append(f"{path.relative_to(folder.parent).as_posix()}: {name}")
    return out
