"""One import name (issue 12, item 7): the source folders engine/, server/ and client/ install as
``pipebed.engine``, ``pipebed.server`` and ``pipebed.client``; the client needs none of the engine's
dependencies."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "numpy", "scipy", "viser", "dask", "distributed", "matplotlib", "zarr",
         "xarray", "fastapi", "uvicorn", "pyfftw")


def test_no_module_imports_the_bare_folder_names() -> None:
    """Every import of the project's own code goes through ``pipebed.``; a bare ``engine`` would
    load a second copy of the module (two kernel caches, two class identities)."""
    bare = []
    for path in ROOT.rglob("*.py"):
        if any(part.startswith(".") for part in path.relative_to(ROOT).parts):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                     else [])
            bare += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                     if n.split(".")[0] in {"engine", "server", "client", "viewer"}]
    assert not bare, bare


def test_no_code_in_strings_or_docs_imports_the_bare_folder_names() -> None:
    """The same for code in strings (subprocess scripts, the server's banner and landing page)
    and in the docs: ``python -c "import engine"`` from the repository root would load a second
    copy of the engine and compile its kernels again under the other name."""
    pattern = re.compile(r"(?<!pipebed )\bimport (\w+, )*(engine|server|client|viewer)\b"
                         r"|\bfrom (engine|server|client|viewer)(\.\w+)* import\b")
    hits = []
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT)
        if (path.suffix not in {".py", ".md", ".sh", ".toml"} or path.name == "test_packaging.py"
                or any(part.startswith(".") for part in rel.parts)):
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            hits += [f"{rel}:{n} {m.group(0)}" for m in pattern.finditer(line)]
    assert not hits, hits


def test_the_core_install_is_the_client_only() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {d.split(">")[0].split("[")[0].split("<")[0].strip().lower()
            for d in meta["dependencies"]}
    assert not core & set(HEAVY), core & set(HEAVY)
    assert {"server", "viewer", "dask", "plot", "test"} <= set(meta["optional-dependencies"])
    assert meta["scripts"]["pipebed"] == "pipebed:main"


def test_client_imports_without_the_engine_dependencies() -> None:
    """``from pipebed import Client`` and ``pipebed --version`` with every heavy package made
    unimportable; any other command names the extra to install."""
    code = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {HEAVY!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, Block())
import pipebed
from pipebed import Client
c = Client("http://127.0.0.1:9")
assert pipebed.main(["--version"]) == 0
try:
    pipebed.main(["check", "scenes/first.toml"])
except SystemExit as exc:
    print(exc)
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "pipebed 0.1.0" in out.stdout
    assert "pip install 'pipebed[server]'" in out.stdout


def test_the_wheel_holds_one_top_level_package(tmp_path: Path) -> None:
    src = tmp_path / "src"  # a copy: building in the checkout would leave build/ in it
    for part in ("pipebed", "engine", "server", "client", "viewer"):
        shutil.copytree(ROOT / part, src / part, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                          str(tmp_path), str(src)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    (wheel,) = tmp_path.glob("pipebed-*.whl")
    tops = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert tops == {"pipebed", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in ("pipebed/engine/simulation.py", "pipebed/engine/contacts/forces.py",
                   "pipebed/engine/ibm/model.py", "pipebed/server/app.py",
                   "pipebed/server/routes/jobs.py", "pipebed/client/jobs.py",
                   "pipebed/viewer/app.py"):
        assert module in names
    for part in ("engine", "server", "client", "viewer"):  # every subpackage is listed
        for init in (ROOT / part).rglob("__init__.py"):
            assert f"pipebed/{init.relative_to(ROOT).as_posix()}" in names, init


def _modules() -> list[str]:
    names = []
    for part, package in (("pipebed", "pipebed"), ("engine", "pipebed.engine"),
                          ("server", "pipebed.server"), ("client", "pipebed.client"),
                          ("viewer", "pipebed.viewer")):
        for path in sorted((ROOT / part).rglob("*.py")):
            rel = path.relative_to(ROOT / part).with_suffix("")
            dotted = ".".join((package, *rel.parts))
            names.append(dotted.removesuffix(".__init__"))
    return names


def test_each_module_imports_alone() -> None:
    """No import cycles: every module imports first in a fresh set of pipebed modules (a cycle
    fails with 'partially initialized module' only when it is entered from the wrong end)."""
    code = f"""
import importlib, sys
failed = []
for name in {_modules()!r}:
    for loaded in [m for m in sys.modules if m == "pipebed" or m.startswith("pipebed.")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed.append(f"{{name}}: {{type(exc).__name__}}: {{exc}}")
print("\\n".join(failed))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", out.stdout


def test_the_engine_imports_neither_server_nor_client() -> None:
    offending = []
    for path in sorted((ROOT / "engine").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module:
                if node.module.startswith(("pipebed.server", "pipebed.client", "pipebed.viewer",
                                           "pipebed.cli")):
                    offending.append(f"{path.name}:{node.lineno} {node.module}")
    assert not offending, offending
