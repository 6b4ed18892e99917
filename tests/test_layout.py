"""Architecture rules: sitl/ never imports companion/; the math modules do no I/O."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IO_MODULES = {"socket", "subprocess", "threading", "asyncio", "logging", "pymavlink", "zenoh", "csv", "json", "io",
              "sys", "os", "time", "signal", "select", "serial", "matplotlib"}
PURE = ["slungload/model.py", "slungload/flatness.py", "slungload/references.py", "companion/controllers/base.py",
        "companion/controllers/gains.py", "companion/controllers/kernels.py", "companion/controllers/sliding.py",
        "companion/controllers/lqr.py", "slungload/plant.py", "slungload/params.py"]


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_sitl_never_imports_companion():
    for path in (ROOT / "sitl").rglob("*.py"):
        bad = [n for n in imports(path) if n == "companion" or n.startswith("companion.")]
        assert not bad, f"{path} imports {bad}"
    for path in (ROOT / "slungload").rglob("*.py"):
        bad = [n for n in imports(path) if n.split(".")[0] in ("companion", "sitl")]
        assert not bad, f"{path} imports {bad}"


def test_math_modules_do_no_io():
    for rel in PURE:
        names = imports(ROOT / rel)
        bad = [n for n in names if n.split(".")[0] in IO_MODULES]
        assert not bad, f"{rel} imports {bad}"
        assert "open(" not in (ROOT / rel).read_text() and "print(" not in (ROOT / rel).read_text(), rel
