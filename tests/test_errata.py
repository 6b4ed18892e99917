"""Evidence for the errata of the paper (docs/model.md): each paper-literal formula is checked and fails.

Each test transcribes an equation as printed, shows that it contradicts the
symbolic derivation or the paper's own statements, and that the corrected
form in `slungload.model` / `slungload.flatness` does not.
"""

import math

import numpy as np
import pytest
import sympy as sp

from slungload import model
from slungload import flatness
from slungload.params import TABLE_I
from tests.symbolic import equations_of_motion

P = TABLE_I
M, mc, l, g, I = P.M, P.m_c, P.l, P.g, P.I_theta
p = P.as_array()
rng = np.random.default_rng(7)


def symbolic_acc(s, u1, tau=0.0):
    return np.array(equations_of_motion()(s, u1, tau, 0, 0, 0, M, mc, l, g, I))


def random_state():
    s = rng.uniform(-0.5, 0.5, 8)
    return s


def test_eq4_sign_of_payload_potential_turns_the_pendulum_upside_down():
    al = sp.symbols("alpha")
    U_true = -mc * g * l * sp.cos(al)  # from (3)
    minus_U_paper = -mc * g * l * sp.cos(al)  # the alpha part of -U as printed in (4)
    # (4) should contain -U; as printed it contains +U's alpha term, i.e. the potential -(+m g l cos a).
    U_paper = -minus_U_paper
    # Stiffness d2U/dalpha2 at alpha = 0: positive = stable hanging payload.
    assert float(sp.diff(U_true, al, 2).subs(al, 0)) > 0
    assert float(sp.diff(U_paper, al, 2).subs(al, 0)) < 0


def test_eq2_payload_rotational_inertia_contradicts_eq9():
    """(2) gives the point-mass payload a term I_theta alpha'^2 / 2; the model (6)-(9) it claims to yield has none."""
    s = np.array([0, 0, 2, 0, 0.1, 0, 0.2, 0.5])
    u1 = 7.0

    def eq9_residual(acc):
        xdd, zdd, aldd = acc[1], acc[3], acc[7]
        return (-mc * l * xdd * math.cos(s[6]) + mc * l * zdd * math.sin(s[6]) + mc * l**2 * aldd
                + mc * g * l * math.sin(s[6]))

    assert eq9_residual(symbolic_acc(s, u1)) == pytest.approx(0.0, abs=1e-12)
    with_term = np.array(equations_of_motion(payload_inertia=True)(s, u1, 0, 0, 0, 0, M, mc, l, g, I))
    assert abs(eq9_residual(with_term)) > 1e-3


def test_eq7_sign_of_gravity_makes_hover_impossible():
    u1 = (M + mc) * g  # the paper's own equilibrium thrust (Section II.A)
    # (7) at theta = alpha = 0, alpha' = 0: (M + m_c)(z'' - g) = u1  =>  z'' = 2 g.
    zdd_paper = u1 / (M + mc) + g
    assert zdd_paper == pytest.approx(2 * g)
    assert symbolic_acc(np.array([0, 0, 2, 0, 0, 0, 0, 0.0]), u1)[3] == pytest.approx(0.0, abs=1e-12)


def test_eq15_and_eq17_miss_a_factor_one_over_M():
    for _ in range(10):
        th, al = rng.uniform(-0.5, 0.5, 2)
        gx_paper = mc * (math.sin(th) - math.sin(al) * math.cos(al) * math.cos(th) - math.sin(th) * math.sin(al) ** 2
                         + M * math.sin(th) / mc) / (M + mc)
        gz_paper = mc * (math.cos(th) * math.sin(al) ** 2 - math.sin(al) * math.cos(al) * math.sin(th)
                         + M * math.cos(th) / mc) / (M + mc)
        assert model.g_x(th, al, p) == pytest.approx(gx_paper / M, rel=1e-12)
        assert model.g_z(th, al, p) == pytest.approx(gz_paper / M, rel=1e-12)
        s = np.array([0, 0, 0, 0, th, 0, al, 0.0])
        acc = symbolic_acc(s, 1.0)
        assert acc[1] == pytest.approx(model.g_x(th, al, p), rel=1e-10)
        assert acc[1] != pytest.approx(gx_paper, rel=0.1)


def test_eq14_and_eq16_carry_an_extra_factor_M_and_16_a_wrong_gravity_term():
    al, ald = 0.3, 2.0
    s = np.array([0, 0, 0, 0, 0, 0, al, ald])
    acc = symbolic_acc(s, 0.0)  # no thrust: only f_x, f_z remain
    fx_paper = -M * mc * l / (M + mc) * ald**2 * math.sin(al)
    fz_paper = -M * mc * l / (M + mc) * ald**2 * math.cos(al) - g / (M + mc)
    assert acc[1] == pytest.approx(model.f_x(al, ald, p), rel=1e-12)
    assert acc[3] == pytest.approx(model.f_z(al, ald, p), rel=1e-12)
    assert model.f_x(al, ald, p) == pytest.approx(fx_paper / M, rel=1e-12)
    # Gravity: -g, not -g / (M + m_c); with the paper's term hover needs u1 = g, not (M + m_c) g.
    assert acc[3] != pytest.approx(fz_paper, rel=0.1)
    hover_paper = (g / (M + mc)) / model.g_z(0.0, 0.0, p)
    assert hover_paper != pytest.approx(P.hover_thrust, rel=0.1)


def test_eq18_and_eq24_invert_the_inertia():
    s = np.zeros(8)
    tau = 0.01
    thdd = symbolic_acc(s, P.hover_thrust, tau)[5]
    assert thdd == pytest.approx(tau / I)  # (8): I_theta theta'' = tau
    assert thdd == pytest.approx(model.g_theta(p) * tau)
    assert -I * tau != pytest.approx(thdd, rel=0.5)  # (18): g_theta = -I_theta


def test_eq23_and_eq25_are_not_conformable():
    A_printed_columns = 9  # each row of (23) has nine entries; row 7 puts its 1 in column 9
    A, B = model.linearization(P)
    assert A.shape == (8, 8) and A_printed_columns != A.shape[1]
    assert A[6, 7] == 1.0  # alpha' = alphad: the 1 belongs in column 8
    C = model.controllability_matrix(A, B)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(C)  # (25) inverts an 8 x 16 matrix


def test_eq27_flat_output_scale_inverts_the_inertia():
    A, B = model.linearization(P)
    row = model.flat_output_rows(A, B)[1]
    gamma2_paper = M * l / (I * g**2 * (M + mc))
    gamma2_true = M * l * I / (g**2 * (M + mc))
    assert row[0] == pytest.approx(gamma2_true, rel=1e-10)
    assert row[0] != pytest.approx(gamma2_paper, rel=0.5)


def test_eq38_torque_gain_inverts_the_inertia():
    A, B = model.linearization(P)
    s = random_state()
    s[4], s[5] = s[6], s[7]  # theta = alpha: F^(4) = F^(5) = 0 isolates the torque gain
    tau = 1e-3
    F = flatness.flag(s, P)
    F6 = flatness.flag(A @ s + B @ np.array([0.0, tau]), P)[5]
    gain_paper = g**2 * I * (M + mc) / (M * l)
    gain_true = g**2 * (M + mc) / (M * l * I)
    a = g * (M + mc) / (M * l)
    assert F6 == pytest.approx(gain_true * tau - a * F[4], rel=1e-10)
    assert F6 != pytest.approx(gain_paper * tau - a * F[4], rel=0.1)


def test_parameterization_before_eq32_has_wrong_signs_and_orders():
    """The block before (32): x1 = F - (l/g) F'', x5 = Ml/(g^2(M+mc)) F^(5) + F^(4)/g, tau = ... as printed."""
    s = random_state()
    F = flatness.flag(s, P)
    F6 = 0.37
    x1_paper = F[0] - l / g * F[2]
    x5_paper = M * l / (g**2 * (M + mc)) * F[5] + F[4] / g
    tau_paper = M * l / (g**2 * I * (M + mc)) * F6 - F[4] / g
    s_back = flatness.state(F, s[2], s[3], P)
    np.testing.assert_allclose(s_back, s, atol=1e-12)  # the corrected map round-trips
    assert x1_paper != pytest.approx(s[0], abs=1e-3)
    assert x5_paper != pytest.approx(s[4], abs=1e-3)
    tau_true = flatness.torque_from_flag(F[4], F6, p)
    assert tau_true == pytest.approx(M * l * I / (g**2 * (M + mc)) * F6 + I / g * F[4], rel=1e-12)
    assert tau_paper != pytest.approx(tau_true, rel=0.1)


def test_the_term_minus_a_F4_is_known_from_the_state():
    """(48) puts -a F^(4) into the 'unknown' disturbance xi_x; it is a function of the measured state."""
    A, B = model.linearization(P)
    a = g * (M + mc) / (M * l)
    for _ in range(5):
        s = random_state()
        F6_no_torque = flatness.flag(A @ s, P)[5]
        assert F6_no_torque == pytest.approx(-a * P.K * (s[4] - s[6]), rel=1e-10)
