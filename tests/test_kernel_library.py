"""The kernel library (`companion build-kernels`): the same bytes as the JIT, without numba, and only when current."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from numba.core import sigutils

from companion.studies import kernel_library
from companion.studies.kernel_library import EXPORTS

ROOT = Path(__file__).resolve().parent.parent

# A `companion simulate` in a process of its own that says afterwards whether numba was imported.
SIMULATE = """
import sys
from companion import cli
rc = cli.main(sys.argv[1:])
print("NUMBA-IMPORTED" if "numba" in sys.modules else "NUMBA-NOT-IMPORTED")
sys.exit(rc)
"""


def simulate(tmp_path: Path, name: str, config: str, env: dict) -> subprocess.CompletedProcess:
    out = tmp_path / name
    return subprocess.run([sys.executable, "-c", SIMULATE, "simulate", "--config", config, "--duration", "20",
                           "--no-plots", "--progress", "off", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """A library built for the checkout's sources in a directory of the test's own."""
    root = tmp_path_factory.mktemp("kernels")
    env = dict(os.environ, SLUNGLOAD_KERNEL_DIR=str(root))
    r = subprocess.run([sys.executable, "-m", "companion.cli", "build-kernels"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return root, env


def test_the_exported_signatures_are_the_ones_simulate_passes():
    """A kernel whose arguments changed would no longer take what `companion simulate` gives it from the
    library: the types exported must be the ones the JIT compiled for in a real run."""
    import importlib

    from companion import config
    from companion.studies import simulate as sim
    from slungload.io import csvformat

    csvformat.format_rows(sim.run(config.load("paper"), duration=0.05).log)
    for qualified, text in EXPORTS.items():
        module, function = qualified.rsplit(".", 1)
        dispatcher = getattr(importlib.import_module(module), function)
        args, ret = sigutils.normalize_signature(text)
        compiled = dispatcher.nopython_signatures
        assert [(tuple(s.args), s.return_type) for s in compiled] == [(tuple(args), ret)], qualified


@pytest.mark.parametrize("config", ["paper", "improved", "lqr"])
def test_simulate_from_the_library_writes_the_jits_bytes_without_numba(library, tmp_path, config):
    root, env = library
    with_library = simulate(tmp_path, "library", config, env)
    assert with_library.returncode == 0, with_library.stderr
    assert "NUMBA-NOT-IMPORTED" in with_library.stdout
    without = simulate(tmp_path, "jit", config, dict(env, SLUNGLOAD_KERNEL_LIBRARY="0"))
    assert without.returncode == 0, without.stderr
    assert "NUMBA-IMPORTED" in without.stdout
    assert (tmp_path / "library" / "log.csv").read_bytes() == (tmp_path / "jit" / "log.csv").read_bytes()
    a = json.loads((tmp_path / "library" / "summary.json").read_text())
    b = json.loads((tmp_path / "jit" / "summary.json").read_text())
    assert "ahead of time" in a.pop("backend") and "ahead of time" not in b.pop("backend")
    for wall_clock in ("wall_time_s", "real_time_factor"):
        a.pop(wall_clock), b.pop(wall_clock)
    assert a == b


def test_a_library_of_other_sources_is_not_used(library, tmp_path):
    """Libraries are found by the hash of the sources: one built from other sources (here: the same files
    under another key) is never loaded, and the command compiles with numba as before."""
    root, env = library
    current = root / kernel_library.source_key()
    assert current.is_dir()
    other = tmp_path / "kernels"
    shutil.copytree(current, other / ("0" * 32))
    r = simulate(tmp_path, "run", "paper", dict(env, SLUNGLOAD_KERNEL_DIR=str(other)))
    assert r.returncode == 0, r.stderr
    assert "NUMBA-IMPORTED" in r.stdout
    assert "ahead of time" not in json.loads((tmp_path / "run" / "summary.json").read_text())["backend"]


def test_a_damaged_library_is_reported_and_skipped(library, tmp_path):
    root, env = library
    broken = tmp_path / "kernels" / kernel_library.source_key()
    shutil.copytree(root / kernel_library.source_key(), broken)
    for f in broken.glob(f"{kernel_library.MODULE_NAME}*"):
        f.write_bytes(b"not an extension module")
    r = simulate(tmp_path, "run", "paper", dict(env, SLUNGLOAD_KERNEL_DIR=str(tmp_path / "kernels")))
    assert r.returncode == 0, r.stderr
    assert "kernel library" in r.stderr and "not used" in r.stderr
    assert "NUMBA-IMPORTED" in r.stdout


def test_the_key_follows_the_sources(tmp_path):
    """Any change to a kernel's source gives another key (the hash covers every file of both packages)."""
    for pkg in ("companion", "slungload"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    code = "from companion.studies.kernel_library import source_key; print(source_key())"

    def key():
        return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(tmp_path)),
                              capture_output=True, text=True, check=True, timeout=60).stdout.strip()

    before = key()
    assert before == kernel_library.source_key()
    plant = tmp_path / "slungload" / "plant.py"
    plant.write_text(plant.read_text().replace("h = 0.5 * dt", "h = dt * 0.5"))
    assert key() != before


def test_a_numba_that_does_not_import_leaves_the_kernels_in_plain_python(tmp_path):
    """numba is imported only when the first kernel is defined; a numba that fails there (one this numpy is
    too new for raises ImportError) must still leave a working, slower process that says why."""
    fake = tmp_path / "numba"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('Numba needs NumPy 2.5 or less')\n")
    code = ("from slungload import jit, plant; import numpy as np; s = np.zeros(8); "
            "plant.rk4_steps(s, 1.0, 0.0, 0.0, 0.0, 0.0, np.array([1.0, 0.2, 0.3, 9.81, 0.01]), 0.01, 1); "
            "print(jit.ENABLED, jit.backend(), round(s[3], 6)); print(jit.slow_path_notice())")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(tmp_path)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    first, notice = r.stdout.splitlines()
    assert first.startswith("False python")
    assert "does not import" in notice


@pytest.mark.parametrize("env, says", [({"CC": "/bin/false"}, "no C compiler"),
                                       ({"SLUNGLOAD_JIT": "0"}, "SLUNGLOAD_JIT=0")])
def test_build_kernels_without_what_it_needs_fails_cleanly(tmp_path, env, says):
    """No compiler (CC pointing at a program that fails), or the JIT disabled: a clear error, exit 1, nothing
    written, no traceback."""
    r = subprocess.run([sys.executable, "-m", "companion.cli", "build-kernels"], cwd=ROOT,
                       env=dict(os.environ, SLUNGLOAD_KERNEL_DIR=str(tmp_path / "kernels"), **env),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    assert says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "kernels").exists()
