"""Architecture rules: the layers of docs/architecture.md, checked by import-linter, and a pure core.

The contracts live in pyproject.toml ([tool.importlinter]); these tests run them, check that they name every
module (a new module outside every layer would escape them), that they do catch a planted violation, and that
the math does no I/O.
"""

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
IO_MODULES = {"socket", "subprocess", "threading", "asyncio", "logging", "pymavlink", "zenoh", "csv", "json", "io",
              "sys", "os", "time", "signal", "select", "serial", "matplotlib"}
# The core: every module directly in slungload/ but the JIT switch (it reads SLUNGLOAD_JIT from the environment).
CORE = sorted(p for p in (ROOT / "slungload").glob("*.py") if p.name not in ("__init__.py", "jit.py"))
PURE = CORE + sorted((ROOT / "companion" / "controllers").glob("*.py"))


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def lint(root: Path) -> subprocess.CompletedProcess:
    # A process of its own, so the packages are found under `root` (a copy, for the planted violation).
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; "
                           "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True))"],
                          cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_import_contracts_are_kept():
    r = lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]


def test_every_module_is_in_a_layer():
    layered = set()
    for c in CONTRACTS:
        for layer in c.get("layers", []):
            layered.update(m.strip() for m in layer.replace("|", ":").split(":"))
    for pkg in ("companion", "slungload"):
        for path in (ROOT / pkg).iterdir():
            if path.name.startswith(("_", ".")) or not (path.suffix == ".py" or (path / "__init__.py").exists()):
                continue
            name = f"{pkg}.{path.stem}"
            assert name in layered, f"{name} is in no layer of pyproject.toml's [tool.importlinter] contracts"


def test_the_contracts_catch_a_planted_violation(tmp_path):
    for pkg in ("companion", "sitl", "slungload"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    (tmp_path / "slungload" / "params.py").write_text(
        (ROOT / "slungload" / "params.py").read_text() + "\nimport sitl.vehicle  # planted\n")
    r = lint(tmp_path)
    assert r.returncode != 0 and "slungload.params" in r.stdout and "sitl" in r.stdout, r.stdout[-3000:]


def test_math_modules_do_no_io():
    for path in PURE:
        names = imports(path)
        bad = [n for n in names if n.split(".")[0] in IO_MODULES]
        rel = path.relative_to(ROOT)
        assert not bad, f"{rel} imports {bad}"
        assert "open(" not in path.read_text() and "print(" not in path.read_text(), rel
