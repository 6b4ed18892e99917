"""The 3D cascade: the planar cascade in the plane (1e-12), the 3D thrust gain against the 3D plant, the tilt
limit on the whole tilt, the yaw; closed loops on slungload.plant3d flying issue 11's demo3d reference; the 3D
setpoint arithmetic of the adapters; the 3D predictor."""

import json
import math
import os
import subprocess
import sys

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion import config
from companion.studies import analyze
from companion.controllers.base import OUT_Q_SP, OUT_THETA_SP, OUT_U1
from companion.controllers.cascade3d import (
    OUT3_Q_SP, OUT3_RATE_FF, OUT3_SAT_U1, OUT3_SIZE, OUT3_THETA_E_SP, OUT3_THETA_N_SP,
    OUT3_THETAD_E_FF, OUT3_THETAD_N_FF, OUT3_TILT_SAT, OUT3_U1, OUT3_YAW_SP, OUT3_YAWD_FF, f_z3, g_z3,
)
from companion.estimation.predictor import Predictor, Predictor3D
from companion.mavlink.adapters import (
    IGNORE_ATTITUDE, ActuatorAdapter, AttitudeAdapter, InnerLoopModel, RatesAdapter, SetpointError, attitude_error,
)
from slungload import frames, plant3d
from slungload.contract import Normalization
from slungload.errors import ConfigError
from slungload.params import PhysicalParams3D
from slungload.references import REF3_FE, REF3_FN, REF3_SIZE, REF3_YAW, REF3_Z, REF_F, REF_SIZE, REF_Z
from tests.test_frames import random_state3d

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO3D = {"world.model": "3d", "disturbance": [],
          "reference.F_e": {"kind": "sinusoid", "amplitude": 0.5, "period": 14.0}}
PX4_GAINS = (6.5, 6.5, 2.8)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P defaults [1/s]
MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
NORM = Normalization(u1_max=20.0, tau_max=1.0)
INNER = InnerLoopModel(I_theta=0.1, rate_bandwidth=20.0, attitude_bandwidth=6.5, attitude_gains=PX4_GAINS)


def scenario(**overrides):
    return config.load("cascade", overrides={**DEMO3D, **overrides})


def ref3_of(r) -> np.ndarray:
    """The 3D sample of a planar reference sample: North = F, East and yaw at rest."""
    r3 = np.zeros(REF3_SIZE)
    r3[REF3_FN:REF3_FN + 6] = r[REF_F:REF_F + 6]
    r3[REF3_Z:REF3_Z + 3] = r[REF_Z:REF_Z + 3]
    return r3


def random_planar(rng):
    s = rng.uniform(-1.0, 1.0, 8) * [1.0, 1.0, 1.0, 1.0, 0.4, 1.0, 0.4, 1.0]
    s[2] += 2.0
    return s


@pytest.mark.parametrize("observer", [0.0, 30.0])
@pytest.mark.parametrize("axis", ["north", "east"])
def test_in_the_plane_the_3d_cascade_is_the_planar_one(axis, observer):
    # Random states and references (thrust and tilt limits hit too), integrators and observers running: in the
    # North-Down plane the North axis is the planar cascade; in the East-Down plane the East axis is, same signs.
    obs = {"controller.cascade.observer": observer}
    scn = scenario(**obs)
    planar, c3 = config.load("cascade", overrides=obs).build_controller(), scn.build_controller3d()
    rng = np.random.default_rng(0)
    saturated = 0
    for k in range(3000):
        t = k / planar.rate_hz
        s, r = random_planar(rng), rng.uniform(-1.0, 1.0, REF_SIZE)
        o2 = planar.compute(t, s, r).copy()
        r3 = ref3_of(r)
        if axis == "north":
            s3 = frames.state3d_from_planar(s)
        else:
            rest = np.array([0.0, 0.0, s[2], s[3], 0.0, 0.0, 0.0, 0.0])
            s3 = frames.state3d_from_channels(rest, s, 0.0, 0.0)
            r3[REF3_FE:REF3_FE + 6], r3[REF3_FN:REF3_FN + 6] = r3[REF3_FN:REF3_FN + 6], 0.0
        o3 = c3.compute(t, s3, r3)
        sp, ff, other_sp, other_ff = ((OUT3_THETA_N_SP, OUT3_THETAD_N_FF, OUT3_THETA_E_SP, OUT3_THETAD_E_FF)
                                      if axis == "north" else
                                      (OUT3_THETA_E_SP, OUT3_THETAD_E_FF, OUT3_THETA_N_SP, OUT3_THETAD_N_FF))
        assert o3[OUT3_U1] == pytest.approx(o2[OUT_U1], abs=1e-12)
        assert o3[sp] == pytest.approx(o2[OUT_THETA_SP], abs=1e-12)
        assert o3[ff] == pytest.approx(o2[OUT_Q_SP], abs=1e-12)
        assert abs(o3[other_sp]) < 1e-15 and abs(o3[other_ff]) < 1e-15
        assert (o3[OUT3_YAW_SP], o3[OUT3_YAWD_FF]) == (0.0, 0.0)
        saturated += o3[OUT3_TILT_SAT] + o3[OUT3_SAT_U1]
        if axis == "north":
            np.testing.assert_allclose(o3[OUT3_Q_SP:OUT3_Q_SP + 4],
                                       frames.quaternion_from_pitch(frames.pitch_from_theta(o2[OUT_THETA_SP])),
                                       atol=1e-12)
            np.testing.assert_allclose(o3[OUT3_RATE_FF:OUT3_RATE_FF + 3],
                                       [0.0, frames.body_rate_from_thetad(o2[OUT_Q_SP]), 0.0], atol=1e-12)
    assert saturated > 100  # the limits and their anti-windup were exercised


SNIPPET = """
import json, numpy as np
from companion import config
from tests.test_frames import random_state3d
scn = config.load("cascade", overrides={"world.model": "3d", "controller.cascade.observer": 30.0})
c3, rng, out = scn.build_controller3d(), np.random.default_rng(3), []
for k in range(200):
    s3, r3 = random_state3d(rng), rng.uniform(-1.0, 1.0, 17)
    s3[2] -= 2.0
    out.append(c3.compute(k * 1e-3, s3, r3).tolist())
print(json.dumps(out))
"""


def test_the_kernel_compiled_equals_plain_python():
    runs = []
    for jit in ("1", "0"):
        env = dict(os.environ, SLUNGLOAD_JIT=jit)
        out = subprocess.run([sys.executable, "-c", SNIPPET], cwd=ROOT, env=env, capture_output=True, text=True,
                             check=True, timeout=300)
        runs.append(np.array(json.loads(out.stdout)))
    assert runs[0].shape == (200, OUT3_SIZE)
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-9, atol=1e-12)


def test_the_thrust_gain_is_the_3d_plants_vertical_acceleration():
    # z'' of slungload.plant3d (no external force) is g_z3 u1 + f_z3 at random 3D states, both axes tilted.
    scn = scenario()
    p3 = PhysicalParams3D.from_planar(scn.plant, J=(0.07, 0.1, 0.16))
    pa = p3.as_array()
    rng = np.random.default_rng(1)
    d = np.zeros(plant3d.N_STATE)
    for _ in range(200):
        s3 = random_state3d(rng)
        u1 = rng.uniform(2.0, 15.0)
        plant3d.derivatives(s3, plant3d.inputs(u1), pa, d)
        t = frames.thrust_direction(*s3[6:10])
        predicted = g_z3(*t, *s3[13:16], pa) * u1 + f_z3(s3[15], s3[16:19] @ s3[16:19], pa)
        assert -d[5] == pytest.approx(predicted, abs=1e-12)


def test_the_tilt_limit_is_on_the_whole_tilt_and_holds_each_axis():
    scn = scenario()
    c3 = scn.build_controller3d()
    tilt_max = scn.controller.cascade.tilt_max
    s3 = frames.state3d_from_planar([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    r3 = np.zeros(REF3_SIZE)
    r3[REF3_Z] = 2.0
    r3[REF3_FN + 4], r3[REF3_FE + 4] = 300.0, -400.0  # F^(4) beyond the limit, North and West (-4/3 of it)
    for k in range(3):
        o = c3.compute(k * 1e-3, s3 + 0.0, r3).copy()
        a, b = math.tan(o[OUT3_THETA_N_SP]), math.tan(o[OUT3_THETA_E_SP])
        assert math.atan(math.hypot(a, b)) == pytest.approx(tilt_max, abs=1e-14)
        K_U = scn.model.g * o[OUT3_U1] / (scn.model.M * scn.model.l)  # theta_sp = alpha + v4 / K_U unlimited
        assert b / a == pytest.approx(math.tan(-400.0 / K_U) / math.tan(300.0 / K_U), rel=1e-12)  # same direction
        assert o[OUT3_TILT_SAT] == 1.0 and o[OUT3_THETAD_N_FF] == 0.0 and o[OUT3_THETAD_E_FF] == 0.0
    s3[0], s3[1] = 0.1, -0.2  # flat-output errors on both axes: neither integral moves while at the limit
    c3.compute(3e-3, s3, r3)
    c3.compute(4e-3, s3, r3)
    assert c3.mem[3] == 0.0 and c3.mem[4] == 0.0
    # The limit scales both axes alike (the thrust keeps its direction), so both are at it; back within it,
    # each integral moves again with its own error.
    r3[REF3_FN + 4] = r3[REF3_FE + 4] = 0.0
    c3.compute(5e-3, s3, r3)
    o = c3.compute(6e-3, s3, r3)
    assert o[OUT3_TILT_SAT] == 0.0 and o[OUT3_THETAD_N_FF] != 0.0 and o[OUT3_THETAD_E_FF] != 0.0
    assert c3.mem[3] == pytest.approx(0.1e-3) and c3.mem[4] == pytest.approx(-0.2e-3)


def test_yaw_follows_the_reference_or_holds():
    scn = scenario(**{"reference.yaw": {"kind": "sinusoid", "amplitude": 0.5, "period": 10.0}})
    c3 = scn.build_controller3d()
    s3 = scn.initial_state3d()
    r3 = scn.reference3d.sample(1.0)
    o = c3.compute(1.0, s3, r3)
    assert (o[OUT3_YAW_SP], o[OUT3_YAWD_FF]) == (r3[REF3_YAW], r3[REF3_YAW + 1])
    assert frames.euler_from_quaternion(*o[OUT3_Q_SP:OUT3_Q_SP + 4])[2] == pytest.approx(r3[REF3_YAW], abs=1e-14)
    held = scenario(**{"controller.cascade.yaw": "hold"}).build_controller3d()
    s3 = frames.state3d_from_channels(*frames.channels_from_state3d(s3)[:2], 0.3, 0.0)
    for t in (0.0, 0.001, 0.002):
        o = held.compute(t, s3, r3)
        assert (o[OUT3_YAW_SP], o[OUT3_YAWD_FF]) == pytest.approx((0.3, 0.0), abs=1e-14)
        s3 = frames.state3d_from_channels(*frames.channels_from_state3d(s3)[:2], 0.5, 0.0)  # it moved: still 0.3


def test_the_3d_controller_is_built_for_the_3d_world_and_the_cascade_only():
    assert scenario().build_controller3d().compute(0.0, scenario().initial_state3d(),
                                                   scenario().reference3d.sample(0.0)).shape == (OUT3_SIZE,)
    with pytest.raises(ConfigError, match="^world.model: "):
        config.load("cascade").build_controller3d()
    with pytest.raises(ConfigError, match="^controller.type: "):
        config.load("improved", overrides={"world.model": "3d"}).build_controller3d()


# ------------------------------------------------------------------------------------------ closed loops

WIND = (0.2, -0.2)  # steady wind on the body from t = 20 s, North and East [N]
YAW_TURN = {"kind": "transport", "start": 0.0, "end": 0.5, "t_start": 5.0, "duration": 5.0}  # [rad]


def fly(scn, duration: float, loop: str, wind=WIND):
    """The 3D cascade on slungload.plant3d at 1 kHz (plant 2 kHz), `wind` [N] on the body from t = 20 s.

    loop "ideal": the attitude is the setpoint, moving at its rate feedforward; "rates": the companion's 3D rates
    arithmetic (RatesAdapter.target3d, PX4's default attitude gains) with an ideal rate loop (the body rates are
    the command), i.e. a first-order attitude loop per axis.  Returns (t, payload error N/E [m], yaw error [rad]).
    """
    c3 = scn.build_controller3d()
    J = np.array((0.07, 0.1, 0.16))
    plant = plant3d.Plant3D(PhysicalParams3D.from_planar(scn.plant, J=tuple(J)), scn.plant_rate_hz,
                            scn.initial_state3d())
    n_sub = int(round(scn.plant_rate_hz / c3.rate_hz))
    adapter = RatesAdapter(MAV, 1, 1, Normalization(u1_max=scn.limits.u1_max, tau_max=1.0), INNER)
    times = np.arange(int(round(duration * c3.rate_hz))) / c3.rate_hz
    ref = scn.reference3d.table(times)
    err = np.empty((times.size, 2))
    yaw_err = np.empty(times.size)
    s = plant.state
    for k, t in enumerate(times):
        _, _, yaw, _ = frames.channels_from_state3d(s)
        err[k] = s[0:2] + scn.plant.l * s[13:15] - ref[k, [REF3_FN, REF3_FE]]  # the payload's horizontal error
        yaw_err[k] = math.remainder(yaw - ref[k, REF3_YAW], 2 * math.pi)
        o = c3.compute(t, s, ref[k])
        if loop == "ideal":
            s[6:10] = o[OUT3_Q_SP:OUT3_Q_SP + 4]
            s[10:13] = o[OUT3_RATE_FF:OUT3_RATE_FF + 3]
        else:
            f = adapter.target3d(o, s)
            s[10:13] = (f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate)
        w = s[10:13]
        hold_rates = np.cross(w, J * w)  # the torque that keeps the body rates: J w' = tau - w x J w = 0
        f_ext = (*wind, 0.0) if t >= 20.0 else (0.0, 0.0, 0.0)
        plant.step(plant3d.inputs(o[OUT3_U1], hold_rates, f_ext), n_sub)
        assert not plant.slack
    return times, err, yaw_err


def report(label, err, yaw_err) -> float:
    rms = math.sqrt(np.mean(np.sum(err ** 2, axis=1)))
    print(f"\n{label}: payload rms {1e3 * rms:.3f} mm, max {1e3 * np.max(np.hypot(*err.T)):.3f} mm, "
          f"|yaw error| max {np.max(np.abs(yaw_err)):.2e} rad")
    return rms


@pytest.mark.parametrize("yaw", [None, YAW_TURN])
def test_an_ideal_attitude_loop_flies_demo3d_in_the_wind_to_a_millimetre(yaw):
    # issue 11's demo3d reference, 0.2 N of steady wind on both axes from t = 20 s; yaw 0, or turning to 0.5 rad.
    # The wind acts at F^(4): the integral alone takes it out slowly (48 mm rms), the swing observer at once.
    scn = scenario(**{"controller.cascade.observer": 100.0, **({"reference.yaw": yaw} if yaw else {})})
    t, err, yaw_err = fly(scn, 40.0, "ideal")
    assert report(f"ideal attitude loop, observer 100 rad/s, yaw {'0' if yaw is None else '0 -> 0.5 rad'}",
                  err, yaw_err) < 1e-3
    assert np.max(np.abs(yaw_err)) < 0.02


def test_a_first_order_attitude_loop_through_the_rates_arithmetic_flies_demo3d():
    # The attitude lags the setpoint at PX4's default gains (6.5, 6.5, 2.8 rad/s); the feedforward carries it.
    scn = scenario(**{"reference.yaw": YAW_TURN})
    t, err, yaw_err = fly(scn, 40.0, "rates", wind=(0.0, 0.0))
    assert report("rates arithmetic, first-order attitude loop, no wind", err, yaw_err) < 0.5e-3
    assert np.max(np.abs(yaw_err)) < 1e-3


# ------------------------------------------------------------------------------------- setpoint arithmetic

def out3_of(u1, th_n, th_e, yaw, thd_n, thd_e, yawd) -> np.ndarray:
    o = np.zeros(OUT3_SIZE)
    o[OUT3_U1], o[OUT3_THETA_N_SP], o[OUT3_THETA_E_SP], o[OUT3_YAW_SP] = u1, th_n, th_e, yaw
    o[OUT3_THETAD_N_FF], o[OUT3_THETAD_E_FF], o[OUT3_YAWD_FF] = thd_n, thd_e, yawd
    o[OUT3_Q_SP:OUT3_Q_SP + 4] = frames.attitude_from_tilt(th_n, th_e, yaw)
    o[OUT3_RATE_FF:OUT3_RATE_FF + 3] = frames.body_rates_from_tilt(th_n, th_e, yaw, thd_n, thd_e, yawd)
    return o


def roundtrip(msg):
    return mavlink.MAVLink(None).parse_buffer(msg.pack(MAV))[0]


def test_the_attitude_error_is_the_rotation_vector_the_shorter_way():
    identity = (1.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(attitude_error(identity, frames.quaternion_from_axis_angle((0, 0, 1), 0.3)),
                               [0.0, 0.0, 0.3], atol=1e-15)
    almost_a_turn = frames.quaternion_from_axis_angle((0, 0, 1), 2 * math.pi - 0.2)
    np.testing.assert_allclose(attitude_error(identity, almost_a_turn), [0.0, 0.0, -0.2], atol=1e-14)
    # The error is in the body frame: facing East, a rotation about North is one about body -y.
    q = frames.quaternion_from_euler(0.0, 0.0, math.pi / 2)
    q_sp = frames.quaternion_multiply(frames.quaternion_from_axis_angle((1, 0, 0), 0.1), q)  # 0.1 about NED North
    np.testing.assert_allclose(attitude_error(q, q_sp), [0.0, -0.1, 0.0], atol=1e-15)  # North is body -y (left)
    assert not np.any(attitude_error(q, q))


def test_the_3d_attitude_setpoint_is_sent_as_it_is():
    o = out3_of(7.0, 0.1, -0.2, 0.5, 0.3, -0.1, 0.2)
    ad = AttitudeAdapter(MAV, 1, 1, NORM, INNER)
    f = ad.target3d(o, np.zeros(19))
    assert f.q == tuple(o[OUT3_Q_SP:OUT3_Q_SP + 4]) and f.type_mask == 0 and f.thrust == pytest.approx(0.35)
    assert (f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate) == tuple(o[OUT3_RATE_FF:OUT3_RATE_FF + 3])
    msg = roundtrip(ad.build3d(1500, o, np.zeros(19)))
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.time_boot_ms == 1500 and msg.type_mask == 0
    np.testing.assert_allclose(msg.q, f.q, atol=1e-7)
    np.testing.assert_allclose([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust],
                               [f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate, f.thrust], rtol=1e-6)
    with pytest.raises(SetpointError, match="tilt"):
        ad.target3d(out3_of(7.0, 1.0, 0.8, 0.0, 0.0, 0.0, 0.0), np.zeros(19))  # 61 degrees of whole tilt
    with pytest.raises(SetpointError, match="thrust"):
        ad.target3d(out3_of(math.nan, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0), np.zeros(19))
    with pytest.raises(ValueError, match="carries torque"):
        ActuatorAdapter(MAV, 1, 1, NORM).target3d(o, np.zeros(19))


def test_the_3d_rates_close_the_attitude_loop_per_axis():
    rng = np.random.default_rng(8)
    ad = RatesAdapter(MAV, 1, 1, NORM, INNER)
    for _ in range(50):
        # In the plane: the planar rates adapter's pitch rate, w_a (theta_sp - theta) + q_ff.
        s = random_planar(rng)
        th_sp, q_ff = rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0)
        f = ad.target3d(out3_of(7.0, th_sp, 0.0, 0.0, q_ff, 0.0, 0.0), frames.state3d_from_planar(s))
        assert f.type_mask == IGNORE_ATTITUDE and f.q == (1.0, 0.0, 0.0, 0.0)
        planar = frames.body_rate_from_thetad(INNER.attitude_bandwidth * (th_sp - s[4]) + q_ff)
        assert f.body_pitch_rate == pytest.approx(planar, abs=1e-12)
        assert abs(f.body_roll_rate) < 1e-15 and abs(f.body_yaw_rate) < 1e-15
    # A yaw error alone: the yaw gain on it, plus the feedforward.
    s3 = frames.state3d_from_channels(np.array([0, 0, 2.0, 0, 0, 0, 0, 0]), np.array([0, 0, 2.0, 0, 0, 0, 0, 0]),
                                      0.2, 0.0)
    f = ad.target3d(out3_of(7.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.1), s3)
    assert (f.body_roll_rate, f.body_pitch_rate) == pytest.approx((0.0, 0.0), abs=1e-15)
    assert f.body_yaw_rate == pytest.approx(PX4_GAINS[2] * 0.3 + 0.1, abs=1e-14)
    no_gains = RatesAdapter(MAV, 1, 1, NORM, InnerLoopModel(I_theta=0.1, rate_bandwidth=20.0, attitude_bandwidth=6.5))
    with pytest.raises(ValueError, match="attitude gains"):
        no_gains.target3d(out3_of(7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), s3)


class _Params:
    """A session that answers parameter reads from a dict (what `inner_loop_model` asks of one)."""

    autopilot = "px4"

    def __init__(self, params):
        self.params = params

    def read_param(self, name):
        return self.params.get(name)


def test_the_3d_attitude_gains_are_the_autopilots_or_the_companions_own():
    from companion.mavlink.flight import SessionError, inner_loop_model
    session = _Params({"MC_PITCH_P": 6.5, "MC_ROLL_P": 6.0, "MC_YAW_P": 2.8})
    scn = scenario()
    ms = scn.config.mavlink
    assert inner_loop_model(session, scn, ms, False).attitude_gains == (6.0, 6.5, 2.8)  # read from the autopilot
    own = scenario(**{"mavlink.attitude_gains_3d": [9.0, 10.0, 3.0]})
    inner = inner_loop_model(session, own, own.config.mavlink, False, "rates")
    assert inner.attitude_gains == (9.0, 10.0, 3.0) and inner.attitude_bandwidth == 6.5
    with pytest.raises(SessionError, match="only with rates"):  # through attitude setpoints the autopilot's loop
        inner_loop_model(session, own, own.config.mavlink, False, "attitude")
    with pytest.raises(ConfigError, match="attitude_gains_3d"):
        scenario(**{"mavlink.attitude_gains_3d": [9.0, 0.0, 3.0]})


# ------------------------------------------------------------------------------------------ the predictor

@pytest.mark.parametrize("axis", ["north", "east"])
def test_the_3d_predictor_is_the_planar_one_on_each_channel(axis):
    scn = scenario()
    p = scn.model.as_array()
    kw = dict(w_r=20.0, dt_max=1e-3)
    planar = Predictor(p, "attitude", 0.02, scn.limits.u1_max, scn.limits.tau_max, w_a=6.5, **kw)
    pred3 = Predictor3D(p, 0.02, scn.limits.u1_max, scn.limits.tau_max, w_a=(5.0, 6.5) if axis == "north"
                        else (6.5, 5.0), **kw)
    rng = np.random.default_rng(9)
    for k in range(30):
        u1, th, q = 6.86 + rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1), rng.uniform(-0.3, 0.3)
        planar.record(k * 0.004, u1, 0.0, th, q)
        pred3.record(k * 0.004, out3_of(u1, th, 0.0, 0.0, q, 0.0, 0.0) if axis == "north"
                     else out3_of(u1, 0.0, th, 0.0, 0.0, q, 0.0))
    s = np.array([0.3, 0.2, 2.0, 0.1, 0.05, -0.2, -0.03, 0.1])
    want = planar.predict(s, 0.1, 0.135).copy()
    rest = np.array([0.0, 0.0, 2.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    s3 = frames.state3d_from_planar(s) if axis == "north" else frames.state3d_from_channels(rest, s, 0.0, 0.0)
    north, east, yaw, yawd = frames.channels_from_state3d(pred3.predict(s3, 0.1, 0.135))
    # The altitude is the North channel's: in the East-Down plane it leaves the East tilt out (the approximation).
    same = [0, 1, 2, 3, 4, 5, 6, 7] if axis == "north" else [0, 1, 4, 5, 6, 7]
    np.testing.assert_allclose((north if axis == "north" else east)[same], want[same], atol=1e-12)
    assert north[2] == east[2] and north[3] == east[3]
    np.testing.assert_allclose((east if axis == "north" else north)[[0, 1, 4, 5, 6, 7]], 0.0, atol=1e-15)
    assert (yaw, yawd) == (0.0, 0.0)


def test_the_swing_observer_takes_the_wind_out_and_keeps_the_margins():
    # Without it the integral alone answers the steady wind, slowly; the planar cascade's linearized loop keeps
    # its largest command delay with it (companion analyze: the observer's states are in the loop).
    rms = {}
    for wo in (0.0, 30.0):
        _, err, _ = fly(scenario(**{"controller.cascade.observer": wo}), 40.0, "ideal")
        rms[wo] = report(f"ideal attitude loop, observer {wo:g} rad/s", err, np.zeros(1))
    assert rms[0.0] > 0.02 and rms[30.0] < 0.2 * rms[0.0]
    assert analyze.largest_delay(config.load("cascade", overrides={"controller.cascade.observer": 30.0})) >= 0.045
