"""The 3D world's plant: the planar plant is its x-z restriction, a plain reference, conservation, the cable."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from slungload import frames, plant, plant3d
from slungload.params import TABLE_I, PhysicalParams, PhysicalParams3D

P = TABLE_I
# Distinct roll, pitch and yaw inertias, so the gyroscopic terms are not zero.
P3 = PhysicalParams3D.from_planar(P, J=(0.07, 0.1, 0.16))
OTHER = PhysicalParams(M=1.3, m_c=0.45, l=0.8, g=9.81, I_theta=0.03)
E3 = np.array([0.0, 0.0, 1.0])


def random_planar(rng):
    s = rng.uniform(-1.0, 1.0, 8) * [5, 2, 5, 2, 1.2, 3, 1.2, 3]
    u1, tau, fx, fz, tq = rng.uniform(0.0, 15.0), *rng.uniform(-1.0, 1.0, 4)
    return s, (u1, tau, fx, fz, tq)


def planar_inputs3d(u1, tau, fx, fz, tq):
    thrust, tau3, f_ext = frames.inputs3d_from_planar(u1, tau, fx, fz, tq)
    return plant3d.inputs(thrust, tau3, f_ext)


def random_state3d(rng):
    s = np.zeros(plant3d.N_STATE)
    s[0:6] = rng.uniform(-3.0, 3.0, 6)
    s[6:10] = rng.normal(size=4)
    s[10:13] = rng.uniform(-3.0, 3.0, 3)
    c = rng.normal(size=3)
    c[2] = abs(c[2])
    s[13:16] = c
    s[16:19] = rng.uniform(-3.0, 3.0, 3)
    plant3d.renormalize(s)
    return s


def random_inputs3d(rng):
    return plant3d.inputs(rng.uniform(0.0, 20.0), rng.uniform(-0.5, 0.5, 3), rng.uniform(-2, 2, 3),
                          rng.uniform(-1, 1, 3), rng.uniform(-8, 8, 3))


# ------------------------------------------------------------------------------------- a plain reference

def reference_derivatives(s, u, p: PhysicalParams3D):
    """Newton on each body with an unknown cable force T c, solved as one linear system with the constraint.

    Unknowns (v', c'', T): M v' - T c = F + M g e3;  m_c v' + m_c l c'' + T c = m_c g e3 + F_L;
    c . c'' = -|c'|^2 (the second derivative of |c| = 1).  Written from the physics, not from the kernel.
    """
    v, q, w, c, cd = s[3:6], s[6:10], s[10:13], s[13:16], s[16:19]
    R = frames.dcm_from_quaternion(q)
    thrust, tau = u[0], u[1:4]
    F = -thrust * R @ E3 + u[4:7]
    v_rel = v + p.l * cd - u[10:13]
    F_L = u[7:10] - p.cd_L * np.linalg.norm(v_rel) * v_rel
    A = np.zeros((7, 7))
    b = np.zeros(7)
    A[0:3, 0:3] = p.M * np.eye(3)
    A[0:3, 6] = -c
    b[0:3] = F + p.M * p.g * E3
    A[3:6, 0:3] = p.m_c * np.eye(3)
    A[3:6, 3:6] = p.m_c * p.l * np.eye(3)
    A[3:6, 6] = c
    b[3:6] = p.m_c * p.g * E3 + F_L
    A[6, 3:6] = c
    b[6] = -cd @ cd
    x = np.linalg.solve(A, b)
    J = np.diag(p.J)
    wd = np.linalg.solve(J, tau - np.cross(w, J @ w))
    qd = 0.5 * frames.quaternion_multiply(q, np.concatenate(([0.0], w)))
    return np.concatenate((v, x[0:3], qd, wd, cd, x[3:6])), x[6]


def reference_readings(s, u, p: PhysicalParams3D):
    """(specific force FRD, force on the payload NED): R^T (v' - g e3), and f_L with the drag."""
    ds, _ = reference_derivatives(s, u, p)
    v_rel = s[3:6] + p.l * s[16:19] - u[10:13]
    return (frames.dcm_from_quaternion(s[6:10]).T @ (ds[3:6] - p.g * E3),
            u[7:10] - p.cd_L * np.linalg.norm(v_rel) * v_rel)


def kernel3(fn, s, u, p):
    out = np.zeros(3)
    fn(np.asarray(s, dtype=np.float64), u, p.as_array(), out)
    return out


def derivatives3d(s, u, p):
    out = np.zeros(plant3d.N_STATE)
    plant3d.derivatives(np.asarray(s, dtype=np.float64), u, p.as_array(), out)
    return out


def test_kernel_matches_the_plain_reference():
    rng = np.random.default_rng(1)
    for p in (P3, PhysicalParams3D.from_planar(OTHER, J=(0.02, 0.03, 0.05), cd_L=0.3)):
        for _ in range(300):
            s, u = random_state3d(rng), random_inputs3d(rng)
            ref, T = reference_derivatives(s, u, p)
            np.testing.assert_allclose(derivatives3d(s, u, p), ref, rtol=1e-11, atol=1e-11)
            assert plant3d.cable_tension(s, u, p.as_array()) == pytest.approx(T, rel=1e-11, abs=1e-11)
            f_imu, f_L = reference_readings(s, u, p)
            np.testing.assert_allclose(kernel3(plant3d.specific_force, s, u, p), f_imu, rtol=1e-11, atol=1e-11)
            np.testing.assert_allclose(kernel3(plant3d.payload_force, s, u, p), f_L, rtol=1e-12, atol=1e-12)


def test_rk4_matches_a_reference_integrator():
    rng = np.random.default_rng(2)
    p = PhysicalParams3D.from_planar(P, J=(0.07, 0.1, 0.16), cd_L=0.1)
    s0, u = random_state3d(rng), random_inputs3d(rng)
    pl = plant3d.Plant3D(p, rate_hz=2000, state=s0)
    pl.step(u, n=2000)
    ref = solve_ivp(lambda t, s: reference_derivatives(s, u, p)[0], (0, 1.0), s0, rtol=1e-12, atol=1e-12,
                    method="DOP853")
    np.testing.assert_allclose(pl.state, ref.y[:, -1], atol=1e-9)
    assert pl.t == pytest.approx(1.0)


# ----------------------------------------------------------------------------------- the planar restriction

PLANAR = pytest.mark.parametrize("params", [P, OTHER], ids=["table_i", "other"])


def planar_cases(params, seed, n):
    """(3D vehicle, planar state, planar inputs) n times; the roll and yaw inertias differ from the pitch one."""
    p3 = PhysicalParams3D.from_planar(params, J=(0.5 * params.I_theta, params.I_theta, 2.0 * params.I_theta))
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield p3, *random_planar(rng)


@PLANAR
def test_derivatives_restricted_to_the_plane_match_the_planar_plant(params):
    for p3, s, inp in planar_cases(params, 3, 500):
        ds = np.zeros(8)
        plant.derivatives(s, *inp, params.as_array(), ds)
        s3 = frames.state3d_from_planar(s)
        ds3 = derivatives3d(s3, planar_inputs3d(*inp), p3)
        # Mapped back, as the planar plant sees it ...
        np.testing.assert_allclose(frames.planar_rate_from_3d(s3, ds3), ds, rtol=0, atol=1e-9)
        # ... and every 3D component, the out-of-plane ones zero.
        np.testing.assert_allclose(ds3, frames.rate3d_from_planar(s, ds), rtol=0, atol=1e-9)
        assert plant3d.cable_tension(s3, planar_inputs3d(*inp), p3.as_array()) == pytest.approx(
            plant.cable_tension(s, inp[0], inp[2], inp[3], params.as_array()), abs=1e-9)
        np.testing.assert_allclose(kernel3(plant3d.specific_force, s3, planar_inputs3d(*inp), p3),
                                   frames.specific_force_frd(ds[1], ds[3], s[4], params.g), rtol=0, atol=1e-9)


@PLANAR
def test_trajectories_restricted_to_the_plane_match_the_planar_plant(params):
    for p3, s, inp in planar_cases(params, 4, 8):
        flat = plant.Plant(params, 2000, u1_max=1e9, tau_max=1e9, state=s)
        world = plant3d.Plant3D(p3, 2000, state=frames.state3d_from_planar(s))
        flat.step(*inp, n=2000)
        world.step(planar_inputs3d(*inp), n=2000)
        off = world.state[[1, 4, 7, 9, 10, 12, 14, 17]]
        assert np.all(off == 0.0), off  # nothing leaves the plane, not even by rounding
        diff = frames.planar_from_state3d(world.state) - flat.state
        diff[[4, 6]] = (diff[[4, 6]] + math.pi) % (2 * math.pi) - math.pi  # the 3D angles are read in (-pi, pi]
        np.testing.assert_allclose(diff, 0.0, rtol=0, atol=1e-9)


# -------------------------------------------------------------------------------------------- the physics

def test_energy_and_horizontal_momentum_are_conserved_in_free_fall():
    """No thrust, torque or drag: the pair falls, swings and tumbles; energy and horizontal momentum stay."""
    rng = np.random.default_rng(5)
    for _ in range(3):
        s0 = random_state3d(rng)
        pl = plant3d.Plant3D(P3, 2000, state=s0)
        e0 = plant3d.mechanical_energy(pl.state, P3)
        drift, tension_min = 0.0, math.inf
        for _ in range(40):  # 2 s
            tension_min = min(tension_min, pl.step(plant3d.inputs(0.0), n=100))
            drift = max(drift, abs(plant3d.mechanical_energy(pl.state, P3) - e0))
        assert drift < 1e-8 * max(1.0, abs(e0)), drift
        momentum = P3.M * pl.state[3:5] + P3.m_c * (pl.state[3:5] + P3.l * pl.state[16:18])
        np.testing.assert_allclose(momentum, P3.M * s0[3:5] + P3.m_c * (s0[3:5] + P3.l * s0[16:18]), atol=1e-10)
        # Falling together, only the swing pulls on the cable: T = M m_c l |c'|^2 / (M + m_c) >= 0.
        assert tension_min >= 0.0


def test_the_cable_stays_unit_and_orthogonal_to_its_rate():
    rng = np.random.default_rng(6)
    pl = plant3d.Plant3D(P3, 2000, state=random_state3d(rng))
    for _ in range(50):
        pl.step(random_inputs3d(rng), n=100)
        c, cd, q = pl.state[13:16], pl.state[16:19], pl.state[6:10]
        assert abs(c @ c - 1.0) < 1e-14 and abs(c @ cd) < 1e-13 * max(1.0, float(np.linalg.norm(cd)))
        assert abs(q @ q - 1.0) < 1e-14


def test_renormalize_projects_onto_the_constraints():
    s = plant3d.hanging_at_rest()
    s[6:10] = (2.0, 0.0, 0.0, 0.0)
    s[13:16] = (0.0, 0.0, 3.0)
    s[16:19] = (0.5, -0.2, 0.7)
    plant3d.renormalize(s)
    np.testing.assert_array_equal(s[6:10], (1.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(s[13:16], (0.0, 0.0, 1.0))
    np.testing.assert_array_equal(s[16:19], (0.5, -0.2, 0.0))  # the radial rate removed, the rest kept


def test_a_yaw_torque_spins_the_vehicle_and_leaves_the_payload_alone():
    tau_z, t = 0.03, 0.5
    pl = plant3d.Plant3D(P3, 2000, state=plant3d.hanging_at_rest(p_d=-2.0))
    pl.step(plant3d.inputs(P3.hover_thrust, (0.0, 0.0, tau_z)), n=1000)
    assert pl.state[12] == pytest.approx(tau_z / P3.J[2] * t, rel=1e-12)
    yaw = 0.5 * tau_z / P3.J[2] * t**2
    np.testing.assert_allclose(pl.state[6:10], frames.quaternion_from_axis_angle((0, 0, 1), yaw), atol=1e-12)
    # At the centre of mass the cable feels no torque: position, cable and rates untouched.
    np.testing.assert_allclose(pl.state[0:6], (0, 0, -2.0, 0, 0, 0), atol=1e-12)
    np.testing.assert_allclose(pl.state[13:19], (0, 0, 1.0, 0, 0, 0), atol=1e-12)
    assert pl.state[10] == pl.state[11] == 0.0


def test_a_positive_roll_torque_moves_the_vehicle_east():
    """FRD: roll right (about +Forward) tilts the thrust toward +East."""
    pl = plant3d.Plant3D(P3, 2000, state=plant3d.hanging_at_rest())
    pl.step(plant3d.inputs(P3.hover_thrust, (0.01, 0.0, 0.0)), n=400)
    assert pl.state[7] > 0 and pl.state[4] > 0 and abs(pl.state[3]) < 1e-12
    assert pl.state[14] < 0  # the payload lags behind, west of the vehicle


def test_hovering_pair_is_an_equilibrium_with_tension_m_c_g():
    s = plant3d.hanging_at_rest(1.0, -2.0, -3.0)
    u = plant3d.inputs(P3.hover_thrust)
    np.testing.assert_allclose(derivatives3d(s, u, P3), 0.0, atol=1e-15)
    assert plant3d.cable_tension(s, u, P3.as_array()) == pytest.approx(P3.m_c * P3.g, rel=1e-15)
    np.testing.assert_allclose(kernel3(plant3d.specific_force, s, u, P3), (0.0, 0.0, -P3.g), rtol=1e-15)
    # Falling together without swing, the accelerometer reads nothing.
    np.testing.assert_array_equal(kernel3(plant3d.specific_force, s, plant3d.inputs(0.0), P3), 0.0)


def test_payload_in_a_steady_wind_hangs_downwind_at_the_drag_angle():
    """Vehicle held by a force against the drag: the payload hangs at tan(beta) = D / (m_c g), tension |(D, m_c g)|."""
    p = PhysicalParams3D.from_planar(P, cd_L=0.4)
    wind = np.array([3.0, 4.0, 0.0])  # 5 m/s toward 53 degrees east of north
    D = p.cd_L * 5.0 * wind  # the drag on the payload at rest: cd_L |w| w
    s = plant3d.hanging_at_rest()
    s[13:16] = (D + p.m_c * p.g * E3) / math.hypot(np.linalg.norm(D), p.m_c * p.g)
    u = plant3d.inputs(p.hover_thrust, f_ext=(-D[0], -D[1], 0.0), wind=wind)
    np.testing.assert_allclose(derivatives3d(s, u, p), 0.0, atol=1e-12)
    assert plant3d.cable_tension(s, u, p.as_array()) == pytest.approx(math.hypot(p.cd_L * 25.0, p.m_c * p.g), rel=1e-14)


def test_a_negative_tension_is_detected_when_the_vehicle_is_pulled_down_faster_than_g():
    pl = plant3d.Plant3D(P3, 2000, state=plant3d.hanging_at_rest())
    assert pl.step(plant3d.inputs(P3.hover_thrust), n=10) == pytest.approx(P3.m_c * P3.g) and not pl.slack
    u = plant3d.inputs(0.0, f_ext=(0.0, 0.0, 2.0))  # no thrust, pulled down by 2 N
    s = plant3d.hanging_at_rest()
    assert derivatives3d(s, u, P3)[5] > P3.g
    T = plant3d.cable_tension(s, u, P3.as_array())
    assert T == pytest.approx(-P3.m_c * 2.0 / P3.total_mass, rel=1e-12)
    assert pl.step(u, n=10) < 0 and pl.slack


# ----------------------------------------------------------------------------------------------- parameters

def test_planar_parameters_are_unchanged_and_the_3d_ones_extend_them():
    np.testing.assert_array_equal(P.as_array(), np.array([0.5, 0.2, 0.3, 9.8, 0.1]))
    assert P.as_array().dtype == np.float64
    p3 = PhysicalParams3D.from_planar(P)
    assert p3.J == (0.1, 0.1, 0.1) and p3.cd_L == 0.0 and p3.planar() == P
    np.testing.assert_array_equal(p3.as_array(), [0.5, 0.2, 0.3, 9.8, 0.1, 0.1, 0.1, 0.0])
    with pytest.raises(ValueError, match="Jy"):
        PhysicalParams3D.from_planar(P, J=(0.1, 0.2, 0.1))
    with pytest.raises(ValueError, match="positive"):
        PhysicalParams3D(M=0.5, m_c=0.2, l=0.3, g=9.8, J=(0.1, 0.0, 0.1))


def test_the_state_is_the_truth_logs_layout():
    """Issue 11's truth.csv columns after t, in order: the kernels' state layout."""
    columns = "p_n, p_e, p_d, v_n, v_e, v_d, qw, qx, qy, qz, wx, wy, wz, c_n, c_e, c_d, cd_n, cd_e, cd_d"
    assert plant3d.STATE_NAMES == tuple(columns.split(", ")) and len(plant3d.STATE_NAMES) == plant3d.N_STATE
    assert [plant3d.STATE_NAMES[i] for i in (plant3d.S_P, plant3d.S_V, plant3d.S_Q, plant3d.S_W, plant3d.S_C,
                                             plant3d.S_CD)] == ["p_n", "v_n", "qw", "wx", "c_n", "cd_n"]


def test_plant3d_refuses_wrong_shapes():
    with pytest.raises(ValueError, match="19"):
        plant3d.Plant3D(P3, 2000, state=np.zeros(8))
    with pytest.raises(ValueError, match="13"):
        plant3d.Plant3D(P3, 2000).step(np.zeros(4))


SNIPPET = """
import json
import numpy as np
from slungload import plant3d
from slungload.params import TABLE_I, PhysicalParams3D
p = PhysicalParams3D.from_planar(TABLE_I, J=(0.07, 0.1, 0.16), cd_L=0.2)
s = plant3d.hanging_at_rest()
s[10:13] = (0.3, -0.2, 0.5)
s[16:19] = (0.4, 0.1, 0.0)
pl = plant3d.Plant3D(p, 2000, state=s)
tmin = pl.step(plant3d.inputs(6.0, (0.01, -0.02, 0.005), (0.1, 0.2, -0.3), (0.0, 0.1, 0.0), (2.0, -1.0, 0.0)), n=400)
print(json.dumps([*pl.state.tolist(), tmin]))
"""


def test_jit_and_pure_python_give_the_same_results():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    runs = []
    for jit in ("1", "0"):
        out = subprocess.run([sys.executable, "-c", SNIPPET], cwd=root, env=dict(os.environ, SLUNGLOAD_JIT=jit),
                             capture_output=True, text=True, check=True, timeout=300)
        runs.append(np.array(json.loads(out.stdout)))
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-12, atol=1e-14)
