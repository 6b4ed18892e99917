"""The SITL's plant: RK4 against a plain reference integrator, limits, disturbances, JIT = pure Python."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from slungload import flatness, model
from slungload.params import TABLE_I, PhysicalParams
from slungload.plant import Plant, clamp_inputs

P = TABLE_I


def test_rk4_matches_a_reference_integrator():
    s0 = np.array([0.0, 0.5, 2.0, -0.3, 0.2, -0.5, 0.3, 1.0])
    u1, tau = 7.5, 0.02
    plant = Plant(P, rate_hz=2000, u1_max=20, tau_max=1, state=s0)
    plant.step(u1, tau, duration=1.0)
    ref = solve_ivp(lambda t, s: model.state_derivative(s, u1, tau, P), (0, 1.0), s0, rtol=1e-12, atol=1e-12,
                    method="DOP853")
    np.testing.assert_allclose(plant.state, ref.y[:, -1], atol=1e-9)
    assert plant.t == pytest.approx(1.0)


def test_actuator_limits():
    assert clamp_inputs(25.0, 2.0, 20.0, 1.0) == (20.0, 1.0)
    assert clamp_inputs(-3.0, -2.0, 20.0, 1.0) == (0.0, -1.0)
    assert clamp_inputs(float("nan"), 0.5, 20.0, 1.0) == (0.0, 0.0)
    assert clamp_inputs(5.0, float("inf"), 20.0, 1.0) == (0.0, 0.0)
    plant = Plant(P, 2000, u1_max=10.0, tau_max=0.1, state=[0, 0, 2, 0, 0, 0, 0, 0])
    assert plant.step(50.0, -3.0, duration=0.01) == (10.0, -0.1)
    assert plant.state[5] == pytest.approx(-0.1 / P.I_theta * 0.01, rel=1e-9)


def test_vertical_body_force_accelerates_the_whole_system():
    """The paper's d_z channel: a force (M + m_c) d on the body gives z'' = d to the hanging system."""
    d = 0.8
    plant = Plant(P, 2000, 20, 1, state=[0, 0, 2, 0, 0, 0, 0, 0])
    plant.step(P.hover_thrust, 0.0, fz=P.total_mass * d, duration=0.5)
    assert plant.state[2] - 2.0 == pytest.approx(0.5 * d * 0.25, rel=1e-9)
    assert plant.state[6] == pytest.approx(0.0, abs=1e-12)


def test_torque_disturbance_is_the_flat_channel():
    """The paper's d_x channel: a pitch torque d / K6 at hover gives F^(6) = d at the first instant."""
    plant = Plant(P, 20000, 20, 1, state=[0, 0, 2, 0, 0, 0, 0, 0])
    d = 0.3
    h = 0.02
    plant.step(P.hover_thrust, 0.0, tq=d / flatness.flat_gains(P.as_array())[1], duration=h)
    s = plant.state
    F = s[0] - P.l * s[6]
    # Starting at rest, F(t) = d t^6 / 720 + O(t^7).
    assert F == pytest.approx(d * h**6 / 720, rel=0.02)


def test_body_force_moves_x():
    plant = Plant(P, 2000, 20, 1, state=[0, 0, 2, 0, 0, 0, 0, 0])
    plant.step(P.hover_thrust, 0.0, fx=0.7, duration=0.01)
    assert plant.state[1] > 0


def test_plant_parameters_can_differ_from_the_model():
    heavy = PhysicalParams(M=0.5, m_c=0.25, l=0.33, g=9.8, I_theta=0.1)
    a = Plant(P, 2000, 20, 1, state=[0, 0, 2, 0, 0, 0, 0.05, 0])
    b = Plant(heavy, 2000, 20, 1, state=[0, 0, 2, 0, 0, 0, 0.05, 0])
    a.step(P.hover_thrust, 0.0, duration=0.2)
    b.step(P.hover_thrust, 0.0, duration=0.2)
    assert not np.allclose(a.state, b.state)


def test_duration_must_be_whole_plant_steps():
    plant = Plant(P, 2000, 20, 1)
    with pytest.raises(ValueError):
        plant.step(1.0, 0.0, duration=0.00075)


SNIPPET = """
import json, sys
from companion import config
from companion.studies import simulate
scn = config.load(sys.argv[1])
r = simulate.run(scn, duration=3.0)
print(json.dumps(r.log[::50].tolist()))
"""


@pytest.mark.parametrize("cfg", ["configs/improved.toml", "configs/lqr.toml"])
def test_jit_and_pure_python_give_the_same_results(cfg):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    logs = []
    for jit in ("1", "0"):
        env = dict(os.environ, SLUNGLOAD_JIT=jit)
        out = subprocess.run([sys.executable, "-c", SNIPPET, cfg], cwd=root, env=env, capture_output=True,
                             text=True, check=True, timeout=300)
        logs.append(np.array(json.loads(out.stdout)))
    np.testing.assert_allclose(logs[0], logs[1], rtol=1e-9, atol=1e-12)


def test_compiled_sincos_is_bit_for_bit_sin_and_cos():
    """The plant's one-call sincos (the C library's) must give exactly math.sin and math.cos, so that taking it
    changed no result; over the angles a flight sees, large arguments (other reductions) and tiny ones."""
    import numba

    from slungload.jit import sincos

    @numba.njit(cache=False)
    def table(xs, out):
        for i in range(xs.size):
            out[i, 0], out[i, 1] = sincos(xs[i])

    rng = np.random.default_rng(13)
    xs = np.concatenate([rng.normal(0.0, 0.5, 20000), rng.uniform(-1e4, 1e4, 5000), rng.normal(0.0, 1e-6, 2000),
                         [0.0, -0.0, np.pi, 0.855469, 2.426265, 1e300]])
    out = np.empty((xs.size, 2))
    table(xs, out)
    expected = np.array([(math.sin(x), math.cos(x)) for x in xs])
    assert np.array_equal(out, expected)
