"""The corrected model: symbolic derivation, energy, equilibrium, swing period, linearization, flatness."""

import math

import numpy as np
import pytest

from slungload import model
from slungload import flatness
from slungload.params import TABLE_I, PhysicalParams
from slungload.plant import Plant, derivatives, mechanical_energy
from tests.symbolic import equations_of_motion

P = TABLE_I
K, K6, a = flatness.flat_gains(P.as_array())
rng = np.random.default_rng(12345)


def random_states(n):
    s = rng.uniform(-1, 1, size=(n, 8))
    s[:, 4] *= 0.6  # theta
    s[:, 6] *= 0.8  # alpha
    return s


@pytest.mark.parametrize("params", [TABLE_I, PhysicalParams(M=1.3, m_c=0.45, l=0.8, g=9.81, I_theta=0.02)])
def test_model_and_plant_agree_with_symbolic_euler_lagrange(params):
    ref = equations_of_motion()
    p = params.as_array()
    out = np.zeros(8)
    for s in random_states(25):
        u1, tau = rng.uniform(0, 15), rng.uniform(-0.5, 0.5)
        fx, fz, tq = rng.uniform(-1, 1, size=3)
        expected = np.array(ref(s, u1, tau, fx, fz, tq, *p))
        derivatives(s, u1, tau, fx, fz, tq, p, out)
        np.testing.assert_allclose(out, expected, rtol=1e-10, atol=1e-10)
        # The controller's affine model (10)-(13) has no disturbance inputs.
        np.testing.assert_allclose(model.state_derivative(s, u1, tau, params), ref(s, u1, tau, 0, 0, 0, *p),
                                   rtol=1e-10, atol=1e-10)


def test_energy_is_conserved_with_zero_input():
    s0 = np.array([0.0, 0.3, 5.0, -0.2, 0.1, 0.4, 0.5, -1.0])
    plant = Plant(P, rate_hz=2000, u1_max=20, tau_max=1, state=s0)
    e0 = mechanical_energy(plant.state, P)
    energies = []
    for _ in range(200):  # 2 s in 10 ms chunks
        plant.step(0.0, 0.0, duration=0.01)
        energies.append(mechanical_energy(plant.state, P))
    drift = np.max(np.abs(np.array(energies) - e0))
    assert drift < 1e-8 * max(1.0, abs(e0))
    # And the energy is not trivially constant: potential turns into kinetic.
    assert abs(plant.state[3]) > 10.0


def test_hover_is_an_equilibrium_at_total_weight():
    s = np.array([1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = np.zeros(8)
    derivatives(s, P.hover_thrust, 0.0, 0.0, 0.0, 0.0, P.as_array(), out)
    np.testing.assert_allclose(out, 0.0, atol=1e-14)
    # 1 % more thrust and it climbs.
    derivatives(s, 1.01 * P.hover_thrust, 0.0, 0.0, 0.0, 0.0, P.as_array(), out)
    assert out[3] == pytest.approx(0.01 * P.g, rel=1e-9)


def test_small_swing_period_matches_the_linear_one():
    s0 = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.005, 0.0])
    plant = Plant(P, rate_hz=10000, u1_max=20, tau_max=1, state=s0)
    alphas, times = [], []
    for k in range(30000):  # 3 s
        plant.step(P.hover_thrust, 0.0)
        alphas.append(plant.state[6])
        times.append(plant.t)
    al = np.array(alphas)
    t = np.array(times)
    up = np.where((al[:-1] < 0) & (al[1:] >= 0))[0]
    # Interpolated upward zero crossings.
    tc = t[up] - al[up] * (t[up + 1] - t[up]) / (al[up + 1] - al[up])
    period = np.mean(np.diff(tc))
    linear = 2 * math.pi / math.sqrt(a)  # from A[7, 6] = -g (M + m_c) / (M l)
    assert period == pytest.approx(linear, rel=2e-4)


def test_linearization_matches_numerical_jacobian():
    A, B = model.linearization(P)
    x0 = np.array([0.3, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u0 = np.array([P.hover_thrust, 0.0])
    h = 1e-6
    f = lambda x, u: model.state_derivative(x, u[0], u[1], P)
    J = np.column_stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h) for e in np.eye(8)])
    Ju = np.column_stack([(f(x0, u0 + h * e) - f(x0, u0 - h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(A, J, atol=1e-7)
    np.testing.assert_allclose(B, Ju, atol=1e-7)
    assert B[5, 1] == pytest.approx(1 / P.I_theta)  # not -I_theta as in the paper's (24)


def test_controllability_rank_and_kronecker_indices():
    A, B = model.linearization(P)
    C = model.controllability_matrix(A, B)
    assert C.shape == (8, 16)  # the paper's C: not square, so it has no inverse
    assert np.linalg.matrix_rank(C) == 8
    assert model.kronecker_indices(A, B) == (2, 6)


def test_flat_outputs_are_z_and_x_minus_l_alpha():
    A, B = model.linearization(P)
    rows = model.flat_output_rows(A, B)
    F1, F2 = rows
    np.testing.assert_allclose(F1, (P.M + P.m_c) * np.eye(8)[2], atol=1e-12)  # eq. (26)
    direction = np.zeros(8)
    direction[0], direction[6] = 1.0, -P.l
    np.testing.assert_allclose(F2, direction / K6, rtol=1e-10, atol=1e-14)  # eq. (27) with I_theta in the numerator


def test_flag_round_trips():
    for s in random_states(20):
        F = flatness.flag(s, P)
        np.testing.assert_allclose(flatness.state(F, s[2], s[3], P), s, atol=1e-12)
    for F in rng.normal(size=(20, 6)):
        s = flatness.state(F, 1.0, 0.5, P)
        np.testing.assert_allclose(flatness.flag(s, P), F, atol=1e-12)


def test_flag_is_a_chain_of_derivatives_under_the_linear_model():
    """d/dt of the flag is the flag shifted by one, and F^(6) = K6 tau - a F^(4) (corrected eq. (38))."""
    A, B = model.linearization(P)
    for s in random_states(10):
        u = rng.normal(size=2)
        F = flatness.flag(s, P)
        dF = flatness.flag(A @ s + B @ u, P)  # the flag map is linear, so this is d/dt F
        np.testing.assert_allclose(dF[:5], F[1:], atol=1e-10)
        assert dF[5] == pytest.approx(K6 * u[1] - a * F[4], rel=1e-10, abs=1e-10)
        # and the input map inverts it
        assert flatness.torque_from_flag(F[4], dF[5], P.as_array()) == pytest.approx(u[1], rel=1e-10, abs=1e-12)
