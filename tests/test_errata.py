"""The paper's errata (docs/model.md, "Errata"), each pinned on the product's code.

Each test names the erratum it pins.  It checks the product's code
(`slungload.model`, `slungload.plant`, `slungload.flatness`) against an
independent reference, the sympy Euler-Lagrange derivation of tests/symbolic.py
or a linear-algebra derivation from its exact linearization, and shows that
the paper's equation as printed contradicts that reference.  So each test
fails if the product's code regressed to the printed form.
"""

import math

import numpy as np
import pytest
from numpy.linalg import matrix_power

from slungload import flatness, model
from slungload.params import TABLE_I
from slungload.plant import derivatives
from tests import symbolic

P = TABLE_I
M, mc, l, g, I = P.M, P.m_c, P.l, P.g, P.I_theta
p = P.as_array()
HOVER = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
rng = np.random.default_rng(7)


def truth(s, u1, tau=0.0, **printed):
    """State derivative of the symbolic derivation (with `printed`, of a Lagrangian as the paper prints it)."""
    return np.array(symbolic.equations_of_motion(**printed)(s, u1, tau, 0.0, 0.0, 0.0, M, mc, l, g, I), dtype=float)


def product(s, u1, tau=0.0):
    """The product's state derivatives: the controller's affine model and the world's plant."""
    plant = np.zeros(8)
    derivatives(np.asarray(s, dtype=float), u1, tau, 0.0, 0.0, 0.0, p, plant)
    return {"model": model.state_derivative(s, u1, tau, P), "plant": plant}


def random_state():
    return rng.uniform(-0.5, 0.5, 8)


def flat_chain():
    """Rows c A^k (k = 0..6) of F = x - l alpha along the derivation's linearization, and its torque column."""
    A, B = symbolic.linearization(M, mc, l, g, I)
    c = np.zeros(8)
    c[0], c[6] = 1.0, -l
    return np.array([c @ matrix_power(A, k) for k in range(7)]), c @ matrix_power(A, 5) @ B[:, 1]


def test_eq2_payload_rotational_inertia_contradicts_eq9():
    """Erratum 1: (2) gives the point-mass payload a kinetic term I_theta alphad^2 / 2; the paper's own (9),
    which (2) is said to yield, has no I_theta alphadd.  The product satisfies (9); the printed (2) does not."""
    def eq9_residual(s, d):
        al = s[6]
        return -mc * l * d[1] * math.cos(al) + mc * l * d[3] * math.sin(al) + mc * l**2 * d[7] + mc * g * l * math.sin(al)

    for _ in range(5):
        s, u1, tau = random_state(), rng.uniform(2.0, 12.0), rng.uniform(-0.1, 0.1)
        for name, d in product(s, u1, tau).items():
            np.testing.assert_allclose(d, truth(s, u1, tau), rtol=1e-10, atol=1e-10, err_msg=name)
            assert eq9_residual(s, d) == pytest.approx(0.0, abs=1e-12), name
        assert abs(eq9_residual(s, truth(s, u1, tau, payload_inertia=True))) > 1e-3


def test_eq4_sign_of_payload_potential_turns_the_pendulum_upside_down():
    """Erratum 2: with the payload potential as printed in (4) the hanging payload has negative stiffness (it
    would balance above the vehicle); the product's model, plant and linearization have the derivation's."""
    def stiffness(f, h=1e-6):  # d alphadd / d alpha at hover thrust, theta held at 0
        s_plus, s_minus = HOVER.copy(), HOVER.copy()
        s_plus[6], s_minus[6] = h, -h
        return (f(s_plus)[7] - f(s_minus)[7]) / (2 * h)

    true = stiffness(lambda s: truth(s, P.hover_thrust))
    printed = stiffness(lambda s: truth(s, P.hover_thrust, payload_potential=-1))
    assert true < 0 < printed
    assert printed == pytest.approx(-true, rel=1e-6)
    for name in ("model", "plant"):
        assert stiffness(lambda s: product(s, P.hover_thrust)[name]) == pytest.approx(true, rel=1e-6), name
    assert model.linearization(P)[0][7, 6] == pytest.approx(true, rel=1e-6)


def test_eq7_sign_of_gravity_makes_hover_impossible():
    """Erratum 4: (7) as printed, (M + m_c)(zdd - g) + ... = u1 cos(theta), gives zdd = 2 g at the paper's own
    hover thrust (M + m_c) g; the derivation, and the product's model and plant, hover there."""
    u1 = (M + mc) * g
    # At theta = alpha = 0 and alphad = 0 the printed (7) reads (M + m_c)(zdd - g) = u1.
    zdd_printed = u1 / (M + mc) + g
    assert zdd_printed == pytest.approx(2 * g)
    assert truth(HOVER, u1)[3] == pytest.approx(0.0, abs=1e-12)
    for name, d in product(HOVER, u1).items():
        assert d[3] == pytest.approx(0.0, abs=1e-12), name
    for _ in range(5):  # and away from hover the product's zdd is the derivation's
        s, u1 = random_state(), rng.uniform(2.0, 12.0)
        for name, d in product(s, u1).items():
            assert d[3] == pytest.approx(truth(s, u1)[3], rel=1e-10, abs=1e-10), name


def test_eq15_and_eq17_miss_a_factor_one_over_M():
    """Errata 7 and 9: g_x (15) and g_z (17) as printed lack the factor 1 / M."""
    for _ in range(10):
        th, al = rng.uniform(-0.5, 0.5, 2)
        s = np.array([0, 0, 0, 0, th, 0, al, 0.0])
        gx_true, gz_true = (truth(s, 1.0) - truth(s, 0.0))[[1, 3]]  # the coefficient of u1
        assert model.g_x(th, al, p) == pytest.approx(gx_true, rel=1e-10, abs=1e-12)
        assert model.g_z(th, al, p) == pytest.approx(gz_true, rel=1e-10, abs=1e-12)
        gx_paper = mc * (math.sin(th) - math.sin(al) * math.cos(al) * math.cos(th) - math.sin(th) * math.sin(al) ** 2
                         + M * math.sin(th) / mc) / (M + mc)
        gz_paper = mc * (math.cos(th) * math.sin(al) ** 2 - math.sin(al) * math.cos(al) * math.sin(th)
                         + M * math.cos(th) / mc) / (M + mc)
        assert gx_paper == pytest.approx(M * gx_true, rel=1e-10, abs=1e-12)  # exactly the missing 1 / M
        assert gz_paper == pytest.approx(M * gz_true, rel=1e-10, abs=1e-12)
        assert gz_paper != pytest.approx(gz_true, rel=0.1)


def test_eq14_and_eq16_carry_an_extra_factor_M_and_16_a_wrong_gravity_term():
    """Errata 6 and 8: f_x (14) and f_z (16) as printed carry a factor M, and (16) has gravity -g / (M + m_c)."""
    for al, ald in ((0.3, 2.0), (-0.5, 1.2), (0.0, 0.0)):
        s = np.array([0, 0, 0, 0, 0, 0, al, ald])
        d = truth(s, 0.0)  # no thrust: only f_x, f_z remain
        assert model.f_x(al, ald, p) == pytest.approx(d[1], rel=1e-12, abs=1e-15)
        assert model.f_z(al, ald, p) == pytest.approx(d[3], rel=1e-12)
        fx_paper = -M * mc * l / (M + mc) * ald**2 * math.sin(al)
        fz_paper = -M * mc * l / (M + mc) * ald**2 * math.cos(al) - g / (M + mc)
        assert fx_paper == pytest.approx(M * d[1], rel=1e-12, abs=1e-15)
        assert fz_paper != pytest.approx(d[3], rel=0.1)  # at rest: -g / (M + m_c) = -14 m/s^2 instead of -g


def test_eq18_and_eq24_invert_the_inertia():
    """Errata 10 and 12: g_theta = -I_theta in (18) and B[6, 2] = -I_theta in (24); (8) gives 1 / I_theta."""
    s, u1, tau = random_state(), 5.0, 0.01
    thdd = truth(s, u1, tau)[5] - truth(s, u1)[5]
    assert thdd == pytest.approx(tau / I, rel=1e-12)
    assert model.g_theta(p) * tau == pytest.approx(thdd, rel=1e-12)
    with_tau, without = product(s, u1, tau), product(s, u1)
    for name in with_tau:
        assert with_tau[name][5] - without[name][5] == pytest.approx(thdd, rel=1e-12), name
    assert -I * tau != pytest.approx(thdd, rel=0.5)
    B_true = symbolic.linearization(M, mc, l, g, I)[1]
    assert model.linearization(P)[1][5, 1] == pytest.approx(B_true[5, 1], rel=1e-12)
    assert -I != pytest.approx(B_true[5, 1], rel=0.5)


def test_eq23_and_eq25_are_not_conformable():
    """Errata 11 and 13: A (23) is printed with 9 columns, and (25) inverts the 8 x 16 controllability matrix."""
    A_true, B_true = symbolic.linearization(M, mc, l, g, I)
    A, B = model.linearization(P)
    np.testing.assert_allclose(A, A_true, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, B_true, rtol=1e-12, atol=1e-12)
    A_printed_columns = 9  # each row of (23) has nine entries; row 7 puts its 1 in column 9
    assert A.shape == (8, 8) and A_printed_columns != A.shape[1]
    assert A[6, 7] == 1.0  # alpha' = alphad: the 1 belongs in column 8
    C = model.controllability_matrix(A, B)
    assert C.shape == (8, 16)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(C)


def test_eq27_flat_output_scale_inverts_the_inertia():
    """Erratum 14: gamma_2 of (27) is printed M l / (I_theta g^2 (M + m_c)); it is M l I_theta / (g^2 (M + m_c))."""
    A, B = symbolic.linearization(M, mc, l, g, I)
    # The flat output of the torque chain is the row r with r b1 = r A b1 = 0, r A^k b2 = 0 for k < 5 and
    # r A^5 b2 = 1: the last row of the inverse of [b1, A b1, b2, A b2, ..., A^5 b2] (Kronecker indices 2, 6).
    Cbar = np.column_stack([B[:, 0], A @ B[:, 0]] + [matrix_power(A, k) @ B[:, 1] for k in range(6)])
    r = np.linalg.inv(Cbar)[-1]
    np.testing.assert_allclose(model.flat_output_rows(*model.linearization(P))[1], r, rtol=1e-9, atol=1e-15)
    gamma2_paper = M * l / (I * g**2 * (M + mc))
    assert r[0] == pytest.approx(1.0 / flatness.flat_gains(p)[1], rel=1e-10)
    assert r[0] != pytest.approx(gamma2_paper, rel=0.5)


def test_eq38_torque_gain_inverts_the_inertia():
    """Erratum 19: the torque gain of F^(6) in (38) and of u2 in (48) is printed g^2 I_theta (M + m_c) / (M l);
    along the linearization it is K6 = g^2 (M + m_c) / (M l I_theta), 100 times larger for Table I."""
    rows, K6_true = flat_chain()
    K_true = rows[4][4]  # F^(4) = K (theta - alpha)
    a_true = -rows[6][4] / rows[4][4]  # F^(6) = K6 tau - a F^(4)
    np.testing.assert_allclose(rows[6], -a_true * rows[4], rtol=1e-10, atol=1e-9)
    assert flatness.flat_gains(p) == pytest.approx((K_true, K6_true, a_true), rel=1e-10)
    gain_paper = g**2 * I * (M + mc) / (M * l)
    assert gain_paper != pytest.approx(K6_true, rel=0.5)


def test_parameterization_before_eq32_has_wrong_signs_and_orders():
    """Errata 15, 17 and 18: the state parameterization before (32) as printed, x1 = F - (l/g) F'',
    x5 = Ml/(g^2 (M + m_c)) F^(5) + F^(4)/g, tau = Ml/(g^2 I_theta (M + m_c)) F^(6) - F^(4)/g, is not the
    inverse of the flag map; the product's `flatness.state` and `torque_from_flag` are."""
    rows, K6_true = flat_chain()
    s = np.array([0.2, -0.1, 2.0, 0.3, 0.15, -0.2, 0.1, 0.4])
    F = rows[:6] @ s  # (F, ..., F^(5)) along the linearization
    np.testing.assert_allclose(flatness.flag(s, P), F, rtol=1e-10, atol=1e-12)  # (32)-(37)
    np.testing.assert_allclose(flatness.state(F, s[2], s[3], P), s, rtol=1e-10, atol=1e-12)
    tau = 0.003
    F6 = rows[6] @ s + K6_true * tau
    assert flatness.torque_from_flag(F[4], F6, p) == pytest.approx(tau, rel=1e-9)
    x1_paper = F[0] - l / g * F[2]  # erratum 15 (and the same sign in x1')
    x5_paper = M * l / (g**2 * (M + mc)) * F[5] + F[4] / g  # erratum 17
    tau_paper = M * l / (g**2 * I * (M + mc)) * F6 - F[4] / g  # erratum 18
    assert x1_paper != pytest.approx(s[0], abs=1e-3)
    assert x5_paper != pytest.approx(s[4], abs=1e-3)
    assert tau_paper != pytest.approx(tau, rel=0.1)


def test_the_term_minus_a_F4_is_known_from_the_state():
    """Erratum 20: (48) puts -a F^(4) into the 'unknown' disturbance xi_x; it is F^(6) without torque, and the
    product computes it from the measured state alone."""
    rows, _ = flat_chain()
    a = flatness.flat_gains(p)[2]
    for _ in range(5):
        s = random_state()
        assert rows[6] @ s == pytest.approx(-a * flatness.flag(s, P)[4], rel=1e-9)
