"""Protocol conformance of the SITL with a pymavlink client: heartbeat, parameters, commands, modes, streams."""

import math
import struct
import time

import pytest
from pymavlink import mavutil

from sitl.harness import start
from slungload.io.dialect import mavlink as m

PX4_LANDED = '[sitl]\npersonality = "px4"\nstart = "landed"\nlockstep_rate_hz = 500.0\nestimator_warmup_s = 0.5\n'
AP_LANDED = '[sitl]\npersonality = "ardupilot"\nstart = "landed"\nlockstep_rate_hz = 500.0\n'
STATE_IDS = (32, 30, 31, 105, 250)


def _client(tmp_path, sitl_section: str):
    c, p, _ = start(tmp_path, sitl_section)
    try:
        c.wait_heartbeat()
        yield c
    finally:
        p.stop()
        c.close()


@pytest.fixture
def px4(tmp_path):
    yield from _client(tmp_path, PX4_LANDED)


@pytest.fixture
def ap(tmp_path):
    yield from _client(tmp_path, AP_LANDED)


def every_step(c):
    for mid in STATE_IDS:
        assert c.set_interval(mid, 1000).result == m.MAV_RESULT_ACCEPTED
    c.wait("DEBUG_VECT")  # each stream is sent once at once when requested; PAYLOAD is the last of them
    c.clear()


def advance(c, n, pitch=0.0, throttle=0.0):
    """n lockstep steps (setpoints are the clock, whatever the mode); returns the last state set."""
    return c.lockstep(n, lambda _: (pitch, throttle))


def param_value(c, name):
    return c.param(name).param_value


def test_px4_heartbeat_and_version(px4):
    hb = px4.wait_heartbeat()
    assert hb.type == m.MAV_TYPE_QUADROTOR and hb.autopilot == m.MAV_AUTOPILOT_PX4
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER: main 4, sub 3
    assert mavutil.mode_string_v10(hb) == "LOITER"
    ack = px4.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    av = px4.wait("AUTOPILOT_VERSION")
    for cap in (m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET, m.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
        assert av.capabilities & cap
    assert ack.target_system == 255 and ack.target_component == 190


def test_ardupilot_heartbeat_no_streams_until_asked_and_request_data_stream(ap):
    hb = ap.wait_heartbeat()
    assert hb.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0  # STABILIZE
    assert mavutil.mode_string_v10(hb) == "STABILIZE"
    ap.pump(0.5)
    assert not ap.all("ATTITUDE") and not ap.all("LOCAL_POSITION_NED")
    ap.send(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_EXTRA1, 10, 1))
    att = ap.wait("ATTITUDE", timeout=10)  # sent at once, without waiting for the clock
    assert att.time_boot_ms == 0
    ap.wait("DEBUG_VECT", lambda d: d.name == "PAYLOAD")
    ap.pump(0.3)
    assert not ap.all("COMMAND_ACK")  # REQUEST_DATA_STREAM is not acknowledged
    av = ap.command(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert av.result == m.MAV_RESULT_ACCEPTED
    assert ap.wait("AUTOPILOT_VERSION").capabilities & m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT


def test_parameters_list_read_set(px4):
    px4.send(m.MAVLink_param_request_list_message(1, 1))
    first = px4.wait("PARAM_VALUE")
    n = first.param_count
    got = {first.param_index: first}
    while len(got) < n:
        v = px4.wait("PARAM_VALUE")
        got[v.param_index] = v
    assert sorted(got) == list(range(n))
    names = {v.param_id for v in got.values()}
    assert {"COM_OF_LOSS_T", "MPC_THR_HOVER", "MC_PITCH_P", "MC_PITCHRATE_P", "THR_MDL_FAC", "SIM_CNT_CRC"} <= names
    assert not any("BW" in name for name in names)  # a real autopilot has no bandwidth parameter
    # Hover throttle = plant hover thrust / u1_max (Table I: 0.7 * 9.8 / 20).
    assert param_value(px4, "MPC_THR_HOVER") == pytest.approx(0.343, rel=1e-6)
    # By index.
    idx = next(i for i, v in got.items() if v.param_id == "COM_OF_LOSS_T")
    px4.send(m.MAVLink_param_request_read_message(1, 1, b"", idx))
    assert px4.wait("PARAM_VALUE").param_id == "COM_OF_LOSS_T"
    # Set and read back; PX4 echoes the real index.
    echo = px4.set_param("COM_OF_LOSS_T", 2.5)
    assert echo.param_value == pytest.approx(2.5) and echo.param_index == idx
    assert param_value(px4, "COM_OF_LOSS_T") == pytest.approx(2.5)
    # Integers are bytewise on PX4.
    sysid = px4.param("MAV_SYS_ID")
    assert sysid.param_type == m.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    # Read-only, out of range and unknown: refused with the value in force, and a STATUSTEXT.
    px4.clear()
    assert px4.set_param("SIM_LS_RATE", 100.0).param_value == pytest.approx(500.0)
    assert "read-only" in px4.wait("STATUSTEXT").text
    assert px4.set_param("MPC_THR_HOVER", 0.9).param_value == pytest.approx(0.343, rel=1e-6)  # outside 0.1 .. 0.8
    assert px4.set_param("COM_OF_LOSS_T", -3.0).param_value == pytest.approx(2.5)
    px4.send(m.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, m.MAV_PARAM_TYPE_REAL32))
    assert "NO_SUCH_PARAM" in px4.wait("STATUSTEXT", lambda s: "NO_SUCH" in s.text).text
    cnt = px4.param("SIM_CNT_PARAM").param_value
    assert struct.unpack("<i", struct.pack("<f", cnt))[0] == 4


def test_ardupilot_params_float_integers_and_65535_echo(ap):
    assert ap.param("MOT_THST_HOVER").param_value == pytest.approx(0.343, rel=1e-6)
    assert ap.param("GUID_TIMEOUT").param_value == pytest.approx(3.0)
    opt = ap.param("GUID_OPTIONS")
    assert opt.param_type == m.MAV_PARAM_TYPE_INT32 and opt.param_value == 0.0
    echo = ap.set_param("GUID_OPTIONS", 8.0, m.MAV_PARAM_TYPE_INT32)
    assert echo.param_value == 8.0 and echo.param_index == 65535
    assert ap.param("GUID_OPTIONS").param_value == 8.0  # integer sent as a float value
    assert ap.set_param("GUID_OPTIONS", 8.5, m.MAV_PARAM_TYPE_INT32).param_value == 8.0  # not an integer: refused


def test_message_interval_and_unknown_id(px4):
    ack = px4.set_interval(m.MAVLINK_MSG_ID_ATTITUDE, 20000)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    px4.wait("ATTITUDE")
    assert px4.set_interval(9999, 20000).result == m.MAV_RESULT_DENIED
    px4.clear()
    ack = px4.command(m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    assert px4.wait("MESSAGE_INTERVAL").interval_us == 20000
    # Disable: no more ATTITUDE although the clock runs.
    assert px4.set_interval(m.MAVLINK_MSG_ID_ATTITUDE, -1).result == m.MAV_RESULT_ACCEPTED
    px4.set_interval(m.MAVLINK_MSG_ID_DEBUG_VECT, 2000)
    px4.clear()
    advance(px4, 30)
    assert not px4.all("ATTITUDE")


def test_streams_follow_sim_time_and_the_state_set_shares_one_timestamp(px4):
    every_step(px4)
    times = []
    for _ in range(5):
        px4.actuator(0.0, 0.0)
        st = px4.wait_state_set()
        t = {st["LOCAL_POSITION_NED"].time_boot_ms * 1000, st["ATTITUDE"].time_boot_ms * 1000,
             st["ATTITUDE_QUATERNION"].time_boot_ms * 1000, st["HIGHRES_IMU"].time_usec, st["DEBUG_VECT"].time_usec}
        assert len(t) == 1
        times.append(t.pop())
    assert [b - a for a, b in zip(times, times[1:])] == [2000] * 4  # one 500 Hz period per setpoint
    # On the ground: the payload angle is 0 and the tension unknown (NaN), the accelerometer reads -g.
    assert math.isnan(st["DEBUG_VECT"].z) and st["DEBUG_VECT"].x == 0.0
    assert st["HIGHRES_IMU"].zacc == pytest.approx(-9.8, rel=1e-6)
    assert st["LOCAL_POSITION_NED"].z == pytest.approx(-0.3)  # vehicle l above the payload on the ground


def test_timesync_and_system_time(px4):
    px4.send(m.MAVLink_timesync_message(0, 123456789))
    ts = px4.wait("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 == 0  # tc1 is our clock: 0 ns at boot, nothing stepped yet
    px4.set_interval(m.MAVLINK_MSG_ID_DEBUG_VECT, 2000)
    advance(px4, 10)
    px4.send(m.MAVLink_timesync_message(0, 42))
    ts = px4.wait("TIMESYNC", lambda t: t.ts1 == 42)
    assert ts.tc1 == 10 * 2_000_000  # 10 periods of 2 ms, in ns
    px4.clear()
    assert px4.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_SYSTEM_TIME).result == m.MAV_RESULT_ACCEPTED
    assert px4.wait("SYSTEM_TIME").time_boot_ms == 20


def test_targets_broadcast_and_unknown_command(px4):
    px4.clear()
    px4.send(m.MAVLink_command_long_message(7, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
    px4.send(m.MAVLink_command_long_message(1, 9, m.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
    ack = px4.command(m.MAV_CMD_REQUEST_MESSAGE, 148, target=(0, 0))  # broadcast is processed
    assert ack.result == m.MAV_RESULT_ACCEPTED
    px4.pump(0.3)
    assert not px4.all("COMMAND_ACK")  # the two mis-addressed ones got no ACK
    assert px4.command(31999, 1).result == m.MAV_RESULT_UNSUPPORTED
    assert px4.command(m.MAV_CMD_REQUEST_MESSAGE, 148, use_int=True).result == m.MAV_RESULT_ACCEPTED
    cnt = px4.param("SIM_CNT_TARGET").param_value
    assert struct.unpack("<i", struct.pack("<f", cnt))[0] == 2


def test_arming_prearm_warmup_force_and_disarm(px4):
    px4.clear()
    ack = px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == m.MAV_RESULT_TEMPORARILY_REJECTED  # PX4's answer to a denied arm
    assert "estimator" in px4.wait("STATUSTEXT", lambda s: "Arming" in s.text).text
    # Force-arm (21196) skips the pre-arm checks.
    assert px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == m.MAV_RESULT_ACCEPTED
    assert px4.wait_heartbeat(cond=lambda h: h.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
    assert px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == m.MAV_RESULT_ACCEPTED
    # After the warm-up (0.5 s of sim time = 250 periods), arming is allowed.
    px4.set_interval(m.MAVLINK_MSG_ID_DEBUG_VECT, 2000)
    advance(px4, 260)
    assert px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    assert px4.wait_heartbeat(cond=lambda h: h.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)


def refused(c, ack, text):
    """`ack` is ArduPilot's refusal (FAILED) and the STATUSTEXT that came with it starts with `text`."""
    assert ack.result == m.MAV_RESULT_FAILED
    said = c.wait("STATUSTEXT", lambda s: s.severity <= m.MAV_SEVERITY_WARNING)
    assert said.text.startswith(text), said.text


def arm(c, force=0):
    return c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, force)


def throttle_stick(c, pwm):
    """A ground station's RC_CHANNELS_OVERRIDE of the throttle (channel 3) only."""
    c.send(m.MAVLink_rc_channels_override_message(1, 1, 65535, 65535, pwm, 65535, 65535, 65535, 65535, 65535))


def test_ardupilot_refuses_position_modes_and_arming_until_the_estimator_is_ready(ap):
    ap.clear()
    assert ap.wait_heartbeat().custom_mode == 0  # boots in STABILIZE, disarmed
    for number in (4, 5):  # GUIDED, LOITER need a position
        refused(ap, ap.set_mode_ardupilot(number), f"Mode change to {'GUIDED' if number == 4 else 'LOITER'} failed:"
                " requires position")
    refused(ap, arm(ap), "Arm: AHRS not healthy")  # STABILIZE: no position needed, but no estimate at all yet
    assert ap.set_mode_ardupilot(9).result == m.MAV_RESULT_ACCEPTED  # LAND needs no position ...
    refused(ap, arm(ap), "Arm: LAND mode not armable")  # ... and is never armable
    every_step(ap)
    advance(ap, 260)  # past the 0.5 s warm-up
    assert ap.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED
    assert ap.wait_heartbeat(cond=lambda h: h.custom_mode == 4)


def test_ardupilot_arming_modes_throttle_stick_and_takeoff(ap):
    every_step(ap)
    advance(ap, 260)
    ap.clear()
    for number, name in ((17, "BRAKE"), (6, "RTL"), (9, "LAND")):
        assert ap.set_mode_ardupilot(number).result == m.MAV_RESULT_ACCEPTED
        refused(ap, arm(ap), f"Arm: {name} mode not armable")
    assert ap.set_mode_ardupilot(0).result == m.MAV_RESULT_ACCEPTED  # STABILIZE
    throttle_stick(ap, 1500)  # mid-stick: too high for a manual throttle, not above LOITER's deadband
    refused(ap, arm(ap), "Arm: Throttle too high")
    assert ap.set_mode_ardupilot(5).result == m.MAV_RESULT_ACCEPTED  # LOITER
    assert arm(ap).result == m.MAV_RESULT_ACCEPTED
    refused(ap, ap.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0),
            "Takeoff refused: not in GUIDED")
    assert ap.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == m.MAV_RESULT_ACCEPTED
    throttle_stick(ap, 1900)
    assert ap.set_mode_ardupilot(5).result == m.MAV_RESULT_ACCEPTED
    assert arm(ap).result == m.MAV_RESULT_FAILED  # full stick: a climb in LOITER (said once a second at most)
    throttle_stick(ap, 0)  # released: no RC input reads as the stick at its minimum
    assert ap.set_mode_ardupilot(0).result == m.MAV_RESULT_ACCEPTED
    assert arm(ap).result == m.MAV_RESULT_ACCEPTED  # STABILIZE with the stick low
    assert ap.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == m.MAV_RESULT_ACCEPTED
    assert ap.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED  # GUIDED
    refused(ap, ap.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0),
            "Takeoff refused: not armed")
    throttle_stick(ap, 1900)
    assert arm(ap).result == m.MAV_RESULT_ACCEPTED  # armed from a ground station in GUIDED: the stick is not read
    assert ap.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0).result == \
        m.MAV_RESULT_ACCEPTED
    st = advance(ap, 500)
    assert st["LOCAL_POSITION_NED"].z < -0.5  # climbing


def test_the_rc_override_lapses_after_three_seconds(ap):
    every_step(ap)
    advance(ap, 260)
    throttle_stick(ap, 1900)
    refused(ap, arm(ap), "Arm: Throttle too high")
    advance(ap, 1510)  # RC_OVERRIDE_TIME: 3 s without a new override
    assert arm(ap).result == m.MAV_RESULT_ACCEPTED


NAN, INF = math.nan, math.inf
OUT_OF_RANGE = [  # (command, params): each out of the range the SITL reads it in
    (m.MAV_CMD_COMPONENT_ARM_DISARM, (2,)), (m.MAV_CMD_COMPONENT_ARM_DISARM, (NAN,)),
    (m.MAV_CMD_COMPONENT_ARM_DISARM, (1, 5)), (m.MAV_CMD_DO_SET_MODE, (1, 1.5)), (m.MAV_CMD_DO_SET_MODE, (INF, 4)),
    (m.MAV_CMD_DO_SET_MODE, (1, 4, 300)), (m.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, INF)),
    (m.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -3)), (m.MAV_CMD_SET_MESSAGE_INTERVAL, (32, -2)),
    (m.MAV_CMD_SET_MESSAGE_INTERVAL, (NAN, 1000)), (m.MAV_CMD_REQUEST_MESSAGE, (-1,)),
    (m.MAV_CMD_REQUEST_MESSAGE, (2**24,)), (m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (0,)),
]


def test_command_parameters_out_of_range_are_denied_before_anything_happens(px4):
    px4.clear()
    ack = px4.command(m.MAV_CMD_GET_MESSAGE_INTERVAL, 70000)  # MESSAGE_INTERVAL.message_id is a uint16
    assert ack.result == m.MAV_RESULT_DENIED
    said = px4.wait_text(lambda t: "GET_MESSAGE_INTERVAL" in t)
    assert said == "MAV_CMD_GET_MESSAGE_INTERVAL: param1 (message id) 70000 outside [0, 65535]"
    for cmd, params in OUT_OF_RANGE:
        assert px4.command(cmd, *params).result == m.MAV_RESULT_DENIED, (cmd, params)
    assert px4.command(m.MAV_CMD_REQUEST_MESSAGE, 2**24, use_int=True).result == m.MAV_RESULT_DENIED
    assert int_param(px4, "SIM_CNT_BAD_CMD") == len(OUT_OF_RANGE) + 2
    assert px4.command(m.MAV_CMD_GET_MESSAGE_INTERVAL, 32).result == m.MAV_RESULT_ACCEPTED
    assert px4.wait("MESSAGE_INTERVAL").message_id == 32  # the only one: nothing was sent for the denied ones
    assert not px4.all("MESSAGE_INTERVAL") and not px4.all("AUTOPILOT_VERSION")
    assert px4.wait_heartbeat().custom_mode == (4 << 16) | (3 << 24) and int_param(px4, "SIM_CNT_INTERNAL") == 0


def test_ardupilot_ignores_the_parameters_it_does_not_read(ap):
    assert ap.command(m.MAV_CMD_DO_SET_MODE, 1, 9, NAN).result == m.MAV_RESULT_ACCEPTED  # LAND; param3 unused
    assert ap.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 2989).result == m.MAV_RESULT_ACCEPTED  # its force value
    assert ap.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 + 1).result == m.MAV_RESULT_DENIED


def int_param(c, name):
    """An integer parameter as PX4 sends it (bytewise) or ArduPilot (cast to float)."""
    v = c.param(name).param_value
    return struct.unpack("<i", struct.pack("<f", v))[0] if c.wait_heartbeat().autopilot == m.MAV_AUTOPILOT_PX4 \
        else int(v)


def test_offboard_needs_one_setpoint_newer_than_com_of_loss_t(px4):
    """PX4 >= 1.14 (commander's offboard check): one valid setpoint newer than COM_OF_LOSS_T, no stream length."""
    px4.clear()
    assert px4.set_mode_px4(6).result == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Offboard" in px4.wait("STATUSTEXT", lambda s: "Offboard" in s.text).text
    px4.set_interval(m.MAVLINK_MSG_ID_DEBUG_VECT, 2000)
    advance(px4, 1)  # one setpoint
    assert px4.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    hb = px4.wait_heartbeat(cond=lambda h: h.custom_mode == 6 << 16)
    assert mavutil.mode_string_v10(hb) == "OFFBOARD"
    assert px4.set_mode_px4(4, 3).result == m.MAV_RESULT_ACCEPTED  # AUTO.LOITER
    # 1.02 s of rejected setpoints (throttle out of range: they tick the clock, they are not valid): the last
    # valid one is older than COM_OF_LOSS_T (1 s).
    advance(px4, 510, throttle=2.0)
    assert px4.set_mode_px4(6).result == m.MAV_RESULT_TEMPORARILY_REJECTED
    advance(px4, 1)
    assert px4.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    # Other modes by number; unsupported ones are denied.
    assert px4.set_mode_px4(4, 6).result == m.MAV_RESULT_ACCEPTED  # AUTO.LAND
    assert px4.set_mode_px4(1).result == m.MAV_RESULT_DENIED  # MANUAL: not in this SITL (no RC)


def test_ardupilot_modes_set_mode_message_and_legacy_ack(ap):
    every_step(ap)
    advance(ap, 260)  # the estimator ready: GUIDED needs a position
    assert ap.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED  # GUIDED
    assert ap.wait_heartbeat(cond=lambda h: h.custom_mode == 4)
    ap.clear()
    ap.send(m.MAVLink_set_mode_message(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5))  # LOITER, as MAVProxy does
    ack = ap.wait("COMMAND_ACK")
    assert ack.command == m.MAVLINK_MSG_ID_SET_MODE and ack.result == m.MAV_RESULT_ACCEPTED
    hb = ap.wait_heartbeat(cond=lambda h: h.custom_mode == 5)
    assert mavutil.mode_string_v10(hb) == "LOITER"
    assert ap.set_mode_ardupilot(16).result == m.MAV_RESULT_FAILED  # POSHOLD: not in this SITL
    assert ap.set_mode_ardupilot(17).result == m.MAV_RESULT_ACCEPTED  # BRAKE


def test_mission_list_is_empty_for_ground_stations(px4):
    px4.send(m.MAVLink_mission_request_list_message(1, 1, 0))
    assert px4.wait("MISSION_COUNT").count == 0


@pytest.mark.parametrize("personality,mode", [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_a_pymavlink_ground_station_connects_downloads_sets_changes_mode_and_arms(tmp_path, personality, mode):
    from sitl.harness import SitlProcess, write_config

    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = gcs.port.getsockname()[1]
    cfg = write_config(tmp_path / "s.toml", sitl=f'[sitl]\npersonality = "{personality}"\nestimator_warmup_s = 0\n')
    with SitlProcess(["--config", cfg, "--mavlink", f"udpout:127.0.0.1:{port}"]):
        try:
            hb = gcs.wait_heartbeat(timeout=20)
            assert hb is not None and gcs.target_system == 1
            gcs.param_fetch_all()
            deadline = time.monotonic() + 20
            while len(downloaded(gcs)) < announced(gcs):
                assert time.monotonic() < deadline, "parameter download incomplete"
                gcs.recv_match(blocking=True, timeout=0.5)
            name = "COM_OF_LOSS_T" if personality == "px4" else "GUID_TIMEOUT"
            gcs.param_set_send(name, 2.0)
            v = gcs.recv_match(type="PARAM_VALUE", condition=f"PARAM_VALUE.param_id=='{name}'", blocking=True,
                               timeout=10)
            assert v is not None and v.param_value == pytest.approx(2.0)
            gcs.set_mode(mode)  # by name, as MAVProxy does
            deadline = time.monotonic() + 20
            while gcs.flightmode != mode:
                assert time.monotonic() < deadline, f"still in {gcs.flightmode}"
                gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            gcs.arducopter_arm()
            gcs.motors_armed_wait()  # returns once a heartbeat says armed
            assert gcs.motors_armed()
        finally:
            gcs.close()


def downloaded(gcs):
    state = gcs.param_state.get((1, 1))
    return state.params if state is not None else {}


def announced(gcs):
    """param_count as the vehicle announced it (every PARAM_VALUE carries it); large until one came."""
    pv = gcs.messages.get("PARAM_VALUE")
    return pv.param_count if pv is not None else 10**6


# --- the sensor model, in process (sitl/sensors.py is pure) --------------------------------------------------------

def test_state_messages_report_the_measurement_in_ned_and_frd():
    import numpy as np

    import dataclasses

    from sitl.sensors import Sensors, StateMessages
    from slungload import frames
    from slungload.io.schema import Noise, PayloadSensor

    state = (1.5, 0.4, 2.0, -0.3, 0.1, -0.2, 0.05, 0.3)  # paper frame: 2 m up, sinking, nose down, payload behind
    msgs = StateMessages()
    meas = Sensors(Noise(), PayloadSensor(), 500.0, 9.81).sample(0, np.array(state), 9.81 * math.tan(0.1), 0.0, 4.2)
    msgs.fill(dataclasses.replace(meas, t_pos_us=1_000_000, t_att_us=1_234_567, t_pay_us=1_100_000))
    lp, att, attq, imu, pv = (msgs.by_stream[k][0] for k in ("local_position_ned", "attitude", "attitude_quaternion",
                                                              "highres_imu", "payload"))
    # Each message carries its source's sample time.
    assert (lp.time_boot_ms, att.time_boot_ms, attq.time_boot_ms, imu.time_usec, pv.time_usec) == \
        (1000, 1234, 1234, 1_234_567, 1_100_000)
    assert (lp.z, lp.vz, att.pitch, pv.x) == (-2.0, 0.3, -0.1, -0.05)  # by hand: z down, nose down = pitch < 0
    back = frames.state_from_mavlink(lp.x, lp.vx, lp.z, lp.vz, att.pitch, att.pitchspeed, pv.x, pv.y)
    np.testing.assert_array_equal(back, state)
    assert frames.pitch_from_quaternion((attq.q1, attq.q2, attq.q3, attq.q4)) == pytest.approx(-0.1)
    assert attq.pitchspeed == att.pitchspeed == imu.ygyro == 0.2
    # Hovering tilted, accelerating forward at g tan(theta): the accelerometer reads the thrust axis only.
    assert (imu.xacc, imu.yacc, imu.zacc) == pytest.approx((0.0, 0.0, -9.81 / math.cos(0.1)), abs=1e-12)
    assert imu.pressure_alt == 2.0 and imu.abs_pressure < 1013.25 and pv.z == 4.2


def test_sensors_add_seeded_noise_and_delay_whole_periods():
    import numpy as np

    from slungload.io.schema import Noise, PayloadSensor
    from sitl.sensors import Sensors

    def run(noise, n=6, payload=PayloadSensor()):
        s = Sensors(noise, payload, rate_hz=500.0, g=9.81)
        return [s.sample(k * 2000, np.full(8, float(k)), 10.0 * k, 0.0, 1.0) for k in range(n)]

    clean = run(Noise())
    assert [m.t_att_us for m in clean] == [k * 2000 for k in range(6)]
    assert (clean[3].pos, clean[3].vel) == ((3.0, 0.0, -3.0), (3.0, 0.0, -3.0))  # NED: z down = -z
    assert [m.t_pos_us for m in clean] == [m.t_pay_us for m in clean] == [m.t_att_us for m in clean]
    # Each source its own latency, in whole periods at 500 Hz; the first samples repeat the oldest one.
    late = run(Noise(position_delay_s=0.004, attitude_delay_s=0.002), payload=PayloadSensor(delay_s=0.006))
    assert [m.t_pos_us for m in late] == [0, 0, 0, 2000, 4000, 6000]
    assert [m.t_att_us for m in late] == [0, 0, 2000, 4000, 6000, 8000]
    assert [m.t_pay_us for m in late] == [0, 0, 0, 0, 2000, 4000]
    # NED: x north = 3, vz down = -zd; pitch = -theta; the payload angle = -alpha.
    assert (late[5].pos[0], late[5].vel[2]) == (3.0, -3.0) and (late[5].euler[1], late[5].rates[1]) == (-4.0, -4.0)
    assert late[5].payload[:2] == (-2.0, -2.0)
    noisy, again = run(Noise(seed=3, position=0.1)), run(Noise(seed=3, position=0.1))
    assert [m.pos for m in noisy] == [m.pos for m in again] != [m.pos for m in clean]  # seeded
    assert [(m.vel, m.euler, m.accel) for m in noisy] == [(m.vel, m.euler, m.accel) for m in clean]  # position only
