"""Optional JIT for the numeric kernels (plant, controllers, simulator loop).

Kernels are written in the subset of Python that numba compiles: scalars,
`math`, and preallocated float64 arrays.  With numba installed they are
compiled (and cached on disk); without it, or with ``SLUNGLOAD_JIT=0`` in the
environment, the very same source runs as plain Python, so both paths give the
same results (tests compare them).

A third way serves the commands whose whole run is shorter than numba's start-up (about 0.4 s of importing
numba and building its target, before any cached kernel loads): `use_library` hands this module an extension
module of the same kernels compiled ahead of time (`companion.studies.kernel_library`).  The kernels it holds
are then taken from it, without importing numba at all; any other kernel runs as plain Python.  It must be
called before the kernels' modules are imported, since `njit` decides when a module defines its kernels.
"""

from __future__ import annotations

import importlib.util
import math
import os

DISABLED_BY_ENV = os.environ.get("SLUNGLOAD_JIT", "1") == "0"

_numba = None
_enabled = None  # whether the kernels run compiled: decided on first need (`ENABLED`), numba imported then
_library = None  # (extension module, {"module.function": exported name}) once `use_library` took one
_library_name = ""


def _compiled() -> bool:
    """Whether the kernels run compiled: from the library, or by numba (imported here, about 0.2 s, on the
    first kernel a module defines, so that a process that takes the library never imports it)."""
    global _enabled
    if _enabled is None:
        if DISABLED_BY_ENV:
            _enabled = False
        elif _library is not None:
            _enabled = True
        else:
            try:
                _load_numba()
                _enabled = True
            except ImportError:  # numba is an optional extra (pip install .[fast]), or one this numpy breaks
                _enabled = False
    return _enabled


def _load_numba():
    """numba, imported on first need; registers the compiled `sincos` with it."""
    global _numba
    if _numba is None:
        import numba

        _numba = numba
        _register_sincos()
    return _numba


def library_allowed() -> bool:
    """Whether `use_library` may still be called: the JIT not disabled, numba installed and not in use yet."""
    return not DISABLED_BY_ENV and _numba is None and _enabled is None and \
        importlib.util.find_spec("numba") is not None


def use_library(module, exports: dict[str, str], name: str) -> None:
    """Take the kernels named in `exports` ("package.module.function" -> their names in `module`, an extension
    compiled ahead of time from this very source) from `module` instead of compiling them; run any other kernel
    as plain Python, and never import numba.  `name` says what the library is, for `backend`."""
    global _library, _library_name
    if not library_allowed():
        raise RuntimeError("use_library must come before any kernel is defined, with the JIT enabled")
    _library = (module, dict(exports))
    _library_name = name


def njit(fn=None, *, refcount: bool = True, parallel: bool = False, nogil: bool = False, inline: bool = False):
    """Compile `fn` with numba when it is available and enabled, else return it.

    ``@njit(parallel=True)`` runs the kernel's `prange` loops on numba's threads (`set_threads`);
    ``@njit(nogil=True)`` releases the interpreter's lock while the kernel runs (other Python threads go on).

    ``@njit(refcount=False)`` is for kernels that create no arrays: numba then counts no references to the
    arrays they take (its ``_nrt`` flag), which otherwise costs two atomic operations per array argument
    whenever such a kernel calls a helper that LLVM does not inline.

    ``@njit(inline=True)`` puts the kernel's body into each compiled caller (numba's ``inline="always"``)
    instead of calling it: a call passes every array as its seven fields, which for the controllers' laws is
    40-50 arguments a step that LLVM would not inline.  For helpers called from ``refcount=False`` kernels
    only: inlined, a helper takes its caller's reference counting.  Same operations, same results.
    """
    if fn is None:
        return lambda f: njit(f, refcount=refcount, parallel=parallel, nogil=nogil, inline=inline)
    if not _compiled():
        return fn
    if _library is not None:
        module, exports = _library
        exported = exports.get(f"{fn.__module__}.{fn.__qualname__}")
        return getattr(module, exported) if exported else fn
    numba = _load_numba()
    # fastmath stays off: IEEE semantics keep the JIT and Python paths equal.
    options = dict(cache=True, fastmath=False, error_model="numpy", inline="always" if inline else "never")
    if not refcount:
        try:
            return numba.njit(**options, _nrt=False)(fn)
        except (KeyError, TypeError):  # a private flag: a numba without it compiles the same code counting
            pass
    return numba.njit(**options, parallel=parallel, nogil=nogil)(fn)


def __getattr__(name: str):
    # A loop whose iterations a parallel kernel shares out among threads (a plain range without numba).
    if name == "prange":
        return _load_numba().prange if _compiled() and _library is None else range
    if name == "ENABLED":  # whether the kernels run compiled (deciding it may import numba)
        return _compiled()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x).  Compiled, it is one call of the C library's ``sincos`` instead of two; glibc's results
    are bit for bit those of ``sin`` and ``cos`` (tests check it), so only the time changes, by about 1 % of
    the batch kernel's (docs/performance.md, "sin and cos in one call")."""
    return math.sin(x), math.cos(x)


def _register_sincos() -> None:
    """Compile `sincos` as one call of libm's ``sincos`` (a numba intrinsic)."""
    import ctypes.util

    from llvmlite import binding as llvm
    from llvmlite import ir
    from numba.core import cgutils, types
    from numba.extending import intrinsic, overload

    # The JIT resolves ``sincos`` among the process's symbols; the interpreter has loaded libm, but load it by
    # name too in case an embedding did not.
    libm = ctypes.util.find_library("m")
    if libm:
        llvm.load_library_permanently(libm)

    @intrinsic
    def _libm_sincos(typingctx, x):
        def codegen(context, builder, signature, args):
            double = ir.DoubleType()
            fnty = ir.FunctionType(ir.VoidType(), [double, double.as_pointer(), double.as_pointer()])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "sincos")
            s = cgutils.alloca_once(builder, double)
            c = cgutils.alloca_once(builder, double)
            builder.call(fn, [args[0], s, c])
            return context.make_tuple(builder, signature.return_type, [builder.load(s), builder.load(c)])

        return types.UniTuple(types.float64, 2)(types.float64), codegen

    @overload(sincos, jit_options={"cache": True})
    def _sincos_compiled(x):
        if isinstance(x, types.Float):
            return lambda x: _libm_sincos(float(x))
        return None


def set_threads(n: int) -> int:
    """Use at most `n` of numba's threads for the parallel kernels called from this thread; returns how many."""
    if not _compiled() or _library is not None:
        return 1
    numba = _load_numba()
    n = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


def backend() -> str:
    """Name of the kernel backend in use, for reports and benchmarks."""
    if not _compiled():
        return "python"
    if _library is not None:
        return _library_name
    return f"numba {_load_numba().__version__}"


def slow_path_notice() -> str | None:
    """What a command that runs kernels says once when they run as plain Python (None when compiled)."""
    if _compiled():
        return None
    if DISABLED_BY_ENV:
        why = "SLUNGLOAD_JIT=0 is set"
    elif importlib.util.find_spec("numba") is None:
        why = "numba is not installed (pip install 'slungload[fast]')"
    else:
        why = "numba is installed but does not import (python -c 'import numba' says why)"
    return f"note: {why}: the numeric kernels run as plain Python, about 100x slower, with the same results"
