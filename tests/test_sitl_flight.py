"""Lockstep flights against the SITL process: determinism, the held airborne start, failsafes, takeoff and land,
crash and limit detection, attitude tracking, and bad setpoints."""

import math
import struct

import numpy as np
import pytest

from sitl.harness import start
from sitl.log import TRUTH_COLUMNS
from slungload import frames
from slungload.contract import Normalization
from slungload.io.dialect import mavlink as m
from slungload.params import TABLE_I
from sitl.config import load as load_sitl

STATE_IDS = (32, 30, 31, 105, 250)
NORM = Normalization(u1_max=20.0, tau_max=1.0)
HOVER = TABLE_I.hover_thrust
COL = {n: i for i, n in enumerate(TRUTH_COLUMNS)}


def airborne(personality="px4", rate=250.0, extra=""):
    return (f'[sitl]\npersonality = "{personality}"\nstart = "airborne"\nlockstep_rate_hz = {rate}\n'
            f'estimator_warmup_s = 0.1\n{extra}')


def every_step(c):
    for mid in STATE_IDS:
        assert c.set_interval(mid, 1000).result == m.MAV_RESULT_ACCEPTED
    c.wait("DEBUG_VECT")  # each stream is sent once at once when requested; PAYLOAD is the last of them
    c.clear()


def state_of(st):
    lp, att, pv = st["LOCAL_POSITION_NED"], st["ATTITUDE"], st["DEBUG_VECT"]
    return frames.state_from_mavlink(lp.x, lp.vx, lp.z, lp.vz, att.pitch, att.pitchspeed, pv.x, pv.y)


def hover_law(z_ref=2.0, x_ref=0.0):
    """A deterministic stabilizing PD law through the contract: (pitch control, throttle) from a state set."""
    def law(st):
        if not st:
            return 0.0, NORM.throttle(HOVER)
        x, xd, z, zd, th, thd, al, ald = state_of(st)
        th_des = max(-0.3, min(0.3, 0.3 * (x_ref - x) - 0.6 * xd))
        tau = TABLE_I.I_theta * 30.0 * (6.0 * (th_des - th) - thd)
        u1 = (HOVER + 0.7 * (4.0 * (z_ref - z) - 4.0 * zd)) / math.cos(th)
        return NORM.pitch_control(tau), NORM.throttle(u1)
    return law


def engage_px4(c, law, rate):
    """Stream setpoints > 1 s (the world held), then OFFBOARD."""
    c.lockstep(int(1.1 * rate), law)
    assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED


def int_param(c, name):
    return struct.unpack("<i", struct.pack("<f", c.param(name).param_value))[0]


def mode_now(c):
    """The heartbeat of now (asked for), leaving the other received messages in the inbox."""
    c.pump()
    c.inbox = [x for x in c.inbox if x.get_type() not in ("HEARTBEAT", "COMMAND_ACK")]
    assert c.command(m.MAV_CMD_REQUEST_MESSAGE, 0).result == m.MAV_RESULT_ACCEPTED
    return c.wait("HEARTBEAT")


@pytest.fixture
def run(tmp_path):
    """Start a SITL; every process started is stopped by pid on the way out."""
    procs = []

    def _run(sitl, base="paper", extra=(), sub=None, log=False):
        d = tmp_path / (sub or f"run{len(procs)}")
        d.mkdir()
        c, p, log_dir = start(d, sitl, base=base, extra=extra, log=log)
        procs.append((c, p))
        c.wait_heartbeat()
        return c, p, log_dir

    try:
        yield _run
    finally:
        for c, p in procs:
            p.stop()
            c.close()


def fly_logged(run, sub):
    c, p, log = run(airborne(extra="[sitl.noise]\nseed = 7\nposition = 0.001\nattitude = 0.001\n"), sub=sub, log=True)
    every_step(c)
    law = hover_law(z_ref=2.1)
    engage_px4(c, law, 250)
    c.lockstep(400, law)
    assert p.stop() == 0
    return (log / "truth.csv").read_bytes()


def test_lockstep_is_deterministic(run):
    a = fly_logged(run, "a")
    b = fly_logged(run, "b")
    assert a == b
    assert a.count(b"\n") == 1 + 400  # header + one row per period flown after engagement


def test_airborne_start_holds_the_world_until_offboard(run):
    c, p, log = run(airborne(), log=True)
    every_step(c)
    s0 = load_sitl("paper").world.initial_state()
    law = hover_law()
    first = c.lockstep(1, law)
    held = c.lockstep(200, law)  # setpoints in AUTO.LOITER: ignored, the autopilot clock runs, the world does not
    assert held["DEBUG_VECT"].time_usec == first["DEBUG_VECT"].time_usec + 200 * 4000
    np.testing.assert_allclose(state_of(held), s0, atol=1e-6)
    assert int_param(c, "SIM_CNT_SP_IGN") == 201
    engage_px4(c, law, 250)
    c.lockstep(50, law)
    assert p.stop() == 0
    log = np.loadtxt(log / "truth.csv", delimiter=",", skiprows=1)
    assert log[0, COL["t"]] == 0.0 and log[0, COL["t_boot"]] > 1.0  # world time starts at engagement
    np.testing.assert_array_equal(log[0, 1:9], s0)  # from the exact initial state
    np.testing.assert_allclose(np.diff(log[:, 0]), 0.004, atol=1e-12)


def test_px4_offboard_loss_holds_then_lands(run):
    c, p, _ = run(airborne())
    every_step(c)
    c.set_param("COM_OF_LOSS_T", 0.5)
    c.set_param("COM_FAIL_ACT_T", 1.0)
    law = hover_law()
    engage_px4(c, law, 250)
    c.lockstep(50, law)
    # The valid stream stops; rejected (NaN) setpoints still tick the lockstep clock.
    nan = lambda st: (math.nan, math.nan)  # noqa: E731
    c.lockstep(120, nan)  # 0.48 s < COM_OF_LOSS_T
    assert mode_now(c).custom_mode == 6 << 16
    c.lockstep(10, nan)
    assert mode_now(c).custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER
    st = c.lockstep(230, nan)  # 0.92 s of hold < COM_FAIL_ACT_T
    assert st["LOCAL_POSITION_NED"].z < -1.0  # held in the air (the last setpoint flew 0.5 s open loop)
    c.lockstep(30, nan)
    assert mode_now(c).custom_mode == (4 << 16) | (6 << 24)  # AUTO.LAND
    c.lockstep(250 * 8, nan)  # descend at MPC_LAND_SPEED, touch down, disarm after COM_DISARM_LAND
    hb = mode_now(c)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert any(s.text.startswith("Failsafe: offboard lost") for s in c.all("STATUSTEXT"))
    assert int_param(c, "SIM_CNT_SP_REJ") >= 2000


def test_ardupilot_guided_keeps_the_last_command_then_levels(run):
    c, p, _ = run(airborne("ardupilot"))
    every_step(c)
    assert c.set_param("GUID_OPTIONS", 8.0, m.MAV_PARAM_TYPE_INT32).param_value == 8.0
    c.set_param("GUID_TIMEOUT", 1.0)
    assert c.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED
    q = frames.quaternion_from_pitch(-0.05)  # 0.05 rad nose down
    hover = NORM.throttle(HOVER)
    for _ in range(125):
        c.attitude(q, hover)
        st = c.wait_state_set()
    assert st["ATTITUDE"].pitch == pytest.approx(-0.05, abs=5e-3)
    bad_q = (math.nan, 0.0, 0.0, 0.0)
    for _ in range(200):  # 0.8 s < GUID_TIMEOUT: the last valid command holds
        c.attitude(bad_q, hover)
        st = c.wait_state_set()
    assert st["ATTITUDE"].pitch == pytest.approx(-0.05, abs=5e-3)
    for _ in range(300):
        c.attitude(bad_q, hover)
        st = c.wait_state_set()
    assert abs(st["ATTITUDE"].pitch) < 5e-3  # levelled
    vz = st["LOCAL_POSITION_NED"].vz
    assert abs(vz) < 0.1  # climb rate held at 0
    assert mode_now(c).custom_mode == 4  # still GUIDED, as ArduCopter does
    assert int_param_ap(c, "SIM_CNT_SP_REJ") == 500


def int_param_ap(c, name):
    return int(c.param(name).param_value)


def test_px4_takeoff_hold_land_disarm(run):
    c, p, _ = run('[sitl]\npersonality = "px4"\nstart = "landed"\nlockstep_rate_hz = 250.0\n'
                  'estimator_warmup_s = 0.1\n')
    every_step(c)
    idle = lambda st: (0.0, 0.0)  # noqa: E731
    c.lockstep(30, idle)
    assert c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    assert c.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == \
        m.MAV_RESULT_ACCEPTED
    st = c.lockstep(250 * 6, idle)
    assert st["LOCAL_POSITION_NED"].z == pytest.approx(-2.5, abs=0.05)  # MIS_TAKEOFF_ALT
    assert mode_now(c).custom_mode == (4 << 16) | (3 << 24)  # takeoff done: AUTO.LOITER
    assert c.command(m.MAV_CMD_NAV_LAND).result == m.MAV_RESULT_ACCEPTED
    st = c.lockstep(250 * 9, idle)
    assert st["LOCAL_POSITION_NED"].z == pytest.approx(-0.3)  # on the ground
    landed = c.wait("STATUSTEXT", lambda s: s.text.startswith("Landed"))
    assert float(landed.text.split("at ")[1].split()[0]) <= 0.55  # touched down at MPC_LAND_SPEED
    hb = mode_now(c)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED  # disarmed after landing


def test_hard_touchdown_is_a_crash(run):
    c, p, _ = run(airborne())
    every_step(c)
    engage_px4(c, hover_law(), 250)
    c.clear()
    c.lockstep(300, lambda st: (0.0, 0.0))  # motors off from 2 m
    crash = c.wait("STATUSTEXT", lambda s: s.text.startswith("Crash"))
    assert "hard touchdown" in crash.text and crash.severity == m.MAV_SEVERITY_EMERGENCY
    hb = mode_now(c)
    assert hb.system_status == m.MAV_STATE_EMERGENCY and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result != m.MAV_RESULT_ACCEPTED


def test_tilt_limit_and_slack_cable_are_reported(run):
    c, p, _ = run(airborne(extra="[sitl.limits]\ntension_min = 1.0\n"))
    every_step(c)
    law = hover_law()
    engage_px4(c, law, 250)
    c.clear()
    c.lockstep(5, lambda st: (0.0, 0.0))  # thrust off: the cable carries (almost) nothing
    slack = c.wait("STATUSTEXT", lambda s: "slack" in s.text)
    assert slack.severity == m.MAV_SEVERITY_CRITICAL
    c.lockstep(250, lambda st: (-1.0, NORM.throttle(HOVER)))  # full nose-down moment: flips
    assert "tilt" in c.wait("STATUSTEXT", lambda s: s.text.startswith("Crash")).text
    assert int_param(c, "SIM_CNT_SLACK") >= 1


def test_attitude_and_rate_setpoints_are_tracked(run):
    c, p, _ = run(airborne())
    every_step(c)
    hover = NORM.throttle(HOVER)
    q = frames.quaternion_from_pitch(0.1)  # 0.1 rad nose up
    for _ in range(int(1.1 * 250)):
        c.attitude(q, hover)
        c.wait_state_set()
    assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    for _ in range(250):
        c.attitude(q, hover)
        st = c.wait_state_set()
    assert st["ATTITUDE"].pitch == pytest.approx(0.1, abs=2e-3)
    assert st["ATTITUDE_QUATERNION"].q3 == pytest.approx(math.sin(0.05), abs=2e-3)
    for _ in range(500):  # body rate + thrust: attitude ignored; PX4's rate integrator settles in about 2 s
        c.attitude((1, 0, 0, 0), hover, type_mask=0b10000101, pitch_rate=-0.2)
        st = c.wait_state_set()
    assert st["ATTITUDE"].pitchspeed == pytest.approx(-0.2, abs=2e-3)


def test_bad_setpoints_are_rejected_and_the_last_valid_one_kept(run):
    c, p, log = run(airborne(), log=True)
    every_step(c)
    law = hover_law()
    engage_px4(c, law, 250)
    c.lockstep(20, law)
    good = law(c.lockstep(1, law))
    c.actuator(*good)
    c.wait_state_set()
    c.clear()
    bad = [(math.nan, 0.3), (0.0, math.inf), (0.0, 1.5), (-2.0, 0.3)]
    for pitch, thr in bad:
        c.actuator(pitch, thr)
        c.wait_state_set()
    c.attitude((math.nan, 0, 0, 0), 0.3)
    c.wait_state_set()
    c.attitude((1, 0, 0, 0), math.nan)
    c.wait_state_set()
    assert int_param(c, "SIM_CNT_SP_REJ") == 6
    assert c.wait("STATUSTEXT", lambda s: "not finite" in s.text).severity == m.MAV_SEVERITY_WARNING
    assert p.stop() == 0
    rows = np.loadtxt(log / "truth.csv", delimiter=",", skiprows=1)[-6:]
    # The six rejected setpoints each ticked the clock with the last valid command still applied.
    f32 = lambda v: float(np.float32(v))  # noqa: E731  (MAVLink carries float32)
    np.testing.assert_allclose(rows[:, COL["u1"]], NORM.thrust(f32(good[1])), rtol=0, atol=1e-12)
    np.testing.assert_allclose(rows[:, COL["tau"]], NORM.torque(f32(good[0])), rtol=0, atol=1e-12)
    assert np.all(np.isfinite(rows))


def test_malformed_crc_unknown_and_wrong_target_input_is_counted(run):
    c, p, _ = run(airborne())
    every_step(c)
    sitl_addr = next(iter(c.link.conn.clients))
    sock = c.link.conn.port
    good = bytearray(c.link.pack(m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    bad = bytearray(good)
    bad[-2] ^= 0x55
    sock.sendto(bytes(bad), sitl_addr)
    sock.sendto(b"\x01\x02garbage\x00", sitl_addr)
    unknown = bytearray(good)
    unknown[7:10] = (0x10, 0x27, 0x00)  # message id 10000: no dialect has it
    sock.sendto(bytes(unknown), sitl_addr)
    sock.sendto(bytes(good[:9]), sitl_addr)
    c.actuator(0.0, 0.3, target=(9, 1))  # another vehicle's setpoint: ignored, and not a tick
    c.pump(0.2)
    assert int_param(c, "SIM_CNT_CRC") == 1
    assert int_param(c, "SIM_CNT_FRAME") == 2  # the garbage and the truncated frame
    assert int_param(c, "SIM_CNT_UNKMSG") == 1
    assert int_param(c, "SIM_CNT_TARGET") == 1
    st = c.lockstep(1, hover_law())
    assert st["DEBUG_VECT"].time_usec == 4000  # only our own setpoint advanced the clock


def test_ardupilot_default_guid_options_take_thrust_as_climb_rate(run):
    c, p, _ = run(airborne("ardupilot"))
    every_step(c)
    assert c.param("GUID_OPTIONS").param_value == 0.0  # ArduPilot's default: bit 3 clear
    assert c.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED
    level = (1.0, 0.0, 0.0, 0.0)
    for _ in range(500):  # 2 s at thrust 0.75: half of WPNAV_SPEED_UP (2.5 m/s) up
        c.attitude(level, 0.75)
        st = c.wait_state_set()
    assert st["LOCAL_POSITION_NED"].vz == pytest.approx(-1.25, abs=0.05)
    for _ in range(500):
        c.attitude(level, 0.5)  # 0.5: hold the climb rate at zero
        st = c.wait_state_set()
    assert st["LOCAL_POSITION_NED"].vz == pytest.approx(0.0, abs=0.05)


def test_held_state_set_maps_every_state_through_the_frames(tmp_path):
    from sitl.harness import Client, SitlProcess, write_config

    s = [0.5, 0.2, 2.0, -0.1, 0.05, 0.3, 0.1, -0.2]  # paper frame: nose down, payload trailing toward -x
    cfg = tmp_path / "s.toml"
    write_config(cfg, sitl=airborne(), overrides={"initial.mode": "state", "initial.state": s})
    c = Client("udpin:127.0.0.1:0")
    with SitlProcess(["--config", str(cfg), "--mavlink", f"udpout:127.0.0.1:{c.port}"]) as p:
        c.proc = p
        try:
            c.wait_heartbeat()
            every_step(c)
            st = c.lockstep(3, lambda _: (0.0, 0.3))  # held: the world does not move
        finally:
            c.close()
    lp, att, attq, imu, pv = (st[k] for k in ("LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION",
                                               "HIGHRES_IMU", "DEBUG_VECT"))
    f32 = lambda v: pytest.approx(v, abs=1e-6)  # noqa: E731
    assert (lp.x, lp.vx, lp.z, lp.vz, lp.y, lp.vy) == (f32(0.5), f32(0.2), f32(-2.0), f32(0.1), 0.0, 0.0)
    assert (att.pitch, att.pitchspeed, att.roll, att.yaw) == (f32(-0.05), f32(-0.3), 0.0, 0.0)
    assert (attq.q1, attq.q3) == (f32(math.cos(-0.025)), f32(math.sin(-0.025)))
    assert imu.ygyro == f32(-0.3)
    assert (pv.name, pv.x, pv.y) == ("PAYLOAD", f32(-0.1), f32(0.2))  # the contract: NED angle = -alpha
    # Held in the air under the thrust that holds altitude: the cable carries about the payload's weight and the
    # accelerometer reads upward specific force (negative z in FRD), not free fall.
    assert 0.5 * 0.2 * 9.8 < pv.z < 2.0 * 0.2 * 9.8
    assert imu.zacc < -5.0
