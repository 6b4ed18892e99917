"""The delay predictor against the delayed truth: the plant flown by commands that act `d` after they are sent."""

import numpy as np
import pytest

from companion.config import load
from companion.estimation.predictor import Predictor
from slungload.plant import Plant

SCN = load("paper")
P = SCN.model
LIM = SCN.limits
T, D = 0.004, 0.010  # command period (250 Hz), one-way delay [s]


def commands(n, seed=0):
    """(u1, tau, theta_sp, q_ff) per period: around hover, varying every period."""
    rng = np.random.default_rng(seed)
    u1 = P.hover_thrust * (1 + 0.05 * rng.standard_normal(n))
    return np.column_stack([u1, 0.02 * rng.standard_normal(n), 0.05 * rng.standard_normal(n),
                            0.1 * rng.standard_normal(n)])


def fly_delayed(cmds, seconds, torque_of, fx=0.0):
    """The truth at every 1 ms: command k acts from k T + D on (before the first arrives, the first); `fx` [N]
    a constant horizontal force on the body."""
    plant = Plant(P, 1000.0, LIM.u1_max, LIM.tau_max, SCN.initial_state())
    out = [plant.state.copy()]
    for i in range(int(round(seconds * 1000))):
        t = i * 1e-3
        k = max(0, int(np.floor((t - D) / T + 1e-9)))
        u1, tau = cmds[k, 0], torque_of(cmds[k], plant.state)
        plant.step(u1, tau, fx, n=1)
        out.append(plant.state.copy())
    return np.array(out)


@pytest.mark.parametrize("kind", ["torque", "attitude"])
def test_prediction_from_an_old_sample_matches_the_delayed_truth(kind):
    w_a, w_r = 6.5, 30.0
    if kind == "torque":
        torque_of = lambda c, s: c[1]  # noqa: E731
    else:  # the nominal autopilot loops the predictor models
        torque_of = lambda c, s: P.I_theta * w_r * (w_a * (c[2] - s[4]) + c[3] - s[5])  # noqa: E731
    cmds = commands(100)
    truth = fly_delayed(cmds, 0.3, torque_of)
    pred = Predictor(P.as_array(), kind, D, LIM.u1_max, LIM.tau_max, w_a=w_a, w_r=w_r)
    now_k = 60  # the companion's step at t = 0.24 s, acting at 0.25 s
    for k in range(now_k):  # the commands sent so far
        pred.record(k * T, *cmds[k])
    t_f = 0.233  # the newest sample is 7 ms old
    got = pred.predict(truth[233], t_f, now_k * T + D)
    np.testing.assert_allclose(got, truth[250], rtol=0, atol=1e-9)
    # Acting on the sample as it is would be off by far more: the prediction is what takes the delay out.
    assert np.abs(truth[233] - truth[250]).max() > 1e-3


def test_a_known_force_on_the_body_is_carried_over_the_horizon():
    # The wind the 3D swing estimator finds (0.2 N here) acts over the 17 ms too: given, the prediction is the
    # truth; left out, it is off by its 0.2 N / M over the horizon, the error the 3D loop used to act on.
    torque_of = lambda c, s: c[1]  # noqa: E731
    cmds = commands(100, seed=1)
    truth = fly_delayed(cmds, 0.3, torque_of, fx=0.2)
    pred = Predictor(P.as_array(), "torque", D, LIM.u1_max, LIM.tau_max)
    for k in range(60):
        pred.record(k * T, *cmds[k])
    np.testing.assert_allclose(pred.predict(truth[233], 0.233, 0.25, 0.2), truth[250], rtol=0, atol=1e-9)
    blind = pred.predict(truth[233], 0.233, 0.25).copy()
    assert abs(blind[1] - truth[250][1]) > 0.5 * 0.2 / (P.M + P.m_c) * 0.017


def test_no_horizon_is_the_state_itself():
    pred = Predictor(P.as_array(), "torque", 0.0, LIM.u1_max, LIM.tau_max)
    s = SCN.initial_state()
    pred.record(0.0, P.hover_thrust, 0.0, 0.0, 0.0)
    assert np.array_equal(pred.predict(s, 1.0, 1.0), s)


def test_a_full_history_drops_only_commands_that_have_acted():
    # A short history, overfilled: the prediction is the one of a history holding every command.
    cmds = commands(40, seed=3)
    small = Predictor(P.as_array(), "torque", D, LIM.u1_max, LIM.tau_max, capacity=8)
    full = Predictor(P.as_array(), "torque", D, LIM.u1_max, LIM.tau_max)
    for k in range(40):
        small.record(k * T, *cmds[k])
        full.record(k * T, *cmds[k])
    s = SCN.initial_state()
    np.testing.assert_array_equal(small.predict(s, 40 * T - 0.006, 40 * T + D).copy(),
                                  full.predict(s, 40 * T - 0.006, 40 * T + D))
