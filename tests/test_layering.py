"""Layers, arrows downward only: sweeps -> platform -> {algorithms, data}; Ray only in the top two.

The static checks parse every module's imports (including ones inside functions, and relative
ones resolved against the module's package); the runtime check imports every module of the bottom
layer in a fresh interpreter and looks at sys.modules. Files are walked at test time, so new
modules are covered without touching this file.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_PACKAGE_DIRS = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
FOLDERS: dict[str, str] = {f: pkg for pkg, f in _PACKAGE_DIRS["package-dir"].items()}
"""Source folder -> subpackage, e.g. "platform" -> "didrive.platform"."""

BOTTOM = ("algorithms", "data")
HEAVY = ("ray", "mlflow")
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "algorithms": ("didrive.platform", "didrive.sweeps", *HEAVY),
    "data": ("didrive.platform", "didrive.sweeps", *HEAVY),
    "platform": ("didrive.sweeps",),
    "sweeps": (),
}


def _modules(folder: str) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file under a source folder."""
    out = {}
    for path in sorted((REPO / folder).rglob("*.py")):
        parts = list(path.relative_to(REPO / folder).with_suffix("").parts)
        if "__pycache__" in parts:
            continue
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join([FOLDERS[folder], *parts])] = path
    return out


def _imports(module: str, source: str, is_package: bool = False) -> set[str]:
    """Every module name a file imports, relative imports made absolute."""
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                target = f"{base}.{target}" if target else base
            names.add(target)
            # `from didrive import platform` imports didrive.platform.
            names.update(f"{target}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def _file_imports(module: str, path: Path) -> set[str]:
    return _imports(module, path.read_text(), is_package=path.name == "__init__.py")


def _hits(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _all_modules() -> list:
    return [
        pytest.param(folder, mod, path, id=mod)
        for folder in FOLDERS
        for mod, path in _modules(folder).items()
    ]


def test_walk_finds_the_bottom_layer() -> None:
    assert "didrive.data.layout" in _modules("data")
    assert set(FOLDERS) == set(FORBIDDEN), "a new top-level folder needs its row in FORBIDDEN"


@pytest.mark.parametrize(("folder", "module", "path"), _all_modules())
def test_imports_point_downward(folder: str, module: str, path: Path) -> None:
    imports = _file_imports(module, path)
    upward = sorted(n for n in imports if _hits(n, FORBIDDEN[folder]))
    assert not upward, f"{path.relative_to(REPO)} may not import {upward} (layer rule)"
    # The folders are reachable only through `didrive.*`; a bare `import algorithms` or
    # `from platform.world import ...` works only with the repo root on sys.path.
    bare = sorted(
        n
        for n in imports
        if n.split(".")[0] in set(FOLDERS) - {"platform"} or n.startswith("platform.")
    )
    assert not bare, f"{path.relative_to(REPO)}: import through didrive.*, not {bare}"


def test_relative_imports_resolve() -> None:
    """The resolver itself, on made-up modules deep in the tree."""
    src = "from ..data import layout\nfrom ...platform.world import env\nfrom . import x\n"
    names = _imports("didrive.algorithms.nets.mlp", src)
    assert {"didrive.algorithms.data", "didrive.algorithms.data.layout"} <= names
    assert "didrive.platform.world.env" in names
    assert "didrive.algorithms.nets.x" in names
    assert "didrive.sweeps.y" in _imports("didrive.platform", "from ..sweeps import y", True)


def test_bottom_layer_imports_without_ray_or_mlflow() -> None:
    modules = sorted(m for folder in BOTTOM for m in _modules(folder))
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print(json.dumps(sorted(n for n in sys.modules if n.split('.')[0] in "
        f"{(*HEAVY, 'didrive')!r} and not n.startswith(('didrive.algorithms', 'didrive.data')))))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr
    loaded = [n for n in json.loads(proc.stdout.strip().splitlines()[-1]) if n != "didrive"]
    assert not loaded, f"importing algorithms/ and data/ pulled in {loaded}"
