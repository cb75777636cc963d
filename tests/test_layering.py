"""Layers, arrows downward only: sweeps -> platform -> {algorithms, data}; Ray only in the top two.

The static checks parse every module's imports (including ones inside functions, and relative
ones resolved against the module's package); the runtime check imports every module of the bottom
layer in a fresh interpreter and looks at sys.modules. Files are walked at test time, so new
modules are covered without touching this file.

Between the project's modules there are no import circles and no module imports the module that
loads it (`importlib.import_module`, e.g. cli.py loading the command modules): the graph has an
edge for every import statement, at module top, inside a function or under TYPE_CHECKING, and for
every `import_module` call, resolved from its string. A circle that must stay for now is named in
KNOWN_CYCLES with its reason, and the test fails once it is gone so that the entry goes too.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from collections.abc import Iterator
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


# -- the import graph between the project's modules ----------------------------------------------


KNOWN_CYCLES: dict[frozenset[str], str] = {}
"""Import circles that stay for now, each with why; nothing else is exempt."""

UNRESOLVED_LOADS: dict[tuple[str, str], str] = {
    ("didrive.data.export", "importlib.import_module(module)"):
        "loads the optional third-party exporters (d3rlpy, minari: INSTALL_HINTS), no project "
        "module",
}
"""`import_module` calls whose target the walk cannot read from the source, each with what it
loads; an unlisted one fails the test."""

MODULES: dict[str, Path] = {m: p for folder in FOLDERS for m, p in _modules(folder).items()}


def _project_module(name: str) -> str | None:
    """The project module an imported name lives in (`didrive.platform.cli.emit` -> cli)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _is_import_module(call: ast.Call) -> bool:
    func = call.func
    return (isinstance(func, ast.Attribute) and func.attr == "import_module") or (
        isinstance(func, ast.Name) and func.id == "import_module")


def _constant_strings(name: str, module: str) -> list[str] | None:
    """The strings of a module-level tuple or list `name` in `module`, following one
    `from M import name`; None if it is not one."""
    tree = ast.parse(MODULES[module].read_text())
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else (
            [node.target] if isinstance(node, ast.AnnAssign) else [])
        value = getattr(node, "value", None)
        if any(isinstance(t, ast.Name) and t.id == name for t in targets) and isinstance(
                value, ast.Tuple | ast.List):
            strings = [e.value for e in value.elts if isinstance(e, ast.Constant)]
            return [str(v) for v in strings] if len(strings) == len(value.elts) else None
        if isinstance(node, ast.ImportFrom) and node.module in MODULES and any(
                alias.name == name and alias.asname is None for alias in node.names):
            return _constant_strings(name, node.module)
    return None


def _bound_values(variable: str, scope: ast.AST, module: str) -> list[str] | None:
    """The values `variable` takes in `scope` when the code bounds it by a constant collection
    (`for variable in NAMES`, `if variable not in NAMES: raise`); None if it does not."""
    collections: list[ast.expr] = []
    for node in ast.walk(scope):
        if isinstance(node, ast.For | ast.comprehension) and isinstance(node.target, ast.Name) \
                and node.target.id == variable:
            iterable = node.iter
            collections += [iterable.body, iterable.orelse] if isinstance(
                iterable, ast.IfExp) else [iterable]
        elif isinstance(node, ast.Compare) and isinstance(node.left, ast.Name) \
                and node.left.id == variable and isinstance(node.ops[0], ast.In | ast.NotIn):
            collections.append(node.comparators[0])
    values: list[str] = []
    for collection in collections:
        if isinstance(collection, ast.Tuple | ast.List) and not collection.elts:
            continue
        strings = _constant_strings(collection.id, module) if isinstance(
            collection, ast.Name) else None
        if strings is None:
            return None
        values += strings
    return values if collections else None


def _string_targets(node: ast.expr, scope: ast.AST, module: str) -> list[str] | None:
    """What a module-name expression can be: a literal; an f-string `prefix.{v}` (`prefix.` and
    each value `v` is bound to, else every direct child of the package `prefix`); a variable
    assigned one of those in `scope`. None: not readable from the source."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.JoinedStr) and isinstance(node.values[0], ast.Constant):
        prefix = str(node.values[0].value)
        last = node.values[-1]
        if len(node.values) == 2 and prefix.endswith(".") and isinstance(last, ast.FormattedValue):
            bound = _bound_values(last.value.id, scope, module) if isinstance(
                last.value, ast.Name) else None
            if bound is not None:
                return [prefix + value for value in bound]
            depth = prefix.count(".")
            return [m for m in MODULES if m.startswith(prefix) and m.count(".") == depth]
        return None
    if isinstance(node, ast.Name):
        values = [
            assign.value
            for assign in ast.walk(scope)
            if isinstance(assign, ast.Assign)
            and any(isinstance(t, ast.Name) and t.id == node.id for t in assign.targets)
        ]
        targets = [_string_targets(value, scope, module) for value in values]
        if values and all(t is not None for t in targets):
            return [name for t in targets for name in t or ()]
    return None


def _scopes(tree: ast.Module) -> Iterator[tuple[ast.AST, ast.Call]]:
    """Every import_module call with its innermost enclosing function (or the module)."""
    def walk(node: ast.AST, scope: ast.AST) -> Iterator[tuple[ast.AST, ast.Call]]:
        for child in ast.iter_child_nodes(node):
            inner = child if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else scope
            if isinstance(child, ast.Call) and _is_import_module(child):
                yield scope, child
            yield from walk(child, inner)

    return walk(tree, tree)


def _dynamic_loads(module: str, path: Path) -> tuple[set[str], list[str]]:
    """Project modules `module` loads through import_module, and the calls it cannot resolve."""
    loads: set[str] = set()
    unresolved: list[str] = []
    for scope, call in _scopes(ast.parse(path.read_text())):
        targets = _string_targets(call.args[0], scope, module) if call.args else None
        if targets is None:
            unresolved.append(ast.unparse(call))
        loads.update(t for t in targets or () if t in MODULES and t != module)
    return loads, unresolved


def _graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """module -> modules it imports (every import statement), module -> modules it loads."""
    imports, loads = {}, {}
    for module, path in MODULES.items():
        named = (_project_module(n) for n in _file_imports(module, path))
        imports[module] = {m for m in named if m is not None and m != module}
        loads[module] = _dynamic_loads(module, path)[0]
    return imports, loads


def _cycles(edges: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(frozenset(component))
    return found


def _path(edges: dict[str, set[str]], start: str, goal: str) -> list[str] | None:
    """A shortest import chain start -> ... -> goal, or None."""
    parents: dict[str, str | None] = {start: None}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(edges[node]):
                if child not in parents:
                    parents[child] = node
                    following.append(child)
        frontier = following
        if goal in parents:
            chain, node_or_none = [], goal
            while node_or_none is not None:
                chain.append(node_or_none)
                node_or_none = parents[node_or_none]
            return chain[::-1]
    return None


def test_the_graph_sees_function_level_and_dynamic_imports() -> None:
    """The walk on made-up modules: an import inside a function and an f-string load count."""
    tree = ast.parse("def f(name):\n    module = f'didrive.platform.commands.{name}'\n"
                     "    return importlib.import_module(module)\n")
    (scope, call), = _scopes(tree)
    targets = _string_targets(call.args[0], scope, "didrive.platform.cli")
    assert targets is not None and "didrive.platform.commands.train" in targets
    assert not any(t.startswith("didrive.platform.commands.train.") for t in targets)
    bounded = ast.parse("def f(name):\n    if name not in ALGORITHM_NAMES:\n        raise\n"
                        "    return import_module(f'didrive.algorithms.{name}')\n")
    (scope, call), = _scopes(bounded)
    targets = _string_targets(call.args[0], scope, "didrive.platform.bench.train")
    assert targets is not None and "didrive.algorithms.iql" in targets
    assert "didrive.algorithms.checkpoint" not in targets  # bound by registry's names
    assert "didrive.platform.commands.train" in _graph()[1]["didrive.platform.cli"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset("abc")]
    assert _path({"a": {"b"}, "b": {"c"}, "c": set()}, "a", "c") == ["a", "b", "c"]


def test_every_dynamic_load_is_resolved_or_named() -> None:
    unresolved = {
        (module, call) for module, path in MODULES.items()
        for call in _dynamic_loads(module, path)[1]
    }
    unnamed = sorted(unresolved - set(UNRESOLVED_LOADS))
    assert not unnamed, f"import_module calls this test cannot resolve: {unnamed}"
    stale = sorted(set(UNRESOLVED_LOADS) - unresolved)
    assert not stale, f"UNRESOLVED_LOADS names calls that are gone: {stale}"


def test_no_module_imports_the_module_that_loads_it() -> None:
    imports, loads = _graph()
    combined = {m: imports[m] | loads[m] for m in MODULES}
    back = []
    for loader, loaded_modules in sorted(loads.items()):
        for loaded in sorted(loaded_modules):
            chain = _path(combined, loaded, loader)
            if chain is not None:
                back.append(" -> ".join(chain))
    assert not back, "modules importing the module that loads them:\n" + "\n".join(back)


def test_no_import_cycles() -> None:
    imports, loads = _graph()
    combined = {m: imports[m] | loads[m] for m in MODULES}
    cycles = _cycles(combined)
    new = [c for c in cycles if c not in KNOWN_CYCLES]
    shown = [" <-> ".join(sorted(c)) for c in new]
    assert not new, "import cycles between the project's modules:\n" + "\n".join(shown)
    stale = [" <-> ".join(sorted(c)) for c in KNOWN_CYCLES if c not in cycles]
    assert not stale, f"KNOWN_CYCLES names cycles that are gone (remove them): {stale}"
