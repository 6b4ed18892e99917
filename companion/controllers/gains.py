"""Gains of sliding surfaces and linear chains: given directly, or by pole placement.

A surface of order n, ``e^(n) + c_0 e^(n-1) + ... + c_(n-1) e``, is Hurwitz when
all roots of ``s^n + c_0 s^(n-1) + ... + c_(n-1)`` lie in the open left half
plane; only then does sliding on it make the error decay.  Poles may be given
as numbers or as strings for complex pairs (``"-2+1j"``, with its conjugate).
"""

from __future__ import annotations

import numpy as np

from slungload.errors import ConfigError


def _as_complex(value, key: str) -> complex:
    if isinstance(value, bool):
        raise ConfigError(key, f"a pole must be a number or a complex string like '-2+1j', got {value!r}")
    try:
        return complex(value.replace(" ", "")) if isinstance(value, str) else complex(value)
    except (TypeError, ValueError):
        raise ConfigError(key, f"a pole must be a number or a complex string like '-2+1j', got {value!r}") from None


# Designs already made, by their poles (a study builds thousands of configs that differ elsewhere: np.poly and
# np.roots are deterministic, so a kept design is the same bits).  Only successful designs are kept.
_DESIGNS: dict = {}


def coefficients_from_poles(poles, key: str) -> np.ndarray:
    """c_0 .. c_(n-1) of prod (s - p_i); complex poles must come with their conjugates."""
    try:
        memo = (key, tuple((type(p), p) for p in poles))
        hit = _DESIGNS.get(memo)
    except TypeError:  # an unhashable pole: refused below
        memo = hit = None
    if hit is not None:
        return hit.copy()
    coeffs = _coefficients_from_poles(poles, key)
    if memo is not None and len(_DESIGNS) < 4096:
        _DESIGNS[memo] = coeffs.copy()
    return coeffs


def _coefficients_from_poles(poles, key: str) -> np.ndarray:
    roots = np.array([_as_complex(p, key) for p in poles])
    if roots.size == 0:
        raise ConfigError(key, "needs at least one pole")
    coeffs = np.poly(roots)
    if np.max(np.abs(coeffs.imag)) > 1e-9 * max(1.0, np.max(np.abs(coeffs.real))):
        raise ConfigError(key, "complex poles must come in conjugate pairs")
    coeffs = coeffs.real[1:]
    check_hurwitz(coeffs, key)
    return coeffs


def check_hurwitz(coeffs, key: str) -> None:
    """Refuse a polynomial s^n + c_0 s^(n-1) + ... that is not Hurwitz."""
    c = np.asarray(coeffs, dtype=float)
    if not np.all(np.isfinite(c)):
        raise ConfigError(key, "gains must be finite")
    roots = np.roots(np.concatenate(([1.0], c)))
    worst = roots.real.max() if roots.size else -1.0
    if worst >= 0.0 or np.any(c <= 0.0):
        raise ConfigError(
            key,
            f"gains {list(map(float, c))} are not Hurwitz (root with real part {worst:.4g}); "
            "every root of s^n + c0 s^(n-1) + ... must have a negative real part",
        )


def surface_coefficients(section: dict, gains_key: str, poles_key: str, order: int, prefix: str) -> np.ndarray:
    """Resolve the coefficients of an order-`order` surface from `gains_key` or `poles_key` in `section`."""
    has_gains = gains_key in section
    has_poles = poles_key in section
    if has_gains == has_poles:
        raise ConfigError(f"{prefix}.{gains_key}", f"give exactly one of '{gains_key}' or '{poles_key}'")
    key = f"{prefix}.{gains_key if has_gains else poles_key}"
    values = section[gains_key if has_gains else poles_key]
    if not isinstance(values, list):
        raise ConfigError(key, f"expected a list of {order} values")
    if len(values) != order:
        raise ConfigError(key, f"expected {order} values for this surface, got {len(values)}")
    if has_poles:
        return coefficients_from_poles(values, key)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(key, f"gains must be numbers, got {v!r}")
    coeffs = np.array(values, dtype=float)
    check_hurwitz(coeffs, key)
    return coeffs
