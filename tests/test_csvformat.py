"""The compiled %.10g CSV formatter (slungload.io.csvformat): byte for byte what Python's `%` and numpy's savetxt
write, on random bit patterns, decimal ties, every special value, and a whole offline log."""

import io

import numpy as np

from companion import config
from companion.runlog import write_log
from companion.studies import simulate
from slungload.io import csvformat
from slungload.io.csvformat import format_rows


def python_rows(a: np.ndarray) -> bytes:
    a = a.reshape(-1, 1) if a.ndim == 1 else a
    line = ",".join(["%.10g"] * a.shape[1]) + "\n"
    return "".join(line % tuple(row) for row in a.tolist()).encode()


def savetxt_bytes(a: np.ndarray) -> bytes:
    buf = io.StringIO()
    np.savetxt(buf, a, delimiter=",", fmt="%.10g")
    return buf.getvalue().encode()


SPECIAL = [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, 1e-200, 1e200, 5e-324, 2.2e-308, 1.7976931348623157e308,
           9.9999999995, 9.99999999949, 99999999995.0, 0.5, 1.5, 2.5, 0.125, 1e-5, 5e-5, 1e-4, 0.0001234, 1e9, 1e10,
           123456789012.0, 1e16, -1234.5678901234, 0.1, 0.2, 0.3, 1 / 3, 2 ** -20, 2 ** 60, -2 ** -1074]


def test_special_values_and_roundings_match_python():
    a = np.array(SPECIAL)
    assert format_rows(a) == python_rows(a)
    assert format_rows(a.reshape(2, -1)) == python_rows(a.reshape(2, -1))


def test_random_bit_patterns_match_python():
    rng = np.random.default_rng(13)
    bits = rng.integers(0, 2 ** 64, size=300_000, dtype=np.uint64).view(np.float64)
    a = bits.reshape(-1, 6)
    assert format_rows(a) == python_rows(a)


def test_decimal_ties_and_near_ties_match_python():
    """Numbers with 11 and 12 significant digits ending in 5 (the rounding of the 10th digit is at stake)."""
    rng = np.random.default_rng(7)
    mant = rng.integers(10 ** 10, 10 ** 11, size=50_000) // 10 * 10 + 5
    exps = rng.integers(-25, 25, size=mant.size)
    a = np.array([float(f"{m}e{e}") for m, e in zip(mant.tolist(), exps.tolist())])
    a = np.concatenate([a, np.nextafter(a, np.inf), np.nextafter(a, -np.inf), -a])
    assert format_rows(a.reshape(-1, 4)) == python_rows(a.reshape(-1, 4))


def test_rows_python_must_format_are_spliced_in_place():
    """A tie-free row, a row with an extreme magnitude (left to Python), then another ordinary row."""
    a = np.array([[1.0, 2.0], [1e250, 3.0], [4.0, -5e-300], [6.0, 7.0]])
    assert format_rows(a) == python_rows(a)


def test_empty_and_one_column():
    assert format_rows(np.zeros((0, 3))) == b""
    assert format_rows(np.arange(5.0)) == savetxt_bytes(np.arange(5.0))


def test_the_offline_log_is_what_savetxt_wrote(tmp_path):
    scn = config.load("paper")
    result = simulate.run(scn, duration=5.0)
    write_log(tmp_path / "log.csv", result.log)
    header, body = (tmp_path / "log.csv").read_bytes().split(b"\n", 1)
    assert header.decode().split(",")[0] == "t"
    assert body == savetxt_bytes(result.log)


def test_the_python_fallback_is_the_same(monkeypatch):
    a = np.array(SPECIAL[:12]).reshape(3, 4)
    compiled = format_rows(a)
    monkeypatch.setattr(csvformat, "ENABLED", False)
    assert format_rows(a) == compiled
