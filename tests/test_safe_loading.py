"""Loading never runs pickled code: every load in the project is safetensors, json, or
`torch.load(..., weights_only=True)` (read from the source, nothing imported)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("lerobot_skilldiffuser", "dataset_conversion", "benchmarks", "tests")
PICKLE_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "joblib", "shelve"}


def _keyword_is_true(call: ast.Call, name: str) -> bool:
    return any(kw.arg == name and isinstance(kw.value, ast.Constant) and kw.value.value is True for kw in call.keywords)


def unsafe_loads(source: str) -> list[str]:
    """What in `source` can unpickle: pickle-family imports, `torch.load` without weights_only=True,
    `np.load(..., allow_pickle=True)`; each as 'line N: what'."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import | ast.ImportFrom):
            modules = [alias.name for alias in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"line {node.lineno}: import {m}" for m in modules if m.split(".")[0] in PICKLE_MODULES]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load":
            owner = node.func.value.id if isinstance(node.func.value, ast.Name) else None
            if owner == "torch" and not _keyword_is_true(node, "weights_only"):
                found.append(f"line {node.lineno}: torch.load without weights_only=True")
            if owner in ("np", "numpy") and _keyword_is_true(node, "allow_pickle"):
                found.append(f"line {node.lineno}: np.load with allow_pickle=True")
    return found


def _sources() -> list[Path]:
    return [path for folder in SOURCE_DIRS for path in sorted((ROOT / folder).rglob("*.py"))]


def test_the_project_has_sources_to_check():
    assert len(_sources()) > 50


@pytest.mark.parametrize("path", _sources(), ids=lambda path: str(path.relative_to(ROOT)))
def test_no_load_can_run_pickled_code(path):
    assert unsafe_loads(path.read_text()) == []


@pytest.mark.parametrize(
    "source",
    [
        "import pickle",
        "from joblib import load",
        "import torch\ntorch.load('x.pt')",
        "import torch\ntorch.load('x.pt', weights_only=False)",
        "import numpy as np\nnp.load('x.npy', allow_pickle=True)",
    ],
)
def test_the_check_catches_unsafe_loads(source):
    assert len(unsafe_loads(source)) == 1


def test_the_check_accepts_safe_loads():
    assert unsafe_loads("import torch\nimport numpy as np\ntorch.load('x', weights_only=True)\nnp.load('x.npy')") == []
