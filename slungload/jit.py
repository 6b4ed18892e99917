"""Optional JIT for the numeric kernels (plant, controllers, simulator loop).

Kernels are written in the subset of Python that numba compiles: scalars,
`math`, and preallocated float64 arrays.  With numba installed they are
compiled (and cached on disk); without it, or with ``SLUNGLOAD_JIT=0`` in the
environment, the very same source runs as plain Python, so both paths give the
same results (tests compare them).
"""

from __future__ import annotations

import math
import os

ENABLED = False
DISABLED_BY_ENV = os.environ.get("SLUNGLOAD_JIT", "1") == "0"

if not DISABLED_BY_ENV:
    try:
        import numba as _numba

        ENABLED = True
    except ImportError:  # numba is an optional extra: pip install .[fast]
        _numba = None


def njit(fn=None, *, refcount: bool = True, parallel: bool = False, nogil: bool = False):
    """Compile `fn` with numba when it is available and enabled, else return it.

    ``@njit(parallel=True)`` runs the kernel's `prange` loops on numba's threads (`set_threads`);
    ``@njit(nogil=True)`` releases the interpreter's lock while the kernel runs (other Python threads go on).

    ``@njit(refcount=False)`` is for kernels that create no arrays: numba then counts no references to the
    arrays they take (its ``_nrt`` flag), which otherwise costs two atomic operations per array argument
    whenever such a kernel calls a helper that LLVM does not inline.
    """
    if fn is None:
        return lambda f: njit(f, refcount=refcount, parallel=parallel, nogil=nogil)
    if ENABLED:
        # fastmath stays off: IEEE semantics keep the JIT and Python paths equal.
        if not refcount:
            try:
                return _numba.njit(cache=True, fastmath=False, error_model="numpy", _nrt=False)(fn)
            except (KeyError, TypeError):  # a private flag: a numba without it compiles the same code counting
                pass
        return _numba.njit(cache=True, fastmath=False, error_model="numpy", parallel=parallel, nogil=nogil)(fn)
    return fn


def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x).  Compiled, it is one call of the C library's ``sincos``, which shares the argument
    reduction the two functions would each do; glibc's results are bit for bit those of ``sin`` and ``cos``
    (tests check it), so only the time changes (docs/performance.md, "sin and cos in one call")."""
    return math.sin(x), math.cos(x)


if ENABLED:
    import ctypes.util

    from llvmlite import binding as _llvm
    from llvmlite import ir as _ir
    from numba.core import cgutils as _cgutils
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic
    from numba.extending import overload as _overload

    # The JIT resolves ``sincos`` among the process's symbols; the interpreter has loaded libm, but load it by
    # name too in case an embedding did not.
    _LIBM = ctypes.util.find_library("m")
    if _LIBM:
        _llvm.load_library_permanently(_LIBM)

    @_intrinsic
    def _libm_sincos(typingctx, x):
        def codegen(context, builder, signature, args):
            double = _ir.DoubleType()
            fnty = _ir.FunctionType(_ir.VoidType(), [double, double.as_pointer(), double.as_pointer()])
            fn = _cgutils.get_or_insert_function(builder.module, fnty, "sincos")
            s = _cgutils.alloca_once(builder, double)
            c = _cgutils.alloca_once(builder, double)
            builder.call(fn, [args[0], s, c])
            return context.make_tuple(builder, signature.return_type, [builder.load(s), builder.load(c)])

        return _types.UniTuple(_types.float64, 2)(_types.float64), codegen

    @_overload(sincos, jit_options={"cache": True})
    def _sincos_compiled(x):
        if isinstance(x, _types.Float):
            return lambda x: _libm_sincos(float(x))
        return None


# A loop whose iterations a parallel kernel shares out among threads (a plain range without numba).
prange = _numba.prange if ENABLED else range


def set_threads(n: int) -> int:
    """Use at most `n` of numba's threads for the parallel kernels called from this thread; returns how many."""
    if not ENABLED:
        return 1
    n = max(1, min(int(n), _numba.config.NUMBA_NUM_THREADS))
    _numba.set_num_threads(n)
    return n


def backend() -> str:
    """Name of the kernel backend in use, for reports and benchmarks."""
    return f"numba {_numba.__version__}" if ENABLED else "python"


def slow_path_notice() -> str | None:
    """What a command that runs kernels says once when they run as plain Python (None when compiled)."""
    if ENABLED:
        return None
    why = "SLUNGLOAD_JIT=0 is set" if DISABLED_BY_ENV else "numba is not installed (pip install 'slungload[fast]')"
    return f"note: {why}: the numeric kernels run as plain Python, about 100x slower, with the same results"
