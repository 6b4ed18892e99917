"""What a standard client (MAVSDK, QGroundControl) needs of the SITL, deterministically: the status messages
(requested and streamed), the pre-arm health bit, position targets, PX4's hold after an automatic landing,
ArduCopter's arming in BRAKE, and the writable hover throttle.  tests/test_mavsdk.py flies MAVSDK itself."""

import math

import pytest

from sitl.config import load as load_sitl
from sitl.harness import start
from sitl.sensors import EARTH_RADIUS_M
from sitl.vehicle import Vehicle
from slungload.io.dialect import mavlink as m

RATE = 250.0
HOME = (47.397742, 8.545594, 488.0)


def vehicle(personality="px4", start_="landed", **over):
    cfg = load_sitl("paper", {"sitl.personality": personality, "sitl.start": start_, **over})
    return Vehicle(cfg.world, cfg.settings, RATE)


def ticks(v, seconds, until=None):
    for _ in range(int(round(seconds * RATE))):
        v.tick()
        if until is not None and until(v):
            return True
    return False


@pytest.fixture
def px4(tmp_path):
    c, p, _ = start(tmp_path, '[sitl]\npersonality = "px4"\nstart = "landed"\nlockstep_rate_hz = 500.0\n')
    try:
        c.wait_heartbeat()
        for mid in (32, 30, 31, 105, 250):  # the state set every step: one setpoint per state set
            assert c.set_interval(mid, 2000).result == m.MAV_RESULT_ACCEPTED
        c.wait("DEBUG_VECT")
        yield c
    finally:
        p.stop()
        c.close()


def request(c, msg_id, mtype):
    c.clear()
    ack = c.command(m.MAV_CMD_REQUEST_MESSAGE, msg_id)
    assert ack.result == m.MAV_RESULT_ACCEPTED, mtype
    return c.wait(mtype)


def test_status_messages_answer_requests_and_prearm_follows_the_warmup(px4):
    # Before the warm-up (lockstep: no setpoint yet, time stands still): no fix, arming would be refused.
    s = request(px4, m.MAVLINK_MSG_ID_SYS_STATUS, "SYS_STATUS")
    assert s.onboard_control_sensors_present & m.MAV_SYS_STATUS_PREARM_CHECK
    assert s.onboard_control_sensors_enabled & m.MAV_SYS_STATUS_PREARM_CHECK
    assert not s.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert not s.onboard_control_sensors_health & m.MAV_SYS_STATUS_SENSOR_GPS
    assert request(px4, m.MAVLINK_MSG_ID_GPS_RAW_INT, "GPS_RAW_INT").fix_type == m.GPS_FIX_TYPE_NO_FIX
    px4.lockstep(300)  # 0.6 s: the estimator is ready
    s = request(px4, m.MAVLINK_MSG_ID_SYS_STATUS, "SYS_STATUS")
    assert s.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert s.onboard_control_sensors_health & m.MAV_SYS_STATUS_SENSOR_GPS
    assert s.voltage_battery == 16800 and s.battery_remaining == 100
    g = request(px4, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "GLOBAL_POSITION_INT")
    assert (g.lat, g.lon) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7))
    assert g.alt == round((HOME[2] + 0.3) * 1000) and g.relative_alt == 0  # the vehicle 0.3 m above its payload
    gps = request(px4, m.MAVLINK_MSG_ID_GPS_RAW_INT, "GPS_RAW_INT")
    assert gps.fix_type == m.GPS_FIX_TYPE_3D_FIX and gps.lat == g.lat and gps.satellites_visible > 5
    h = request(px4, m.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION")
    assert (h.latitude, h.longitude) == (g.lat, g.lon) and h.z == pytest.approx(-0.3)
    assert px4.command(m.MAV_CMD_GET_HOME_POSITION).result == m.MAV_RESULT_ACCEPTED
    assert px4.wait("HOME_POSITION").latitude == g.lat
    e = request(px4, m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "EXTENDED_SYS_STATE")
    assert e.landed_state == m.MAV_LANDED_STATE_ON_GROUND and e.vtol_state == m.MAV_VTOL_STATE_MC
    b = request(px4, m.MAVLINK_MSG_ID_BATTERY_STATUS, "BATTERY_STATUS")
    assert b.voltages[:4] == [4200] * 4 and b.voltages[4] == 0xFFFF and b.battery_remaining == 100
    f = request(px4, m.MAVLINK_MSG_ID_FLIGHT_INFORMATION, "FLIGHT_INFORMATION")
    assert f.arming_time_utc == 0 and f.takeoff_time_utc == 0  # not armed
    # Streamed at boot too (PX4's rates): GLOBAL_POSITION_INT at 5 Hz.
    px4.clear()
    px4.lockstep(250)
    assert len(px4.all("GLOBAL_POSITION_INT")) in (2, 3)


def test_flat_earth_position_and_battery_drain_in_flight():
    v = vehicle()
    ticks(v, 0.6)
    assert v.arm(False)[0] and v.takeoff(2.5)[0]
    assert ticks(v, 20.0, until=lambda v: v.mode.name == "AUTO.LOITER")
    assert v.battery_remaining < 1.0 and v.current_a > 15.0  # about the hover current
    from sitl import sensors
    lat, lon, alt = sensors.geodetic(v.settings.home, 100.0, 50.0, -2.0)
    assert math.radians(lat - HOME[0]) * EARTH_RADIUS_M == pytest.approx(100.0)
    assert math.radians(lon - HOME[1]) * EARTH_RADIUS_M * math.cos(math.radians(HOME[0])) == pytest.approx(50.0)
    assert alt == pytest.approx(HOME[2] + 2.0)
    assert sensors.extended_sys_state(v).landed_state == m.MAV_LANDED_STATE_IN_AIR


def fly_target(v, frame=m.MAV_FRAME_LOCAL_NED, mask=0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), seconds=1.0):
    for _ in range(int(round(seconds * RATE))):
        status, why = v.offer_position_target(frame, mask, pos, vel)
        assert status == "applied", why
        v.tick()


VEL_ONLY = (m.POSITION_TARGET_TYPEMASK_X_IGNORE | m.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | m.POSITION_TARGET_TYPEMASK_Z_IGNORE)
POS_ONLY = (m.POSITION_TARGET_TYPEMASK_VX_IGNORE | m.POSITION_TARGET_TYPEMASK_VY_IGNORE
            | m.POSITION_TARGET_TYPEMASK_VZ_IGNORE)


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_position_targets_fly_velocity_and_position(personality):
    v = vehicle(personality, "airborne")
    engage = "OFFBOARD" if personality == "px4" else "GUIDED"
    z0 = float(v.state[2])
    # One setpoint, then the mode: PX4 >= 1.14 needs no longer stream.
    assert v.offer_position_target(m.MAV_FRAME_LOCAL_NED, VEL_ONLY, (0, 0, 0), (0.0, 0.0, 0.0))[0] in \
        ("applied", "ignored")
    assert v.set_mode(v.pers.by_name(engage))[0]
    fly_target(v, mask=VEL_ONLY, vel=(1.0, 0.0, 0.0), seconds=6.0)
    assert v.state[1] == pytest.approx(1.0, abs=0.05)  # north at 1 m/s
    assert v.state[2] == pytest.approx(z0, abs=0.1)  # vd = 0: the altitude kept
    fly_target(v, mask=POS_ONLY, pos=(2.0, 0.0, -3.0), seconds=12.0)
    assert v.state[0] == pytest.approx(2.0, abs=0.05) and v.state[2] == pytest.approx(3.0, abs=0.05)
    assert v.mode.name == engage
    # Refused: another frame, a non-finite value; they are rejected, not flown.
    assert v.offer_position_target(m.MAV_FRAME_BODY_NED, POS_ONLY, (0, 0, 0), (0, 0, 0))[0] == "rejected"
    assert v.offer_position_target(m.MAV_FRAME_LOCAL_NED, POS_ONLY, (math.nan, 0, 0), (0, 0, 0))[0] == "rejected"


def test_position_target_ticks_the_lockstep_clock(px4):
    px4.set_interval(m.MAVLINK_MSG_ID_SYSTEM_TIME, 1000)
    px4.clear()
    for _ in range(5):
        px4.send(m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0,
                                                                 0, 0, 0, 0, 0, 0, 0, 0))
        px4.wait_state_set()
    hb = px4.wait("SYSTEM_TIME", lambda s: s.time_boot_ms >= 10)
    assert hb.time_boot_ms == 10  # 5 periods of 2 ms


def test_px4_holds_after_an_automatic_landing_so_it_can_arm_again():
    v = vehicle()
    ticks(v, 0.6)
    assert v.arm(False)[0] and v.takeoff(2.0)[0]
    assert ticks(v, 20.0, until=lambda v: v.mode.name == "AUTO.LOITER")
    assert v.set_mode(v.pers.by_name("AUTO.LAND"))[0]
    assert ticks(v, 30.0, until=lambda v: not v.armed)
    assert v.mode.name == "AUTO.LOITER"
    assert v.arm(False) == (True, "")


def test_arducopter_refuses_arming_in_brake():
    v = vehicle("ardupilot")
    ticks(v, 0.6)
    assert v.set_mode(v.pers.by_name("BRAKE"))[0]
    assert v.arm(False) == (False, "Arm: BRAKE mode not armable")
    assert v.arm_refusal()  # SYS_STATUS's pre-arm check reports it


def fly_throttle(v, throttle, seconds=1.0):
    """OFFBOARD on an actuator stream at `throttle` from the held airborne start; the state after `seconds`."""
    assert v.offer_actuator([0, 0.0, 0, throttle])[0] == "ignored"  # one setpoint, then OFFBOARD
    assert v.set_mode(v.pers.by_name("OFFBOARD"))[0]
    for _ in range(int(seconds * RATE)):
        assert v.offer_actuator([0, 0.0, 0, throttle])[0] == "applied"
        v.tick()
    return v.state.copy()


@pytest.mark.parametrize("expo", [0.0, 0.4])
def test_hover_throttle_written_sets_the_motors(expo):
    """MPC_THR_HOVER written: the motors' full scale changes so the written throttle delivers the hover thrust,
    curve included: flying the written hover throttle is flying the old one."""
    over = {"sitl.motors.thrust_expo": expo}
    before = vehicle("px4", "airborne", **over)
    after = vehicle("px4", "airborne", **over)
    after.set_hover_throttle(0.5)
    assert after.hover_throttle == pytest.approx(0.5, rel=1e-12)
    assert after.plant.u1_max == after.norm.u1_max > after.hover_thrust
    a = fly_throttle(before, before.hover_throttle)
    b = fly_throttle(after, 0.5)
    assert b == pytest.approx(a, abs=1e-9)
    assert vehicle("ardupilot").hover_throttle == pytest.approx(0.343)


def test_hover_throttle_parameter_is_range_checked(px4):
    assert px4.set_param("MPC_THR_HOVER", 0.05).param_value == pytest.approx(0.343, rel=1e-6)
    assert px4.set_param("MPC_THR_HOVER", 0.45).param_value == pytest.approx(0.45, rel=1e-6)
    assert px4.param("MPC_THR_HOVER").param_value == pytest.approx(0.45, rel=1e-6)
