"""The import rules of learning/ (DESIGN.md "Layout"): only pipeline's base modules, heavy libraries inside
functions. Checked on the source with ast, so an import anywhere in a file counts, run or not."""

import ast
from pathlib import Path

import pytest

LEARNING = Path(__file__).resolve().parents[2] / "learning"
BASE = {"pipeline.core.records", "pipeline.core.skeleton", "pipeline.core.config", "pipeline.core.errors"}
OURS = ("pipeline", "perception", "fusion", "learning")
HEAVY = ("torch", "open3d", "gtsam", "pyrealsense2", "dask")


def _imports(tree: ast.AST) -> list[tuple[int, str, bool]]:
    """(line, dotted module, at module level) of every absolute import (`from pipeline import x`: pipeline.x)."""
    found = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                found.extend((child.lineno, alias.name, top) for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0:
                names = ([f"{child.module}.{a.name}" for a in child.names] if child.module.split(".")[0] in OURS
                         and child.module not in BASE else [child.module])
                found.extend((child.lineno, name, top) for name in names)
            lazy = isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) or (
                isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test))
            visit(child, top and not lazy)

    visit(tree, True)
    return found


def violations(source: str, name: str = "<source>") -> list[str]:
    """What breaks the rules in one learning/ module's source."""
    out = []
    for line, module, top in _imports(ast.parse(source)):
        root = module.split(".")[0]
        if root == "pipeline" and module != "pipeline" and module not in BASE:
            out.append(f"{name}:{line}: imports {module} (learning may import only {', '.join(sorted(BASE))})")
        elif root in ("perception", "fusion"):
            out.append(f"{name}:{line}: imports {module} (learning imports no other stage)")
        elif root in HEAVY and top:
            out.append(f"{name}:{line}: imports {root} at module level (heavy imports go inside functions)")
    return out


def test_learning_imports_only_base_modules_of_pipeline():
    files = sorted(LEARNING.glob("*.py"))
    assert {f.name for f in files} >= {"train.py", "datasets.py", "koopman.py", "stgcn.py", "contact.py"}
    problems = [p for f in files for p in violations(f.read_text(), f.name)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("source", [
    "import pipeline.simulator\n",
    "from pipeline.simulator.imu import simulate_imus\n",
    "from pipeline import simulator\n",
    "def f():\n    from pipeline.core.recording import read_motion_csv\n",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pipeline.simulator.clinical import ClinicalMotion\n",
    "from perception.depth import x\n",
    "import fusion\n",
    "import torch\n",
])
def test_the_check_catches_a_forbidden_import(source):
    assert len(violations(source)) == 1, violations(source)


@pytest.mark.parametrize("source", [
    "from pipeline.core.records import ACTIVITIES\n",
    "from pipeline.core import errors\n",
    "import pipeline.core.config\n",
    "def f():\n    import torch\n",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import torch\n",
    "from learning.koopman import KoopmanPrior\nfrom . import artifacts\n",
])
def test_the_check_allows_base_modules_and_lazy_heavy_imports(source):
    assert violations(source) == []
