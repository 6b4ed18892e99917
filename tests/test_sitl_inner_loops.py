"""The autopilot's inner loops and motors (slungload/autopilot_loops.py), as the offline simulator and the SITL fly
them: the kernel against a plain reference, the pitch-step rise its gains give, PARAM_SET of a real gain, the
thrust curve, the motor lag, and the per-source estimator latency."""

import math

import numpy as np
import pytest

from sitl.config import load as load_sitl
from sitl.control import loop_gains
from sitl.harness import start
from sitl.vehicle import Vehicle
from slungload import autopilot_loops as ap
from slungload import frames
from slungload.contract import Normalization
from slungload.io.dialect import mavlink as m
from slungload.params import TABLE_I

P = TABLE_I.as_array()
I_THETA = TABLE_I.I_theta
HOVER = TABLE_I.hover_thrust
U1_MAX, TAU_MAX = 20.0, 1.0  # the paper's vehicle (configs/paper.toml)
NORM = Normalization(u1_max=U1_MAX, tau_max=TAU_MAX)
DT = 0.0005  # the paper's plant step


# --- the kernel against a plain reference ------------------------------------------------------------------------

class Reference:
    """The loops and motors written out plainly from the autopilots' code (mc_rate_control, AC_PID, the mixer)."""

    def __init__(self, arducopter, att_p, rate_p, rate_i, rate_d, int_lim, rate_max, torque, tc, fltt=0.0,
                 flte=0.0, fltd=0.0, accel=0.0, curve=0.0, comp=0.0):
        self.__dict__.update(locals())
        self.started = False
        self.i = self.q_prev = self.target = self.err = self.deriv = self.u1 = self.tau = 0.0
        self.limit = False

    def lowpass(self, hz, dt):
        return 1.0 if hz == 0 else dt / (dt + 1 / (2 * math.pi * hz))

    def thrust(self, w):
        x = abs(w)
        c = x if self.comp == 0 else ((self.comp - 1) + math.sqrt((1 - self.comp) ** 2 + 4 * self.comp * x)) / (
            2 * self.comp)
        return math.copysign((1 - self.curve) * c + self.curve * c * c, w)

    def step(self, theta, q, mode, a, b, u1_sp, dt):
        first = not self.started
        if mode == ap.ATTITUDE:
            e = a - theta
            lin = self.accel / self.att_p ** 2
            if self.accel and abs(e) > lin:
                q_sp = math.copysign(math.sqrt(2 * self.accel * (abs(e) - lin / 2)), e) + b
            else:
                q_sp = self.att_p * e + b
        else:
            q_sp = a
        if self.rate_max:
            q_sp = max(-self.rate_max, min(self.rate_max, q_sp))
        if not self.arducopter:
            if first:
                self.q_prev = q
            e = q_sp - q
            u = self.rate_p * e + self.i - self.rate_d * (q - self.q_prev) / dt
            self.q_prev = q
            self.saturated = abs(u) > 1
            if abs(u) <= 1:
                self.i = max(-self.int_lim, min(self.int_lim, self.i + self.rate_i * e * dt))
            u = max(-1.0, min(1.0, u))
        else:
            if first:
                self.target, self.err, self.deriv = q_sp, q_sp - q, 0.0
            else:
                self.target += self.lowpass(self.fltt, dt) * (q_sp - self.target)
                last = self.err
                self.err += self.lowpass(self.flte, dt) * (self.target - q - self.err)
                self.deriv += self.lowpass(self.fltd, dt) * ((self.err - last) / dt - self.deriv)
            if not self.limit or self.i * self.err < 0:
                self.i = max(-self.int_lim, min(self.int_lim, self.i + self.rate_i * self.err * dt))
            u = self.rate_p * self.err + self.i + self.rate_d * self.deriv
            self.limit = self.saturated = abs(u) >= 1
            u = max(-1.0, min(1.0, u))
        tau_sp = self.torque * u
        if self.curve or self.comp:
            t, r = u1_sp / U1_MAX, tau_sp / TAU_MAX / 2
            f, k = self.thrust(t + r), self.thrust(t - r)
            u1_d, tau_d = U1_MAX * (f + k) / 2, TAU_MAX * (f - k)
        else:
            u1_d, tau_d = u1_sp, tau_sp
        if first:
            self.started, self.u1 = True, u1_d
        k = 1 - math.exp(-dt / self.tc) if self.tc else 1.0
        self.u1 += k * (u1_d - self.u1)
        self.tau += k * (tau_d - self.tau)
        return self.u1, self.tau


def requests(n):
    """A varied request sequence: pitch steps big enough to saturate, a rate phase, a measured state that moves."""
    rng = np.random.default_rng(5)
    for k in range(n):
        theta = 0.3 * math.sin(0.01 * k) + 0.01 * rng.standard_normal()
        q = 2.0 * math.cos(0.013 * k) + 0.15 * rng.standard_normal()
        if k < n // 2:
            yield theta, q, ap.ATTITUDE, (0.8 if (k // 150) % 2 else -0.6), 0.2, 8.0 + 4.0 * math.sin(0.02 * k)
        else:
            yield theta, q, ap.RATE, 3.0 * math.sin(0.05 * k), 0.0, 12.0


@pytest.mark.parametrize("personality", ["px4", "arducopter"])
def test_kernel_matches_the_plain_reference(personality):
    inertia = 0.1
    if personality == "px4":
        gains = ap.px4_gains(inertia, motor_tc=0.03)
        ref = Reference(False, 6.5, 0.15, 0.2, 0.003, 0.3, math.radians(220), 200 * inertia, 0.03)
    else:
        gains = ap.arducopter_gains(inertia, motor_tc=0.03, rate_max=math.radians(200))
        ref = Reference(True, 4.5, 0.135, 0.135, 0.0036, 0.5, math.radians(200), 200 * inertia, 0.03, fltt=20,
                        fltd=20, accel=math.radians(1100))
    gains = ap.with_thrust_curve(gains, U1_MAX, TAU_MAX, 0.6, 0.3)
    ref.curve, ref.comp = 0.6, 0.3
    mem = np.zeros(ap.AM_SIZE)
    s = np.zeros(8)
    saturated = 0
    for theta, q, mode, a, b, u1 in requests(2000):
        s[4], s[5] = theta, q
        got = ap.inner_step(s, mode, a, b, u1, gains, mem, DT)
        want = ref.step(theta, q, mode, a, b, u1, DT)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
        saturated += ref.saturated
    assert 0 < saturated < 1000  # the output limit and the anti-windup were exercised


# --- the pitch-step rise the gains give ----------------------------------------------------------------------------

def rise_time(gains, step=0.01, duration=3.0):
    """Time to 63.2 % of a small pitch step on the paper's vehicle (linear: the torque far from its limit)."""
    s = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    mem, out = np.zeros(ap.AM_SIZE), np.zeros(2)
    theta = []
    for _ in range(int(duration / DT)):
        ap.advance(s, ap.ATTITUDE, step, 0.0, HOVER, 0.0, 0.0, 0.0, P, DT, 1, U1_MAX, TAU_MAX, gains, mem, out)
        theta.append(s[4])
    theta = np.array(theta)
    assert theta[-1] == pytest.approx(step, rel=0.03)  # it gets there
    return DT * (1 + np.argmax(theta >= 0.632 * step))


def cascade_rise(att_p, rate_p, rate_d, authority):
    """The same from the gains: theta'' = w (K (theta_sp - theta) - theta'), w = A P / (1 + A D) (the rate loop's
    P, its D adding inertia), K the attitude P; the rate I and the filters left out."""
    w = authority * rate_p / (1 + authority * rate_d)
    th = thd = t = 0.0
    h = 1e-5
    while th < 0.632:
        thd += w * (att_p * (1 - th) - thd) * h
        th += thd * h
        t += h
    return t


@pytest.mark.parametrize("att_p", [6.5, 3.0])
def test_px4_defaults_track_a_pitch_step_as_their_gains_say(att_p):
    t63 = rise_time(ap.px4_gains(I_THETA, att_p=att_p, motor_tc=0.0))
    assert t63 == pytest.approx(cascade_rise(att_p, 0.15, 0.003, 200.0), rel=0.1)
    assert t63 == pytest.approx(1 / att_p, rel=0.15)  # about the attitude loop's time constant 1/MC_PITCH_P


@pytest.mark.parametrize("ang_p", [4.5, 9.0])
def test_arducopter_defaults_track_a_pitch_step_as_their_gains_say(ang_p):
    t63 = rise_time(ap.arducopter_gains(I_THETA, ang_p=ang_p))
    assert t63 == pytest.approx(cascade_rise(ang_p, 0.135, 0.0036, 200.0), rel=0.1)
    assert t63 == pytest.approx(1 / ang_p, rel=0.35)  # the slower rate loop lags more behind 1/ATC_ANG_PIT_P


# --- through the SITL: PARAM_SET of a real gain --------------------------------------------------------------------

def airborne(extra=""):
    return f'[sitl]\npersonality = "px4"\nstart = "airborne"\nlockstep_rate_hz = 250.0\nestimator_warmup_s = 0.1\n{extra}'


def every_step(c):
    for mid in (32, 30, 31, 105, 250):
        assert c.set_interval(mid, 1000).result == m.MAV_RESULT_ACCEPTED
    c.wait("DEBUG_VECT")
    c.clear()


def sitl_pitch_after_step(tmp_path, name, theta_sp, steps, mc_pitch_p=None):
    """OFFBOARD in the held airborne start, then `steps` periods of an attitude setpoint: the reported pitch."""
    d = tmp_path / name
    d.mkdir()
    c, p, _ = start(d, airborne())
    try:
        c.wait_heartbeat()
        if mc_pitch_p is not None:
            assert c.set_param("MC_PITCH_P", mc_pitch_p).param_value == pytest.approx(mc_pitch_p)
        every_step(c)
        q = frames.quaternion_from_pitch(frames.pitch_from_theta(theta_sp))
        thrust = NORM.throttle(HOVER)
        for _ in range(int(1.1 * 250)):  # the world is held until OFFBOARD
            c.attitude(q, thrust)
            c.wait_state_set()
        assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
        for _ in range(steps):
            c.attitude(q, thrust)
            st = c.wait_state_set()
        return frames.theta_from_pitch(st["ATTITUDE"].pitch)
    finally:
        p.stop()
        c.close()


def kernel_pitch_after_step(theta_sp, steps, att_p):
    """The same flight in the kernel: the world's initial state, the loops from rest, 8 plant steps a period."""
    cfg = load_sitl("paper")
    s = cfg.world.initial_state()
    gains = ap.px4_gains(I_THETA, att_p=att_p, motor_tc=0.0)
    mem, out = np.zeros(ap.AM_SIZE), np.zeros(2)
    for _ in range(steps):
        ap.advance(s, ap.ATTITUDE, theta_sp, 0.0, HOVER, 0.0, 0.0, 0.0, P, DT, 8, U1_MAX, TAU_MAX, gains, mem,
                   out)
    return s[4]


def test_param_set_of_mc_pitch_p_changes_the_sitl_response(tmp_path):
    theta_sp, steps = 0.02, 40  # 0.16 s, about one attitude time constant
    default = sitl_pitch_after_step(tmp_path, "default", theta_sp, steps)
    slower = sitl_pitch_after_step(tmp_path, "p3", theta_sp, steps, mc_pitch_p=3.0)
    # The SITL flies the kernel with the gain in force (the reported pitch is a float32).
    assert default == pytest.approx(kernel_pitch_after_step(theta_sp, steps, 6.5), abs=2e-6)
    assert slower == pytest.approx(kernel_pitch_after_step(theta_sp, steps, 3.0), abs=2e-6)
    assert slower < default - 0.002


# --- motors: thrust curve and lag, on every thrust path ------------------------------------------------------------

def settings(start="landed", **motors):
    """The paper's SITL config with [sitl.motors] `motors`."""
    return load_sitl("paper", {"sitl.start": start, **{f"sitl.motors.{k}": v for k, v in motors.items()}})


def direct_thrust(gains, u1, tau=0.0, steps=1):
    s = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    mem, out = np.zeros(ap.AM_SIZE), np.zeros(2)
    ap.advance(s, ap.DIRECT, tau, 0.0, u1, 0.0, 0.0, 0.0, P, DT, steps, U1_MAX, TAU_MAX, gains, mem, out)
    return out[0], out[1]


def test_thrust_curve_mismatch_shows_and_matching_is_linear():
    e = 0.5
    mismatch = loop_gains(settings(thrust_expo=e, compensation=0.0).settings, I_THETA, U1_MAX, TAU_MAX)
    matched = loop_gains(settings(thrust_expo=e).settings, I_THETA, U1_MAX, TAU_MAX)  # compensation = the curve
    for throttle in (0.1, 0.343, 0.5, 0.9):
        u1 = throttle * U1_MAX
        # Uncompensated: the motor command is the demand, the thrust (1 - e) c + e c^2 of it.
        assert direct_thrust(mismatch, u1)[0] == pytest.approx(U1_MAX * ((1 - e) * throttle + e * throttle ** 2),
                                                               rel=1e-12)
        assert direct_thrust(matched, u1)[0] == pytest.approx(u1, rel=1e-12)
    assert direct_thrust(mismatch, 10.0)[0] == pytest.approx(7.5, rel=1e-12)  # by hand: 0.25 + 0.125 of 20 N
    # Matched, a torque is linear too; mismatched its gain depends on the thrust (the mixer's motor pairs).
    assert direct_thrust(matched, 10.0, 0.4)[1] == pytest.approx(0.4, rel=1e-12)
    f, b = 0.5 + 0.2, 0.5 - 0.2
    assert direct_thrust(mismatch, 10.0, 0.4)[1] == pytest.approx(
        TAU_MAX * ((1 - e) * (f - b) + e * (f * f - b * b)), rel=1e-12)
    # No curve: the demand, bit for bit.
    plain = loop_gains(settings().settings, I_THETA, U1_MAX, TAU_MAX)
    assert direct_thrust(plain, 6.86, 0.01) == (6.86, 0.01)


@pytest.mark.parametrize("expo,comp", [(0.3, 0.0), (0.55, 0.65), (0.0, 0.0)])
def test_the_hover_throttle_reported_hovers_through_the_thrust_curve(expo, comp):
    # MPC_THR_HOVER / MOT_THST_HOVER: the demand whose delivered thrust holds the vehicle, curve included, as
    # an autopilot's hover-thrust estimate converges to it; a companion normalizing on it is exact at hover.
    cfg = settings(thrust_expo=expo, compensation=comp)
    v = Vehicle(cfg.world, cfg.settings, 250.0)
    gains = loop_gains(cfg.settings, I_THETA, U1_MAX, TAU_MAX)
    assert direct_thrust(gains, v.hover_throttle * U1_MAX)[0] == pytest.approx(v.hover_thrust, rel=1e-12)
    if expo != comp:
        assert abs(v.hover_throttle - v.hover_thrust / U1_MAX) > 0.01  # not the linear guess


def offboard_vehicle(cfg):
    """A held airborne PX4 vehicle switched to OFFBOARD on an actuator stream at hover, flown 5 periods so."""
    v = Vehicle(cfg.world, cfg.settings, 250.0)
    hover = [0, 0.0, 0, NORM.throttle(HOVER)]
    for _ in range(int(1.1 * 250)):  # the world is held until OFFBOARD
        v.offer_actuator(hover)
        v.tick()
    assert v.set_mode(v.pers.by_name("OFFBOARD"))[0]
    for _ in range(5):
        assert v.offer_actuator(hover)[0] == "applied"
        v.tick()
    return v


def test_motor_lag_delays_the_thrust_by_its_time_constant():
    tc = 0.04
    hover = NORM.thrust(NORM.throttle(HOVER))
    throttle = NORM.throttle(HOVER + 2.0)
    v = offboard_vehicle(settings("airborne", time_constant=tc))
    assert v.applied[0] == pytest.approx(hover, rel=1e-12)
    got = []
    for _ in range(10):  # 10 periods of 4 ms (8 plant steps each) = one time constant
        v.offer_actuator([0, 0.0, 0, throttle])
        v.tick()
        got.append(v.applied[0])
    step = NORM.thrust(throttle) - hover
    assert got == pytest.approx([hover + step * (1 - math.exp(-8 * (k + 1) * DT / tc)) for k in range(10)],
                                rel=1e-9)
    assert (got[-1] - hover) / step == pytest.approx(1 - math.exp(-1), rel=1e-9)  # 63 % after one tc
    # Without the lag the same step is there at once.
    v = offboard_vehicle(settings("airborne"))
    v.offer_actuator([0, 0.0, 0, throttle])
    v.tick()
    assert v.applied[0] == NORM.thrust(throttle)


def test_thrust_curve_applies_to_the_sitl_position_controller():
    """The SITL's own hold (its position controller through the loops): a matched curve flies as no curve, an
    uncompensated one delivers less thrust than asked and sinks."""
    def hold_altitude(**motors):
        cfg = settings("airborne", **motors)
        v = Vehicle(cfg.world, cfg.settings, 250.0)
        assert v.set_mode(v.pers.by_name("AUTO.LAND"))[0]  # starts the world ...
        assert v.set_mode(v.pers.by_name("AUTO.LOITER"))[0]  # ... and holds where it is
        for _ in range(250):
            v.tick()
        return v.state[2]

    plain = hold_altitude()
    assert hold_altitude(thrust_expo=0.5) == pytest.approx(plain, abs=1e-6)
    assert hold_altitude(thrust_expo=0.5, compensation=0.0) < plain - 0.05


# --- the estimator's latency per source ----------------------------------------------------------------------------

def state_sets(tmp_path, name, extra=""):
    """The state sets of 30 OFFBOARD periods after the held airborne start, tracking a pitch setpoint."""
    d = tmp_path / name
    d.mkdir()
    c, p, _ = start(d, airborne(extra))
    try:
        c.wait_heartbeat()
        every_step(c)
        q = frames.quaternion_from_pitch(frames.pitch_from_theta(0.05))
        thrust = NORM.throttle(HOVER)
        for _ in range(int(1.1 * 250)):
            c.attitude(q, thrust)
            c.wait_state_set()
        assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
        sets = []
        for _ in range(30):
            c.attitude(q, thrust)
            sets.append(c.wait_state_set())
        return sets
    finally:
        p.stop()
        c.close()


def test_per_source_latency_shifts_the_reported_samples(tmp_path):
    """Position 20 ms late (5 periods), attitude 8 ms (2), payload on time: each source reports what the
    undelayed SITL reported that many periods before, with that sample's time field (the estimator's timestamp)."""
    now = state_sets(tmp_path, "now")
    late = state_sets(tmp_path, "late", "[sitl.noise]\nposition_delay_s = 0.02\nattitude_delay_s = 0.008\n")
    for k in range(10, 30):
        for mtype, delay, fields in (("LOCAL_POSITION_NED", 5, ("time_boot_ms", "x", "z", "vx", "vz")),
                                     ("ATTITUDE", 2, ("time_boot_ms", "pitch", "pitchspeed")),
                                     ("HIGHRES_IMU", 2, ("time_usec", "xacc", "zacc", "ygyro")),
                                     ("DEBUG_VECT", 0, ("time_usec", "x", "y", "z"))):
            assert [getattr(late[k][mtype], f) for f in fields] == [getattr(now[k - delay][mtype], f) for f in fields]
    assert late[29]["ATTITUDE"].pitch != now[29]["ATTITUDE"].pitch  # the vehicle moves: the shift is visible
    assert late[29]["LOCAL_POSITION_NED"].time_boot_ms == now[29]["LOCAL_POSITION_NED"].time_boot_ms - 20
