"""The SITL in the 3D world ([world] model = "3d"), in-process and lockstep: the 3D inner-loop kernel against the
planar one in the plane, attitude, rate and position setpoints flown in three dimensions, the East disturbance and
the 3D truth log."""

import csv
import math

import numpy as np
import pytest

from sitl.autopilot import Autopilot
from sitl.config import load as load_sitl
from sitl.log import TRUTH3D_COLUMNS, TruthLog
from sitl.vehicle import Vehicle
from slungload import autopilot_loops as ap
from slungload import frames
from slungload.io.dialect import mavlink as m
from slungload.params import PhysicalParams, PhysicalParams3D
from slungload.plant3d import N_STATE, inputs

RATE = 250.0
AT_REST = {"world.model": "3d", "initial.mode": "state", "initial.state": [0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0],
           "plant.J": [0.08, 0.1, 0.15]}
ISSUE11_COLUMNS = ("t, p_n, p_e, p_d, v_n, v_e, v_d, qw, qx, qy, qz, wx, wy, wz, c_n, c_e, c_d, cd_n, cd_e, cd_d, "
                   "thrust, tau_x, tau_y, tau_z, fext_n, fext_e, fext_d, fL_n, fL_e, fL_d").split(", ")
RATES_ONLY = m.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def config(personality="px4", **over):
    return load_sitl("paper", {"sitl.personality": personality, "sitl.start": "airborne", **AT_REST, **over})


def vehicle(personality="px4", **over):
    cfg = config(personality, **over)
    return Vehicle(cfg.world, cfg.settings, RATE)


def engage(v):
    """OFFBOARD (PX4) or GUIDED (ArduPilot) from the held airborne start, on one setpoint."""
    v.offer_attitude(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hover_command(v))
    assert v.set_mode(v.pers.by_name("OFFBOARD" if v.pers.name == "px4" else "GUIDED"))[0]


def hover_command(v, tilt=0.0):
    """The SET_ATTITUDE_TARGET thrust that holds the altitude at `tilt`: PX4 the thrust itself; ArduPilot's default
    reads thrust as a climb rate, 0.5 holding it."""
    return v.hover_throttle / math.cos(tilt) if v.pers.name == "px4" else 0.5


def fly_attitude(v, q, seconds, rates=(0.0, 0.0, 0.0), mask=0, thrust=None):
    thrust = hover_command(v) if thrust is None else thrust
    for _ in range(int(round(seconds * RATE))):
        status, why = v.offer_attitude(mask, q, rates, thrust)
        assert status == "applied", why
        v.tick()
        assert not v.crashed, v.crash_reason


# --- the kernel ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("motor_tc, curve, comp", [(0.03, 0.6, 0.3), (0.0, 0.0, 0.0)])
@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_the_3d_kernel_restricted_to_the_plane_is_the_planar_kernel(personality, motor_tc, curve, comp):
    """Random planar states and requests in every mode (with and without motor lag and a thrust curve; PX4's yaw
    weight): the 3D kernel's state, mapped back to the plane, and its inputs equal the planar kernel's to 1e-9."""
    P = PhysicalParams(M=0.5, m_c=0.2, l=0.3, g=9.8, I_theta=0.1)
    P3 = PhysicalParams3D.from_planar(P, J=(0.08, 0.1, 0.15))
    u1_max, tau_max = 15.0, 2.0
    tau3 = tau_max * np.asarray(P3.J) / P3.J[1]
    if personality == "px4":
        def make(J): return ap.px4_gains(J, motor_tc=motor_tc)
        yaw_weight = 0.4
    else:
        def make(J): return ap.arducopter_gains(J, motor_tc=motor_tc, rate_max=math.radians(200))
        yaw_weight = 1.0
    gp = ap.with_thrust_curve(make(0.1), u1_max, tau_max, curve, comp)
    g3 = ap.gains3d(*(ap.with_thrust_curve(make(J), u1_max, t, curve, comp) for J, t in zip(P3.J, tau3)),
                    yaw_weight=yaw_weight)
    rng = np.random.default_rng(11)
    worst, modes = 0.0, set()
    for _ in range(10):
        s = np.array([rng.normal(), rng.normal(), 2 + rng.normal(), rng.normal(), 0.3 * rng.normal(), rng.normal(),
                      0.3 * rng.normal(), rng.normal()])
        s3 = frames.state3d_from_planar(s)
        mem, mem3 = np.zeros(ap.AM_SIZE), np.zeros((3, ap.AM_SIZE))
        work3, out, out3, u = np.zeros((5, N_STATE)), np.zeros(2), np.zeros(4), np.zeros(13)
        for k in range(30):
            mode = int(rng.integers(3)) if k else ap.ATTITUDE
            modes.add(mode)
            a = rng.normal() if mode == ap.DIRECT else 0.3 * rng.normal()
            b = rng.normal() if mode == ap.ATTITUDE else 0.0
            u1 = 7.0 + rng.normal()
            fx, fz, tq = 0.2 * rng.normal(), 0.2 * rng.normal(), 0.05 * rng.normal()
            ap.advance(s, mode, a, b, u1, fx, fz, tq, P.as_array(), 1 / 2000, 8, u1_max, tau_max, gp, mem, out)
            cmd = np.zeros(ap.C3_SIZE)
            cmd[ap.C3_U1] = u1
            if mode == ap.ATTITUDE:
                cmd[ap.C3_Q:ap.C3_Q + 4] = frames.quaternion_from_pitch(frames.pitch_from_theta(a))
                cmd[ap.C3_AXES + 1] = frames.body_rate_from_thetad(b)
            else:  # the pitch rate, or the pitch torque (FRD: both the paper's negated)
                cmd[ap.C3_Q] = 1.0
                cmd[ap.C3_AXES + 1] = -a
            _, tau, f_ext = frames.inputs3d_from_planar(0.0, 0.0, fx, fz, tq)
            ap.advance3d(s3, mode, cmd, inputs(0.0, tau, f_ext), P3.as_array(), 1 / 2000, 8, u1_max, tau3, g3, mem3,
                         work3, u, out3)
            worst = max(worst, np.abs(frames.planar_from_state3d(s3, tol=1e-9) - s).max(),
                        abs(out3[0] - out[0]), abs(frames.tau_from_body_moment(out3[2]) - out[1]), abs(out3[1]),
                        abs(out3[3]))
    assert modes == {ap.DIRECT, ap.RATE, ap.ATTITUDE}
    assert worst < 1e-9


def test_the_yaw_weight_leaves_mc_yaw_p_the_yaw_gain():
    """PX4's MC_YAW_WEIGHT scales the heading error and the yaw P is divided by it (setProportionalGain): the yaw
    rate setpoint of a pure heading error is MC_YAW_P times it."""
    g = [ap.px4_gains(0.1) for _ in range(3)]
    g[2][ap.AP_ATT_P] = 2.8
    s = np.zeros(N_STATE)
    s[6] = 1.0
    cmd = np.zeros(ap.C3_SIZE)
    cmd[:4] = frames.quaternion_from_axis_angle((0.0, 0.0, 1.0), 0.1)
    e_yaw_only = ap._attitude_error(s, cmd, ap.gains3d(*g, yaw_weight=0.4))
    assert e_yaw_only[2] == pytest.approx(0.4 * 0.1, rel=1e-9) and abs(e_yaw_only[0]) + abs(e_yaw_only[1]) < 1e-12
    assert ap.gains3d(*g, yaw_weight=0.4)[2, ap.AP_ATT_P] * e_yaw_only[2] == pytest.approx(2.8 * 0.1, rel=1e-9)


# --- flying it -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_a_level_attitude_at_hover_thrust_hovers(personality):
    v = vehicle(personality)
    s0 = v.state3d.copy()
    engage(v)
    fly_attitude(v, (1.0, 0.0, 0.0, 0.0), 3.0)
    s = v.state3d
    assert np.abs(s[0:3] - s0[0:3]).max() < 1e-3 and np.abs(s[3:6]).max() < 1e-3
    assert v.body.tilt() < 1e-6 and abs(v.yaw) < 1e-9
    assert v.tension == pytest.approx(0.2 * 9.8, rel=1e-3)  # the payload's weight
    assert v.specific_force_frd() == pytest.approx((0.0, 0.0, -9.8), rel=1e-3, abs=1e-6)  # the cable pulls down


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_a_roll_moves_it_east(personality):
    v = vehicle(personality)
    engage(v)
    roll = 0.05
    q = frames.quaternion_from_axis_angle((1.0, 0.0, 0.0), roll)
    fly_attitude(v, q, 2.0, thrust=hover_command(v, roll))
    s = v.state3d
    assert s[1] > 0.2 and s[4] > 0.3  # east, moving east
    assert abs(s[0]) < 0.01 and abs(s[2] + 2.0) < 0.1  # not north, altitude kept
    assert v.body.tilt() == pytest.approx(roll, abs=0.005) and abs(v.yaw) < 0.01
    assert math.asin(s[14]) < 0.0  # the payload trails west


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_a_yaw_rate_turns_it(personality):
    v = vehicle(personality)
    engage(v)
    fly_attitude(v, (1.0, 0.0, 0.0, 0.0), 2.0, rates=(0.0, 0.0, 0.5), mask=RATES_ONLY)
    assert v.state3d[12] == pytest.approx(0.5, abs=0.02)  # the body yaw rate
    assert v.yaw == pytest.approx(1.0, abs=0.1)
    assert v.body.tilt() < 0.01 and abs(v.state3d[2] + 2.0) < 0.1
    # A rate that is no number: rejected, naming the axis (one beyond the limit is flown: the test below).
    status, why = v.offer_attitude(RATES_ONLY, (1, 0, 0, 0), (0.0, 0.0, math.nan), 0.5)
    assert status == "rejected" and "yaw rate" in why


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_a_position_target_is_reached_in_3d_with_the_heading_held(personality):
    v = vehicle(personality)
    engage(v)
    v.tick()
    fly_attitude(v, frames.quaternion_from_axis_angle((0.0, 0.0, 1.0), 0.3), 3.0)  # turn to 0.3 rad first
    yaw = v.yaw
    target = (1.0, -1.5, -3.0)
    for _ in range(int(15 * RATE)):
        status, why = v.offer_position_target(m.MAV_FRAME_LOCAL_NED, POS_ONLY, target, (0.0, 0.0, 0.0))
        assert status == "applied", why
        v.tick()
    s = v.state3d
    assert s[0:3] == pytest.approx(target, abs=0.05) and np.abs(s[3:6]).max() < 0.05
    assert v.yaw == pytest.approx(yaw, abs=0.01)


POS_ONLY = (m.POSITION_TARGET_TYPEMASK_VX_IGNORE | m.POSITION_TARGET_TYPEMASK_VY_IGNORE
            | m.POSITION_TARGET_TYPEMASK_VZ_IGNORE)


def test_hold_takeoff_and_landing_in_3d():
    """From the ground: arm, take off (PX4 AUTO.TAKEOFF), hold, land; east stays where it was."""
    cfg = load_sitl("paper", {"sitl.personality": "px4", "sitl.start": "landed", "world.model": "3d"})
    v = Vehicle(cfg.world, cfg.settings, RATE)
    for _ in range(int(0.6 * RATE)):
        v.tick()
    assert v.arm(False)[0] and v.takeoff(2.0)[0]
    for _ in range(int(20 * RATE)):
        v.tick()
        if v.mode.name == "AUTO.LOITER":
            break
    assert v.mode.name == "AUTO.LOITER" and v.state3d[2] == pytest.approx(-2.0, abs=0.1)
    assert v.set_mode(v.pers.by_name("AUTO.LAND"))[0]
    for _ in range(int(30 * RATE)):
        v.tick()
        if not v.armed:
            break
    assert not v.armed and v.landed and not v.crashed
    assert v.state3d[2] == pytest.approx(-0.3) and abs(v.state3d[1]) < 0.01


def test_an_east_force_drifts_it_east():
    """A constant 0.2 N East force from t = 0.5 s on a level vehicle at hover thrust: the centre of mass
    accelerates east at f / (M + m_c), the vehicle within the cable's reach of it."""
    f = 0.2
    v = vehicle(disturbance=[{"kind": "constant", "channel": "f_e", "value": f, "start": 0.5}])
    engage(v)
    fly_attitude(v, (1.0, 0.0, 0.0, 0.0), 3.5)
    t = 3.0
    assert v.state3d[1] == pytest.approx(0.5 * f / 0.7 * t * t, abs=0.3 * 0.2 / 0.7 + 0.01)
    assert abs(v.state3d[0]) < 1e-6


def test_the_east_force_is_refused_in_a_planar_world():
    from slungload.io.config import ConfigError
    with pytest.raises(ConfigError, match=r"disturbance\[0\]\.channel.*3d"):
        load_sitl("paper", {"disturbance": [{"kind": "constant", "channel": "f_e", "value": 0.1}]})


# --- the truth log -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("every", [0, 1, 4])
def test_the_3d_truth_log_has_issue_11s_columns_and_its_rows(tmp_path, every):
    cfg = config(**{"sitl.truth_every": every})
    log = TruthLog(tmp_path / "truth.csv")
    a = Autopilot(cfg, RATE, [], lockstep=True, truth_log=log)
    v = a.vehicle
    engage(v)
    ticks = 50
    for _ in range(ticks):
        v.offer_attitude(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hover_command(v))
        a.step()
    log.close()
    with open(tmp_path / "truth.csv") as fh:
        header = next(csv.reader(fh))
    assert tuple(header[:len(ISSUE11_COLUMNS)]) == tuple(ISSUE11_COLUMNS)
    assert tuple(header) == TRUTH3D_COLUMNS and header[30:] == ["t_boot", "tension", "alpha_n", "alpha_e"]
    rows = np.loadtxt(tmp_path / "truth.csv", delimiter=",", skiprows=1)
    per_tick = v.n_sub // (every or v.n_sub)
    assert rows.shape == (ticks * per_tick, len(TRUTH3D_COLUMNS))
    col = {n: i for i, n in enumerate(TRUTH3D_COLUMNS)}
    dt_row = (every or v.n_sub) / cfg.world.plant_rate_hz
    assert np.diff(rows[:, col["t"]]) == pytest.approx(dt_row, rel=1e-9)
    assert rows[-1, col["p_d"]] == pytest.approx(-2.0, abs=1e-3)
    assert rows[:, col["thrust"]] == pytest.approx(0.7 * 9.8, rel=1e-3)
    assert rows[:, col["tension"]] == pytest.approx(0.2 * 9.8, rel=1e-3)
    assert np.array_equal(rows[0, 1:20], cfg.world.initial_state3d())  # the first row: the world's start


def test_truth_every_is_3d_only_and_must_divide_a_period():
    from slungload.io.config import ConfigError
    with pytest.raises(ConfigError, match="sitl.truth_every"):
        load_sitl("paper", {"sitl.truth_every": 2})
    cfg = config(**{"sitl.truth_every": 3})
    with pytest.raises(ConfigError, match="sitl.truth_every"):
        Vehicle(cfg.world, cfg.settings, RATE)


# --- the planar world keeps its interface ----------------------------------------------------------------------------

def test_a_planar_vehicle_exposes_the_3d_interface():
    cfg = load_sitl("paper", {"sitl.start": "airborne"})
    v = Vehicle(cfg.world, cfg.settings, RATE)
    v.tick()
    assert np.array_equal(v.state3d, frames.state3d_from_planar(v.state)) and v.yaw == 0.0
    xdd, zdd, tension = v.sensed()
    assert v.tension == pytest.approx(tension, rel=1e-12)
    assert v.specific_force_frd() == frames.specific_force_frd(xdd, zdd, v.state[4], cfg.world.plant.g)


@pytest.mark.parametrize("personality, name, axis, column, default", [
    ("px4", "MC_ROLL_P", 0, ap.AP_ATT_P, 6.5), ("px4", "MC_YAW_P", 2, ap.AP_ATT_P, 2.8),
    ("px4", "MC_YAWRATE_P", 2, ap.AP_RATE_P, 0.2), ("px4", "MC_RR_INT_LIM", 0, ap.AP_INT_LIM, 0.3),
    ("ardupilot", "ATC_ANG_RLL_P", 0, ap.AP_ATT_P, 4.5), ("ardupilot", "ATC_RAT_YAW_P", 2, ap.AP_RATE_P, 0.18),
    ("ardupilot", "ATC_RAT_YAW_FLTE", 2, ap.AP_FLTE, 2.5)])
def test_roll_and_yaw_parameters_have_their_real_names_and_defaults_and_are_written(personality, name, axis, column,
                                                                                    default):
    a = Autopilot(config(personality), RATE, [], lockstep=True)
    table = a.params.table
    _, prm = table.lookup(name, -1)
    assert prm.get() == pytest.approx(default)
    assert table.set(prm, default * 1.5) == ""
    expected = default * 1.5 / (a.settings.px4.mc_yaw_weight if name == "MC_YAW_P" else 1.0)
    assert a.vehicle.body.gains[axis, column] == pytest.approx(expected)


def test_set_attitude_target_messages_carry_all_three_body_rates():
    """Through the autopilot's dispatch: a SET_ATTITUDE_TARGET with a yaw rate only turns the vehicle."""
    a = Autopilot(config(), RATE, [], lockstep=True)
    v = a.vehicle
    engage(v)
    msg = m.MAVLink_set_attitude_target_message(0, 1, 1, RATES_ONLY, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.4,
                                                hover_command(v))
    for _ in range(int(RATE)):
        assert a.handle(None, msg)
        a.step()
    assert v.counters["setpoints_accepted"] == RATE and v.state3d[12] == pytest.approx(0.4, abs=0.02)
    assert v.yaw > 0.3


def test_actuator_torques_act_on_their_axes():
    """SET_ACTUATOR_CONTROL_TARGET in 3D: a small positive roll torque rolls right (wx > 0), yaw turns right."""
    for axis in (0, 2):
        v = vehicle()
        throttle = v.hover_throttle
        controls = [0.0, 0.0, 0.0, throttle]
        v.offer_actuator(controls)
        assert v.set_mode(v.pers.by_name("OFFBOARD"))[0]
        controls[axis] = 0.001
        for _ in range(int(0.2 * RATE)):
            assert v.offer_actuator(controls)[0] == "applied"
            v.tick()
        w = v.state3d[10:13]
        assert w[axis] > 0.0 and abs(w[1]) < 1e-9 and abs(w[2 - axis]) < 1e-9
        assert v.offer_actuator([0.0, 0.0, 1.5, throttle]) == ("rejected", "actuator setpoint out of range "
                                                                           "(roll 0, pitch 0, yaw 1.5, throttle "
                                                                           f"{throttle:g})")


def test_offboard_loss_holds_then_lands_in_3d_where_it_was():
    v = vehicle(**{"sitl.failsafe.hold_before_land_s": 1.0})
    engage(v)
    q = frames.quaternion_from_axis_angle((1.0, 0.0, 0.0), 0.05)
    fly_attitude(v, q, 1.5, thrust=hover_command(v, 0.05))  # drifting east, then the stream stops
    for _ in range(int(30 * RATE)):
        v.tick()
        if not v.armed:
            break
    texts = [t for _, t in v.events]
    assert "Failsafe: landing" in texts and v.landed and not v.crashed and not v.armed
    assert v.state3d[1] > 0.3  # it stopped and landed east of its start, not back at home


def test_a_3d_vehicle_reads_as_its_north_down_channel_to_the_planar_sensors():
    """`Vehicle.state` in the 3D world: the North-Down channel; in the plane, the planar state itself."""
    cfg = load_sitl("paper", {"world.model": "3d", "sitl.start": "airborne"})
    v = Vehicle(cfg.world, cfg.settings, RATE)
    assert v.state == pytest.approx(cfg.world.initial_state(), abs=1e-12)
    assert v.state == pytest.approx(frames.planar_from_state3d(v.state3d), abs=1e-12)


def test_the_tilt_limit_is_on_the_full_tilt():
    """limits.tilt_max 0.52 rad: a roll of 0.4 rad flies; a roll and a pitch of 0.4 rad each, a tilt of 0.56 rad,
    crash."""
    roll = frames.quaternion_from_axis_angle((1.0, 0.0, 0.0), 0.4)
    both = frames.quaternion_multiply(frames.quaternion_from_axis_angle((0.0, 1.0, 0.0), 0.4), roll)
    for q, crashes in ((roll, False), (both, True)):
        v = vehicle(**{"sitl.limits.tilt_max": 0.52})
        engage(v)
        for _ in range(int(1.0 * RATE)):
            v.offer_attitude(0, q, (0.0, 0.0, 0.0), hover_command(v, 0.56))
            v.tick()
            if v.crashed:
                break
        assert v.crashed == crashes, v.crash_reason
        if crashes:
            assert v.crash_reason.startswith("tilt") and "beyond limit 0.52" in v.crash_reason
        else:
            assert v.body.tilt() == pytest.approx(0.4, abs=0.02)


def test_a_cable_gone_slack_is_reported():
    """A 10 N push down on the vehicle: it falls faster than the payload and the cable would go slack."""
    v = vehicle(disturbance=[{"kind": "constant", "channel": "fz", "value": -10.0, "start": 0.2, "stop": 0.3}])
    engage(v)
    fly_attitude(v, (1.0, 0.0, 0.0, 0.0), 0.5)
    assert v.counters["slack_cable"] == 1
    assert any(t.startswith("Limit: cable slack") for _, t in v.events)


@pytest.mark.parametrize("personality, expected", [("px4", 2.5), ("ardupilot", 1.0)])
def test_a_rate_setpoint_beyond_the_rate_limit_is_flown_as_each_autopilot_does(personality, expected):
    """PX4's rate controller flies an offboard rate as it comes (MC_PITCHRATE_MAX limits only its attitude loop);
    ArduCopter limits it to ATC_RATE_P_MAX.  Neither refuses it."""
    # An inertia whose rate loop settles in 0.25 s (the paper's is 20 times larger and its torque too small).
    v = vehicle(personality, **{"sitl.px4.mc_pitchrate_max": 1.0, "sitl.ardupilot.atc_rate_p_max": 1.0,
                                "plant.J": [0.005, 0.005, 0.009], "plant.I_theta": 0.005})
    engage(v)
    for _ in range(int(0.25 * RATE)):
        assert v.offer_attitude(RATES_ONLY, (1.0, 0.0, 0.0, 0.0), (0.0, 2.5, 0.0), hover_command(v))[0] == "applied"
        v.tick()
    assert v.state3d[11] == pytest.approx(expected, rel=0.05)
