"""CSV rows of float64 numbers as ``%.10g``, byte for byte what Python's ``"%.10g" % x`` (and numpy's savetxt) write.

`format_rows(a)` (and `write_rows(fh, a)`) formats a 2D array in one compiled pass, 2-5x faster than Python's `%`
on this machine (the 100 s paper log, 100 000 rows x 21 columns: about 0.14 s against 0.6 s of savetxt), which
was 40 % of `companion simulate`'s time.  Without numba it is Python's `%` itself.

How a number is formatted exactly: the value v (a double, exact) times 10^s, with s chosen so the product has
10 digits before the point, is computed in double-double arithmetic (Dekker's exact product, 10^s as the
sum of two doubles, relative error about 1e-31), so its integer part and its fraction are known to better
than 1e-20; the 10 digits are the integer part rounded by the fraction.  Where the fraction is within 1e-9
of one half (a tie, or too close to tell) or v is outside [1e-200, 1e200] (not zero), the row is flagged and
formatted with Python's `%` instead: that is what keeps every byte equal, whatever the values.  Then the
``%g`` rules: fixed notation for decimal exponents -4..9, else d.ddde+XX; trailing zeros and a trailing point
removed; ``nan``, ``inf``, ``-inf``, ``-0``.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from slungload.jit import ENABLED, njit

SPEC = "%.10g"
DIGITS = 10
POW_MIN, POW_MAX = -220, 220  # the exponents s of 10^s in the table (|v| in [1e-200, 1e200] needs -191..209)
MAX_FIELD = 18  # "-1.234567891e-100" and its comma
TIE_MARGIN = 1e-9  # fractions this close to one half are left to Python (the arithmetic is good to ~1e-20)


def _powers() -> np.ndarray:
    """10^s for s in POW_MIN..POW_MAX as (hi, lo) double pairs: hi the nearest double, lo the nearest to the rest."""
    table = np.empty((POW_MAX - POW_MIN + 1, 2))
    for i, s in enumerate(range(POW_MIN, POW_MAX + 1)):
        exact = Fraction(10) ** s
        hi = float(exact)
        table[i, 0] = hi
        table[i, 1] = float(exact - Fraction(hi))
    return table


POWERS = _powers()


@njit(refcount=False)
def _two_prod(a, b):
    """a*b = p + e exactly (Dekker: no fused multiply-add needed)."""
    p = a * b
    c = 134217729.0 * a  # 2^27 + 1
    a_hi = c - (c - a)
    a_lo = a - a_hi
    c = 134217729.0 * b
    b_hi = c - (c - b)
    b_lo = b - b_hi
    e = ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo
    return p, e


@njit(refcount=False)
def _scaled(v, s, powers):
    """v * 10^s as (integer part, fraction): fraction in [0, 1) to about 1e-20."""
    hi = powers[s - POW_MIN, 0]
    lo = powers[s - POW_MIN, 1]
    p, e = _two_prod(v, hi)
    e += v * lo
    whole = np.floor(p)
    frac = (p - whole) + e  # p - whole is exact
    while frac < 0.0:
        whole -= 1.0
        frac += 1.0
    while frac >= 1.0:
        whole += 1.0
        frac -= 1.0
    return whole, frac


@njit(refcount=False)
def _put3(buf, at, c0, c1, c2):
    buf[at] = c0
    buf[at + 1] = c1
    buf[at + 2] = c2
    return at + 3


@njit(refcount=False)
def _field(buf, at, x, powers, digits):
    """Write x as %.10g at buf[at:]; return the end, or -1 when Python must format it (see the docstring)."""
    if x != x:
        return _put3(buf, at, 110, 97, 110)  # nan
    if x == np.inf:
        return _put3(buf, at, 105, 110, 102)  # inf
    if x == -np.inf:
        buf[at] = 45
        return _put3(buf, at + 1, 105, 110, 102)
    if x == 0.0:
        if np.signbit(x):
            buf[at] = 45  # '-'
            at += 1
        buf[at] = 48
        return at + 1
    v = x
    if v < 0.0:
        buf[at] = 45
        at += 1
        v = -v
    if v < 1e-200 or v > 1e200:
        return -1
    e10 = int(np.floor(np.log10(v)))
    whole, frac = _scaled(v, DIGITS - 1 - e10, powers)
    if whole >= 1e10:  # log10 was one low
        e10 += 1
        whole, frac = _scaled(v, DIGITS - 1 - e10, powers)
    elif whole < 1e9:  # one high
        e10 -= 1
        whole, frac = _scaled(v, DIGITS - 1 - e10, powers)
    if abs(frac - 0.5) < TIE_MARGIN:
        return -1
    n = np.int64(whole)
    if frac > 0.5:
        n += 1
        if n == 10000000000:  # 9.9999999995 -> 10.00000000: one more decimal exponent
            n = 1000000000
            e10 += 1
    u = np.uint64(n)  # unsigned: a division by 10 without Python's sign rules
    ten = np.uint64(10)
    for i in range(DIGITS - 1, -1, -1):  # the 10 digits, most significant first
        q = u // ten
        digits[i] = np.uint8(48 + (u - q * ten))
        u = q
    last = DIGITS - 1
    while last > 0 and digits[last] == 48:  # %g drops trailing zeros
        last -= 1
    if -4 <= e10 < DIGITS:
        if e10 < 0:
            buf[at] = 48
            buf[at + 1] = 46  # '.'
            at += 2
            for _ in range(-e10 - 1):
                buf[at] = 48
                at += 1
            for i in range(last + 1):
                buf[at] = digits[i]
                at += 1
        else:
            for i in range(max(last, e10) + 1):
                if i == e10 + 1:
                    buf[at] = 46
                    at += 1
                buf[at] = digits[i]
                at += 1
        return at
    buf[at] = digits[0]
    at += 1
    if last > 0:
        buf[at] = 46
        at += 1
        for i in range(1, last + 1):
            buf[at] = digits[i]
            at += 1
    buf[at] = 101  # 'e'
    buf[at + 1] = 45 if e10 < 0 else 43
    at += 2
    m = -e10 if e10 < 0 else e10
    if m >= 100:
        buf[at] = 48 + m // 100
        at += 1
    buf[at] = 48 + (m // 10) % 10
    buf[at + 1] = 48 + m % 10
    return at + 2


@njit(refcount=False)
def _format_rows(a, powers, buf, row_end, flagged, digits):
    """Rows of `a` into `buf`, one after another; row_end[i] the end of row i; flagged[i] where Python must;
    `digits` is scratch."""
    at = 0
    for i in range(a.shape[0]):
        start = at
        for j in range(a.shape[1]):
            if j:
                buf[at] = 44  # ','
                at += 1
            end = _field(buf, at, a[i, j], powers, digits)
            if end < 0:
                flagged[i] = True
                break
            at = end
        if flagged[i]:
            at = start
        else:
            buf[at] = 10
            at += 1
        row_end[i] = at
    return at


def format_rows(a: np.ndarray) -> bytes:
    """The rows of a 2D array (a 1D one: a column) as CSV, each number as ``%.10g``, each row ending in a newline."""
    return b"".join(_pieces(a))


def write_rows(fh, a: np.ndarray) -> None:
    """`format_rows(a)` written to the binary file `fh`, without copying the formatted text once more."""
    for piece in _pieces(a):
        fh.write(piece)


def _pieces(a: np.ndarray) -> list:
    """The formatted text as consecutive bytes-like pieces: the compiled pass's buffer, cut where a row was
    left to Python's `%` (see the module docstring)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim == 1:  # as savetxt: one number a row
        a = a.reshape(-1, 1)
    rows, cols = a.shape
    line = ",".join([SPEC] * cols) + "\n"
    if not ENABLED or rows == 0:
        return [((line * rows) % tuple(a.ravel().tolist())).encode()]
    buf = np.empty(rows * cols * MAX_FIELD + rows, dtype=np.uint8)
    row_end = np.empty(rows, dtype=np.int64)
    flagged = np.zeros(rows, dtype=np.bool_)
    end = _format_rows(a, POWERS, buf, row_end, flagged, np.empty(DIGITS, dtype=np.uint8))
    text = memoryview(buf)
    parts, at = [], 0
    for i in np.flatnonzero(flagged):  # ties and extreme magnitudes: Python's own formatting, in place
        parts.append(text[at:row_end[i]])
        parts.append((line % tuple(a[i].tolist())).encode())
        at = row_end[i]
    parts.append(text[at:end])
    return parts
