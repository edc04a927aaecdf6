"""The import layers: the policy and its envs never import the converters, and packages import one
another without cycles (read from the source, nothing imported)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lerobot_skilldiffuser", "dataset_conversion")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package_of(module: str, is_package: bool) -> str:
    return module if is_package else module.rpartition(".")[0]


def _imports(path: Path) -> set[str]:
    """Absolute names of the project modules that `path` imports, relative imports resolved."""
    return _imports_in(path.read_text(), _package_of(_module_name(path), path.name == "__init__.py"))


def _imports_in(source: str, package: str) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module
            names.add(name)
    return {name for name in names if name.split(".")[0] in PACKAGES}


def _project_files() -> list[Path]:
    return [path for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))]


def _package_graph() -> dict[str, set[str]]:
    """{package: packages it imports from}, a package being a folder with an __init__.py."""
    packages = {_module_name(path) for path in _project_files() if path.name == "__init__.py"}

    def owner(module: str) -> str:
        while module not in packages:
            module = module.rpartition(".")[0]
        return module

    graph: dict[str, set[str]] = {package: set() for package in packages}
    for path in _project_files():
        source = owner(_module_name(path)) if path.name != "__init__.py" else _module_name(path)
        graph[source].update(owner(name) for name in _imports(path) if owner(name) != source)
    return graph


def test_nothing_in_the_policy_or_its_envs_imports_the_converters():
    offenders = {
        str(path.relative_to(ROOT)): sorted(name for name in _imports(path) if name.startswith("dataset_conversion"))
        for path in (ROOT / "lerobot_skilldiffuser").rglob("*.py")
    }
    assert {path: names for path, names in offenders.items() if names} == {}


def test_packages_import_one_another_without_cycles():
    graph = _package_graph()
    assert "lerobot_skilldiffuser.envs" in graph["dataset_conversion"]  # the converters build on the envs

    def cycle_from(package: str, path: list[str]) -> list[str] | None:
        for imported in sorted(graph[package]):
            if imported in path:
                return [*path[path.index(imported) :], imported]
            found = cycle_from(imported, [*path, imported])
            if found:
                return found
        return None

    for package in sorted(graph):
        assert cycle_from(package, [package]) is None


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from .tasks import GOALS", {"lerobot_skilldiffuser.envs.lorel.tasks"}),
        ("from .. import mt10", {"lerobot_skilldiffuser.envs"}),
        ("import dataset_conversion.cli\nimport numpy", {"dataset_conversion.cli"}),
    ],
)
def test_the_import_reader_resolves_relative_imports(source, expected):
    assert _imports_in(source, "lerobot_skilldiffuser.envs.lorel") == expected
