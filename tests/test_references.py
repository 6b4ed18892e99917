"""References carry exact derivatives: checked against finite differences, and rest-to-rest for transports."""

import numpy as np
import pytest

from slungload.references import F_ORDER, REF_F, REF_SIZE, REF_Z, Hold, Reference, Sinusoid, Transport


def finite_difference_check(sig, t, order, h=1e-3, rtol=1e-5):
    d = sig.derivatives(t, order + 1)
    for k in range(order):
        # Central difference of the k-th derivative against the (k+1)-th.
        num = (sig.derivatives(t + h, k)[k] - sig.derivatives(t - h, k)[k]) / (2 * h)
        scale = max(1.0, np.max(np.abs(d[k + 1])))
        np.testing.assert_allclose(num, d[k + 1], atol=rtol * scale, err_msg=f"derivative {k + 1}")


def test_sinusoid_derivatives():
    sig = Sinusoid(offset=2.0, amplitude=0.5, period=20.0, phase=0.3)
    t = np.linspace(0, 40, 401)
    finite_difference_check(sig, t, F_ORDER)
    assert sig.derivatives(5.0, 0)[0] == pytest.approx(2.0 + 0.5 * np.sin(2 * np.pi * 5 / 20 + 0.3))


def test_hold_is_constant():
    d = Hold(1.5).derivatives(np.array([0.0, 3.0]), 6)
    assert np.all(d[0] == 1.5) and np.all(d[1:] == 0.0)


def test_transport_derivatives_and_rest_to_rest():
    sig = Transport(start=0.0, end=3.0, t_start=2.0, duration=8.0)
    t = np.linspace(2.05, 9.95, 300)
    finite_difference_check(sig, t, F_ORDER, h=1e-3, rtol=1e-4)
    before, after = sig.derivatives(np.array([0.0, 2.0]), 6), sig.derivatives(np.array([10.0, 15.0]), 6)
    assert np.all(before[0] == 0.0) and np.allclose(after[0], 3.0, atol=1e-12)
    assert np.allclose(before[1:], 0.0) and np.allclose(after[1:], 0.0)
    # F^(6) is continuous at both ends: a 6th-order chain can follow it.
    eps = 1e-6
    edges = sig.derivatives(np.array([2.0 + eps, 10.0 - eps]), 6)
    assert np.all(np.abs(edges[6]) < 1e-4 * np.max(np.abs(sig.derivatives(t, 6)[6])))
    # Monotone rise from A to B.
    assert np.all(np.diff(sig.derivatives(t, 0)[0]) > 0)


def test_reference_sample_layout():
    ref = Reference(F=Sinusoid(0.0, 1.0, 20.0), z=Sinusoid(2.0, 0.5, 20.0))
    s = ref.sample(1.0)
    assert s.shape == (REF_SIZE,)
    assert s[REF_F] == pytest.approx(np.sin(2 * np.pi / 20))
    assert s[REF_Z] == pytest.approx(2.0 + 0.5 * np.sin(2 * np.pi / 20))
    assert s[REF_F + 6] == pytest.approx(-(2 * np.pi / 20) ** 6 * np.sin(2 * np.pi / 20))
    table = ref.table(np.array([0.0, 1.0]))
    np.testing.assert_allclose(table[1], s)
