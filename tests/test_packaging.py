"""The wheel is the product: build it, install it into a bare venv, import every module from it.

With an explicit package list in pyproject.toml, a new subfolder that nobody adds there silently
drops out of the wheel while the editable install (which maps whole folders) keeps working. So the
wheel is built from a copy of the sources as a clean clone has them, checked against the source
tree file by file, and imported in a new venv that sees the dev venv's third-party packages but
not its editable `didrive` finder: a `.pth` file there names the dev site-packages as a path line,
which site.py appends to sys.path without processing the `.pth` files inside it.
"""

from __future__ import annotations

import configparser
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGE_DIRS: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]
"""Subpackage -> source folder, e.g. "didrive.platform" -> "platform"."""

# Run inside a venv's python: import each module named in argv[1] (a JSON list), then report
# failures, where every didrive module came from, whether setuptools' editable finder was loaded,
# and what the `didrive` console script resolves to.
PROBE = r"""
import importlib, importlib.metadata, json, sys, traceback
failed = {}
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
    except BaseException:
        failed[name] = traceback.format_exc(limit=-3)
origins = {}
for name, mod in sorted(sys.modules.items()):
    if name == "didrive" or name.startswith("didrive."):
        file = getattr(mod, "__file__", None)
        origins[name] = [file] if file else list(getattr(mod, "__path__", []))
editable = sorted(n for n in sys.modules if n.startswith("__editable__"))
editable += [repr(f) for f in sys.meta_path if "editable" in type(f).__module__]
script = None
if len(sys.argv) > 2:
    try:
        (ep,) = importlib.metadata.entry_points(group="console_scripts", name=sys.argv[2])
        script = {"value": ep.value, "callable": callable(ep.load())}
    except BaseException:
        script = {"error": traceback.format_exc(limit=-3)}
print(json.dumps({"failed": failed, "origins": origins, "editable": editable, "script": script}))
"""


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _source_files() -> list[str]:
    """Repo-relative paths of the files a clean clone would have, plus untracked, unignored ones."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            check=True,
            text=True,
        ).stdout
        files = [f for f in out.split("\0") if f]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk, skipping caches
        files = [
            str(p.relative_to(REPO))
            for p in REPO.rglob("*")
            if p.is_file() and not {".git", ".venv", "__pycache__"} & set(p.parts)
        ]
    return sorted(f for f in files if (REPO / f).is_file())  # --cached lists deleted files too


def _under(files: list[str], folder: str) -> list[str]:
    return [f for f in files if f.startswith(folder + "/")]


def _wheel_path(package: str, folder: str, source: str) -> str:
    return package.replace(".", "/") + source[len(folder) :]


def _probe(python: Path | str, modules: list[str], script: str | None, cwd: Path) -> dict:
    args = [str(python), "-c", PROBE, json.dumps(modules)] + ([script] if script else [])
    proc = subprocess.run(
        args, cwd=cwd, env=_clean_env(), capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sources() -> list[str]:
    return _source_files()


@pytest.fixture(scope="module")
def wheel(sources: list[str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built without isolation from a copy of the root files and the package folders.

    A copy, because an in-tree build reuses build/lib, and a module deleted from the sources would
    live on there and in the wheel.
    """
    tmp = tmp_path_factory.mktemp("wheel")
    src, out = tmp / "src", tmp / "dist"
    for f in sources:
        if "/" not in f or f.split("/", 1)[0] in PACKAGE_DIRS.values():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / f, src / f)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "build",
            "--wheel",
            "--no-isolation",
            "--outdir",
            str(out),
            str(src),
        ],
        cwd=tmp,
        env=_clean_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, (
        f"wheel build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    )
    (whl,) = out.glob("*.whl")
    return whl


@pytest.fixture(scope="module")
def wheel_names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as zf:
        return set(zf.namelist())


@pytest.fixture(scope="module")
def fresh_python(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A new venv holding the unpacked wheel; third-party packages come from the dev venv."""
    root = tmp_path_factory.mktemp("freshvenv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            env=_clean_env(),
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    dev_paths = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site / "zz_dev_venv.pth").write_text("".join(f"{p}\n" for p in dev_paths))
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(site)
    return python


def test_wheel_holds_every_source_module(sources: list[str], wheel_names: set[str]) -> None:
    missing = [
        f"{src} (expected {_wheel_path(pkg, folder, src)})"
        for pkg, folder in PACKAGE_DIRS.items()
        for src in _under(sources, folder)
        if src.endswith(".py") and _wheel_path(pkg, folder, src) not in wheel_names
    ]
    assert not missing, (
        "source modules missing from the wheel; add their subpackages (e.g. didrive.platform.x for "
        "platform/x/) to [tool.setuptools] packages in pyproject.toml:\n  " + "\n  ".join(missing)
    )


def test_wheel_holds_sweep_definitions(sources: list[str], wheel_names: set[str]) -> None:
    yamls = [f for f in _under(sources, "sweeps") if f.endswith((".yaml", ".yml", ".json"))]
    missing = [f for f in yamls if _wheel_path("didrive.sweeps", "sweeps", f) not in wheel_names]
    assert not missing, (
        "sweep files missing from the wheel (the figures files of sweeps/figures included: --plan "
        "reads them); check [tool.setuptools.package-data]:\n  " + "\n  ".join(missing)
    )


def test_wheel_layout(wheel_names: set[str]) -> None:
    tops = {n.split("/", 1)[0] for n in wheel_names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert tops - dist_info == {"didrive"}, f"unexpected top-level entries: {tops - dist_info}"
    assert "didrive/__init__.py" not in wheel_names, "didrive must stay a namespace package"
    assert "didrive/platform/__init__.py" not in wheel_names
    assert not any(n.endswith(".pyc") or "__pycache__" in n for n in wheel_names)


def test_console_script_declared(wheel: Path, wheel_names: set[str]) -> None:
    (entry_points,) = [n for n in wheel_names if n.endswith(".dist-info/entry_points.txt")]
    parser = configparser.ConfigParser()
    with zipfile.ZipFile(wheel) as zf:
        parser.read_string(zf.read(entry_points).decode())
    assert parser.has_option("console_scripts", "didrive"), parser.sections()
    target = parser.get("console_scripts", "didrive")
    assert target == PYPROJECT["project"]["scripts"]["didrive"]
    module = target.split(":")[0].replace(".", "/")
    assert {f"{module}.py", f"{module}/__init__.py"} & wheel_names, f"{target}: module not in wheel"


def test_every_module_imports_from_the_wheel(
    fresh_python: Path, wheel_names: set[str], tmp_path: Path
) -> None:
    modules: set[str] = set()
    for name in wheel_names:
        if name.startswith("didrive/") and name.endswith(".py"):
            parts = name[: -len(".py")].split("/")
            if parts[-1] == "__main__":  # importing it would run the program
                continue
            if parts[-1] == "__init__":
                parts.pop()
            modules.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
    site = fresh_python.parent.parent
    report = _probe(fresh_python, sorted(modules), "didrive", cwd=tmp_path)

    assert not report["editable"], f"the dev venv's editable finder leaked in: {report['editable']}"
    assert not report["failed"], "modules that fail to import from the wheel:\n" + "\n".join(
        f"--- {m}\n{tb}" for m, tb in report["failed"].items()
    )
    assert set(report["origins"]) >= modules
    strays = {
        name: paths
        for name, paths in report["origins"].items()
        if not paths or not all(Path(p).resolve().is_relative_to(site.resolve()) for p in paths)
    }
    assert not strays, f"didrive modules imported from outside the fresh venv: {strays}"
    want = {"value": PYPROJECT["project"]["scripts"]["didrive"], "callable": True}
    assert report["script"] == want, report["script"]


def test_probe_sees_the_editable_install(tmp_path: Path) -> None:
    """The check above can fail: in the dev venv the same probe finds the editable finder."""
    report = _probe(sys.executable, ["didrive.platform"], None, cwd=tmp_path)
    assert report["editable"]
    assert str(REPO / "platform") in report["origins"]["didrive.platform"]


def test_stdlib_platform_not_shadowed() -> None:
    assert not (REPO / "platform" / "__init__.py").exists(), (
        "platform/__init__.py would shadow the standard library's `platform` from the repo root"
    )
    proc = subprocess.run(
        [sys.executable, "-c", "import platform; platform.system(); print(platform.__file__)"],
        cwd=REPO,
        env=_clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    origin = Path(proc.stdout.strip()).resolve()
    assert origin.parent == Path(sysconfig.get_paths()["stdlib"]).resolve(), origin
