"""The kernels `companion simulate` calls, compiled ahead of time, so that a run starts without numba.

numba's first use in a process costs about 0.4 s before any cached kernel loads (importing numba and building
its CPU target; docs/performance.md, "The kernel library"): half of `companion simulate`'s time for the 100 s
paper flight.
`companion build-kernels` compiles the four kernels the command calls from Python (the closed loop, the flat
output's gains and state map, the log's formatter) into one extension module with numba's ahead-of-time
compiler, `numba.pycc`: the same source through the same LLVM, so the same results bit for bit (tests compare
the logs byte for byte).  `companion simulate` then takes them from it (`slungload.jit.use_library`) and never
imports numba.

The library is keyed by a hash of every source file of `slungload` and `companion` and of the numba, llvmlite,
numpy and Python it was built with: a library built from other sources or for another stack is never used
(the command then compiles with numba as before).  It lives in ``$SLUNGLOAD_KERNEL_DIR`` if set, else
``$XDG_CACHE_HOME/slungload/kernels`` (``~/.cache/slungload/kernels``), one directory per key.  Building needs
a C and C++ compiler (numba.pycc compiles numba's runtime with them).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

from slungload.errors import CompanionError

MODULE_NAME = "slungload_kernels"

_F1 = "float64[::1]"
_F2 = "float64[:, ::1]"
# "package.module.function" -> its signature.  The types are the ones `companion simulate` passes (tests check
# them against the JIT's own): an exported function takes exactly these, and nothing else.
EXPORTS = {
    "companion.studies.simulate.closed_loop":
        f"int64(int64, {_F1}, {_F1}, {_F1}, {_F1}, {_F1}, {_F2}, {_F2}, int64, int64, float64, int64, float64, "
        f"float64, float64, {_F2}, {_F2}, int64, {_F1}, {_F1}, {_F2}, int64[::1], {_F1}, {_F1})",
    "slungload.flatness.flat_gains": f"UniTuple(float64, 3)({_F1})",
    "slungload.flatness.state_from_flag": f"void({_F1}, float64, float64, {_F1}, {_F1})",
    "slungload.io.csvformat._format_rows": f"int64({_F2}, {_F2}, uint8[::1], int64[::1], boolean[::1], uint8[::1])",
}


class KernelLibraryError(CompanionError):
    """The library could not be built (no compiler, numba missing or disabled)."""


def export_name(qualified: str) -> str:
    """The library's name for a kernel: its dotted path with the dots as double underscores."""
    return qualified.replace(".", "__")


def _package_dir(name: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise KernelLibraryError(f"package {name} not found")
    return Path(spec.origin).parent


def source_key() -> str:
    """A hash of what the library is compiled from and for: every .py of slungload and companion, and the
    version files of numba, llvmlite and numpy, with Python's version and platform."""
    h = hashlib.sha256()
    h.update(f"{sys.version}|{sys.platform}|{sys.implementation.cache_tag}".encode())
    for package in ("slungload", "companion"):
        root = _package_dir(package)
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(b"\0")
            h.update(path.read_bytes())
    for package, version_file in (("numba", "_version.py"), ("llvmlite", "_version.py"), ("numpy", "version.py")):
        try:
            h.update((_package_dir(package) / version_file).read_bytes())
        except (KernelLibraryError, OSError):
            h.update(f"no {package}".encode())
    return h.hexdigest()[:32]


def library_root() -> Path:
    if os.environ.get("SLUNGLOAD_KERNEL_DIR"):
        return Path(os.environ["SLUNGLOAD_KERNEL_DIR"])
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "slungload" / "kernels"


def library_dir(key: str | None = None) -> Path:
    return library_root() / (key or source_key())


def _library_file(directory: Path) -> Path | None:
    found = sorted(directory.glob(f"{MODULE_NAME}*{importlib.machinery.EXTENSION_SUFFIXES[0]}"))
    return found[0] if found else None


def activate() -> bool:
    """Make `slungload.jit` take the kernels from the library built for the current sources, if there is one
    (True), before any kernel module is imported; else change nothing (False: numba compiles as usual)."""
    from slungload import jit

    # Too late once numba compiles kernels here (an embedding process, a test calling the CLI in-process):
    # the two would each hold half of them.
    if not jit.library_allowed() or os.environ.get("SLUNGLOAD_KERNEL_LIBRARY", "1") == "0":
        return False
    directory = library_dir()
    path = _library_file(directory)
    if path is None:
        return False
    try:
        manifest = json.loads((directory / "manifest.json").read_text())
        loader = importlib.machinery.ExtensionFileLoader(MODULE_NAME, str(path))
        spec = importlib.util.spec_from_file_location(MODULE_NAME, path, loader=loader)
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except (OSError, ImportError, ValueError) as exc:  # a damaged or partial library: compile as usual
        print(f"companion: note: kernel library {directory} not used: {exc}", file=sys.stderr)
        return False
    jit.use_library(module, {q: export_name(q) for q in EXPORTS},
                    f"numba {manifest.get('numba', '?')}, ahead of time (kernel library {directory.name[:8]})")
    return True


def build() -> Path:
    """Compile the library for the current sources into `library_dir()`; returns that directory."""
    from slungload import jit

    if not jit.ENABLED:
        raise KernelLibraryError("the kernel library needs numba (pip install 'slungload[fast]'), and "
                                 "SLUNGLOAD_JIT=0 is not to be set")
    import importlib
    import shutil
    import tempfile
    import warnings

    import numba

    with warnings.catch_warnings():
        # numba.pycc is "pending deprecation" (since numba 0.57, with a replacement announced); we know, and a
        # numba without it is reported below.
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)
        try:
            from numba.pycc import CC
        except ImportError as exc:
            raise KernelLibraryError(f"numba {numba.__version__} has no ahead-of-time compiler (numba.pycc): "
                                     f"{exc}; companion simulate compiles its kernels with the JIT") from exc

    key = source_key()
    directory = library_dir(key)
    try:
        cc = CC(MODULE_NAME)
    except Exception as exc:  # numba.pycc checks for a C compiler here (a RuntimeError when there is none)
        first = str(exc).split(". ")[0].splitlines()[0]
        raise KernelLibraryError(f"numba.pycc finds no C compiler to build the kernel library with ({first}); "
                                 "companion simulate compiles its kernels with the JIT") from exc
    cc.verbose = False
    for qualified, signature in EXPORTS.items():
        module_name, function = qualified.rsplit(".", 1)
        kernel = getattr(importlib.import_module(module_name), function)
        cc.export(export_name(qualified), signature)(getattr(kernel, "py_func", kernel))
    directory.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory.parent, prefix=".build-") as tmp:
        cc.output_dir = tmp
        try:
            cc.compile()
        except Exception as exc:  # numba.pycc reports a missing compiler or a failed link in many types
            raise KernelLibraryError(f"building the kernel library failed: {type(exc).__name__}: {exc}") from exc
        built = _library_file(Path(tmp))
        if built is None:
            raise KernelLibraryError(f"building the kernel library wrote no {MODULE_NAME} module in {tmp}")
        (Path(tmp) / "manifest.json").write_text(json.dumps({
            "key": key, "numba": numba.__version__, "exports": EXPORTS,
            "built": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }, indent=2) + "\n")
        staged = Path(tmp) / "library"
        staged.mkdir()
        for f in (built, Path(tmp) / "manifest.json"):
            shutil.move(str(f), staged / f.name)
        if directory.exists():
            shutil.rmtree(directory)
        # One rename: a concurrent `companion simulate` sees the whole library or none of it.
        try:
            os.replace(staged, directory)
        except OSError as exc:
            if _library_file(directory) is None:  # not another build of the same sources finishing first
                raise KernelLibraryError(f"could not put the kernel library in {directory}: {exc}") from exc
    return directory


def cmd_build_kernels(args) -> int:
    t0 = time.perf_counter()
    directory = build()
    print(f"built the kernel library in {time.perf_counter() - t0:.1f} s: {directory}")
    print("companion simulate takes its kernels from it while the sources stay as they are")
    return 0


def add_parser(sub) -> None:
    b = sub.add_parser("build-kernels", help="compile companion simulate's kernels ahead of time (a faster start)",
                       description="\n\n".join(__doc__.split("\n\n")[1:3]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.set_defaults(func=cmd_build_kernels)
