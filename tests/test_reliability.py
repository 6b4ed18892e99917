"""Issue 12's reliability, bounded: the setpoint-loss rules of each personality (in process, on the
autopilot's clock), the companion fuzzed (benchmarks/fuzz.py), companions SIGKILLed with the failsafe timed
(benchmarks/kill_failsafe.py) and a bounded soak: the companion's memory must not grow with the flight (benchmarks/soak.py).

The vehicle tests step a `sitl.vehicle.Vehicle` tick by tick: a setpoint loss is the setpoints stopping
while the clock runs, so every time asserted is a whole number of periods, exact."""

import pytest

from benchmarks import kill_failsafe, soak
from benchmarks.fuzz import fuzz_companion
from sitl.autopilot import Autopilot
from sitl.config import load as load_sitl
from sitl.parameters import encode
from sitl.vehicle import Vehicle
from slungload.io.dialect import mavlink as m

RATE = 100.0
DT = 1.0 / RATE


def config(personality, start="airborne", **over):
    return load_sitl("paper", {"sitl.personality": personality, "sitl.start": start, **over})


def vehicle(personality, **over):
    cfg = config(personality, **over)
    return Vehicle(cfg.world, cfg.settings, RATE)


def hover(v):
    """A level attitude target that holds the altitude: PX4 the hover thrust; ArduPilot thrust 0.5 = climb 0."""
    v.offer_attitude(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), v.hover_throttle if v.pers.name == "px4" else 0.5)


def engaged(personality, seconds=1.0, thrust=None, **over):
    """A vehicle engaged (OFFBOARD / GUIDED) from the airborne start and fed a setpoint a tick for `seconds`."""
    v = vehicle(personality, **over)
    hover(v)
    assert v.set_mode(v.pers.by_name("OFFBOARD" if personality == "px4" else "GUIDED"))[0]
    for _ in range(int(round(seconds * RATE))):
        if thrust is None:
            hover(v)
        else:
            v.offer_attitude(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), thrust)
        v.tick()
    return v


def ticks(v, seconds):
    for _ in range(int(round(seconds * RATE))):
        v.tick()


def texts(v):
    return [text for _, text in v.events]


# --- PX4: COM_OF_LOSS_T, then COM_OBL_RC_ACT -------------------------------------------------------------------

@pytest.mark.parametrize("action,mode_after_hold,final_mode", [
    (0, "AUTO.LOITER", "AUTO.LOITER"),  # position mode: no RC, falls back to hold, and stays
    (1, "AUTO.LOITER", "AUTO.LOITER"),  # altitude mode: the same
    (3, "AUTO.LOITER", "AUTO.RTL"),  # return, after COM_FAIL_ACT_T of hold
    (4, "AUTO.LOITER", "AUTO.LAND"),  # land, after the hold (the base config's default)
    (5, "AUTO.LOITER", "AUTO.LOITER"),  # hold
])
def test_px4_offboard_loss_takes_com_obl_rc_act_after_com_of_loss_t(action, mode_after_hold, final_mode):
    v = engaged("px4", **{"sitl.failsafe.offboard_loss_action": action, "sitl.failsafe.hold_before_land_s": 2.0})
    last = v.sp_last_accepted
    ticks(v, 1.0)  # COM_OF_LOSS_T = 1 s: the last setpoint still flown
    assert v.mode.name == "OFFBOARD" and not v.failsafe
    ticks(v, DT)  # the first check past the timeout acts
    assert v.mode.name == mode_after_hold and v.failsafe == "offboard_hold"
    rec = v.failsafe_record
    assert rec["what"] == "offboard_lost" and rec["since"] == last and rec["timeout"] == 1.0
    assert 0.0 < rec["at"] - (last + 1.0) <= DT + 1e-9
    ticks(v, 2.0 - DT)
    assert v.mode.name == mode_after_hold  # COM_FAIL_ACT_T not yet over
    ticks(v, 2 * DT)
    assert v.mode.name == final_mode and v.armed


@pytest.mark.parametrize("action", [6, 7])
def test_px4_terminate_and_disarm_stop_the_motors_at_once(action):
    v = engaged("px4", **{"sitl.failsafe.offboard_loss_action": action})
    ticks(v, 1.0 + DT)
    assert not v.armed and v.failsafe == "offboard_stop"
    ticks(v, 5.0)
    assert v.crashed  # in flight the vehicle falls


def test_a_client_mode_change_during_the_hold_cancels_the_landing():
    v = engaged("px4", **{"sitl.failsafe.offboard_loss_action": 4})
    ticks(v, 1.0 + DT)
    assert v.failsafe == "offboard_hold"
    assert v.set_mode(v.pers.by_name("AUTO.LOITER"))[0] is True  # a ground station's request, even of this mode
    ticks(v, 10.0)
    assert v.mode.name == "AUTO.LOITER" and v.armed and not v.landed


# --- PX4: NAV_DLL_ACT after COM_DL_LOSS_T without a ground station ---------------------------------------------

def gcs_heartbeat(sysid=255, mav_type=m.MAV_TYPE_GCS):
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=190)
    frame = m.MAVLink_heartbeat_message(mav_type, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav)
    return m.MAVLink(None).parse_buffer(frame)[0]


def streamed(v, seconds):
    """Ticks with the companion's setpoints still coming (no offboard loss): only the GCS is gone."""
    for _ in range(int(round(seconds * RATE))):
        hover(v)
        v.tick()


@pytest.mark.parametrize("action,mode_after_hold,final_mode", [
    (1, "AUTO.LOITER", "AUTO.LOITER"),  # hold
    (2, "AUTO.LOITER", "AUTO.RTL"),  # return, after COM_FAIL_ACT_T of hold
    (3, "AUTO.LOITER", "AUTO.LAND"),  # land, after the hold
])
def test_px4_nav_dll_act_after_com_dl_loss_t_without_a_gcs_heartbeat(action, mode_after_hold, final_mode):
    v = engaged("px4", **{"sitl.failsafe.dl_action": action, "sitl.failsafe.hold_before_land_s": 2.0})
    v.gcs_seen(255, m.MAV_TYPE_GCS)
    seen = v.dl_seen_at
    streamed(v, 10.0 + DT)  # the checks at 0 .. 10 s after it: COM_DL_LOSS_T = 10 s (PX4's default) not yet passed
    assert v.mode.name == "OFFBOARD" and not v.failsafe and not v.dl_lost
    streamed(v, DT)  # the first check past the timeout
    assert v.dl_lost and v.mode.name == mode_after_hold and v.failsafe == "gcs_hold"
    assert "Connection to ground station lost" in texts(v) and "Failsafe: no GCS heartbeat for 10 s, hold" in texts(v)
    rec = v.failsafe_record
    assert rec["what"] == "gcs_lost" and rec["since"] == seen and rec["timeout"] == 10.0
    assert 0.0 < rec["at"] - (seen + 10.0) <= DT + 1e-9
    streamed(v, 2.0 - DT)
    assert v.mode.name == mode_after_hold
    streamed(v, 2 * DT)
    assert v.mode.name == final_mode and v.armed
    v.gcs_seen(255, m.MAV_TYPE_GCS)
    assert not v.dl_lost and "GCS connection regained" in texts(v) and v.mode.name == final_mode  # the action stays


@pytest.mark.parametrize("action", [5, 6])
def test_px4_nav_dll_act_terminate_and_lockdown_stop_the_motors_at_once(action):
    v = engaged("px4", **{"sitl.failsafe.dl_action": action})
    v.gcs_seen(255, m.MAV_TYPE_GCS)
    streamed(v, 10.0 + 2 * DT)
    assert not v.armed and v.failsafe == "gcs_stop"
    assert f"Failsafe: no GCS heartbeat for 10 s, {'terminate' if action == 5 else 'lockdown'}" in texts(v)


def test_px4_nav_dll_act_ignores_the_companion_a_gcs_never_seen_and_is_off_by_default():
    v = engaged("px4", **{"sitl.failsafe.dl_action": 3})
    v.gcs_seen(1, m.MAV_TYPE_ONBOARD_CONTROLLER)  # the companion's heartbeats: no ground station
    streamed(v, 12.0)
    assert v.dl_seen_at is None and not v.dl_lost and v.mode.name == "OFFBOARD"
    v = engaged("px4")  # NAV_DLL_ACT = 0: the loss is reported, nothing done
    v.gcs_seen(255, m.MAV_TYPE_GCS)
    streamed(v, 10.0 + 2 * DT)
    assert v.dl_lost and "Connection to ground station lost" in texts(v)
    assert v.mode.name == "OFFBOARD" and not v.failsafe


def test_px4_nav_dll_act_by_param_set_and_heartbeats_through_the_autopilot():
    """A ground station sets NAV_DLL_ACT and COM_DL_LOSS_T, its HEARTBEATs count; a loss found disarmed acts
    when the vehicle arms (PX4 looks at it only while armed), as in a flight."""
    a = Autopilot(config("px4", "landed"), RATE, [], lockstep=True)
    table = a.params.table
    for name, value in (("NAV_DLL_ACT", 1.0), ("COM_DL_LOSS_T", 5.0)):  # INT32, on the wire bytewise as PX4's
        assert table.set(table.params[table.index[name]], encode(value, m.MAV_PARAM_TYPE_INT32, table.bytewise)) == ""
    v = a.vehicle
    a.handle(None, gcs_heartbeat(mav_type=m.MAV_TYPE_ONBOARD_CONTROLLER))
    assert v.dl_seen_at is None
    a.handle(None, gcs_heartbeat())
    ticks(v, 5.0 + 2 * DT)
    assert v.dl_lost and not v.failsafe and not v.armed
    assert v.set_mode(v.pers.by_name("AUTO.TAKEOFF"))[0] and v.arm(False)[0]
    ticks(v, DT)
    assert v.failsafe == "gcs_hold" and v.mode.name == "AUTO.LOITER" and v.failsafe_record["timeout"] == 5.0


# --- ArduPilot: GUID_TIMEOUT, the ground, FS_GCS_ENABLE ------------------------------------------------------------

def test_ardupilot_keeps_the_last_target_for_guid_timeout_then_levels():
    v = engaged("ardupilot", thrust=0.7)  # a climbing target
    z = v.body.altitude
    ticks(v, 3.0)
    assert v.guided_sub == "attitude" and v.body.altitude > z + 1.0  # still climbing on the last target
    ticks(v, DT)
    assert v.guided_sub == "level" and v.mode.name == "GUIDED" and not v.failsafe  # no failsafe, no mode change
    assert v.failsafe_record["what"] == "guided_level"
    ticks(v, 3.0)  # the climb stops
    z1 = v.body.altitude
    ticks(v, 2.0)
    assert abs(v.body.altitude - z1) < 0.1 and v.mode.name == "GUIDED" and v.armed


def test_ardupilot_companion_gone_while_sinking_lands_and_stays_armed_with_motors_spinning():
    """Issue 12's ArduCopter 4.7 measurement: the last (sinking) target reaches the ground before GUID_TIMEOUT,
    then the level hold (climb rate 0) keeps the throttle near hover against the ground: no auto-disarm."""
    v = engaged("ardupilot", seconds=0.5, thrust=0.3)
    ticks(v, 3.0 + DT)
    assert v.landed and v.armed and "Guided: no attitude target for 3 s, level, climb rate 0" in texts(v)
    ticks(v, 30.0)  # far beyond DISARM_DELAY
    assert v.armed and v.landed and v.mode.name == "GUIDED" and not v.crashed
    assert v.applied[0] == pytest.approx(v.hover_thrust, rel=0.05)  # the motors spin at about hover


def test_ardupilot_disarms_on_the_ground_when_its_target_sinks():
    """The contrast: a companion that keeps sending a sinking target lets the land detector see a landing."""
    v = engaged("ardupilot", seconds=0.5, thrust=0.3)
    for _ in range(int(8.0 * RATE)):
        v.offer_attitude(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3)
        v.tick()
    assert not v.armed and "Disarmed: landed" in texts(v)




def gcs_autopilot(action: int, start="airborne"):
    a = Autopilot(config("ardupilot", start), RATE, [], lockstep=True)
    table = a.params.table
    assert table.set(table.params[table.index["FS_GCS_ENABLE"]], float(action)) == ""  # PARAM_SET, as a GCS would
    return a


@pytest.mark.parametrize("action,mode", [(1, "RTL"), (2, "RTL"), (3, "RTL"), (4, "LAND"), (5, "LAND"), (6, "RTL"),
                                         (7, "LAND")])
def test_ardupilot_gcs_failsafe_after_fs_gcs_timeout(action, mode):
    a = gcs_autopilot(action)
    v = a.vehicle
    assert v.settings.failsafe.gcs_action == action
    for _ in range(int(RATE)):
        a.handle(None, gcs_heartbeat())
        v.tick()
    seen = v.gcs_seen_at
    ticks(v, 5.0)  # FS_GCS_TIMEOUT
    assert not v.failsafe and v.mode.name == v.pers.hold_mode
    ticks(v, DT)
    assert v.failsafe == "gcs" and v.mode.name == mode and "GCS Failsafe" in texts(v)
    assert v.failsafe_record["since"] == seen
    a.handle(None, gcs_heartbeat())
    assert not v.failsafe and v.mode.name == mode and "GCS Failsafe Cleared" in texts(v)


def test_ardupilot_gcs_failsafe_off_by_default_other_sysids_and_a_gcs_never_seen_do_nothing():
    a = Autopilot(config("ardupilot"), RATE, [], lockstep=True)
    a.handle(None, gcs_heartbeat())
    ticks(a.vehicle, 10.0)
    assert not a.vehicle.failsafe  # FS_GCS_ENABLE = 0, ArduCopter's default
    a = gcs_autopilot(5)
    a.handle(None, gcs_heartbeat(sysid=1))  # the companion (the vehicle's own id): not the ground station
    ticks(a.vehicle, 10.0)
    assert not a.vehicle.failsafe and a.vehicle.gcs_seen_at is None


def test_ardupilot_gcs_failsafe_on_the_ground_disarms():
    a = gcs_autopilot(1, start="landed")
    v = a.vehicle
    ticks(v, 0.5)
    assert v.set_mode(v.pers.by_name("GUIDED"))[0] and v.arm(False)[0]
    a.handle(None, gcs_heartbeat())
    ticks(v, 5.0 + DT)  # the checks at 0.5 s .. 5.5 s: FS_GCS_TIMEOUT not yet passed
    assert v.armed
    ticks(v, DT)
    assert v.failsafe == "gcs" and not v.armed and "GCS Failsafe - Disarming" in texts(v)


# --- the measurements, bounded -------------------------------------------------------------------------------

def test_fuzzed_companion_never_crashes_nor_sends_a_non_finite_setpoint():
    r = fuzz_companion(4000, seed=3)
    assert not r.crashes, r.crashes[0]
    assert not r.internal_errors, r.internal_errors[0]
    assert r.non_finite_setpoints == 0, dict(r.non_finite)
    # It flew through the fuzz: setpoints sent, hostile frames that reached its judgement ended flights.
    assert r.setpoints > 1000 and sum(r.verdicts.values()) > 10 and r.flights > 10


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_a_sigkilled_companion_leaves_the_autopilot_its_timeout(tmp_path, name):
    """benchmarks/kill_failsafe.py, one flight per personality: the rule acts one lockstep period (4 ms) past
    the last setpoint + COM_OF_LOSS_T / GUID_TIMEOUT, on the autopilot's clock."""
    r = kill_failsafe.fly_and_kill(name, tmp_path / name, 0.5)
    rec = r["failsafe"]
    assert rec is not None and rec["what"] == ("offboard_lost" if name == "px4" else "guided_level")
    assert rec["timeout"] == (1.0 if name == "px4" else 3.0)
    assert 0.0 < r["error_s"] <= 0.004 + 1e-9


def test_the_companion_holds_no_more_memory_after_2n_steps_than_after_n(tmp_path):
    """benchmarks/soak.py's bounded version: a lockstep flight of configs/px4.toml (250 Hz), the companion in
    this process; after a warm-up of 250 steps, the Python memory it holds (tracemalloc, the log writers'
    queues written out) grows by less than 8 B a step between 500 and 1000 steps more: a flight of any length
    takes the same memory.  A row of the flight log kept per step is 272 B, one float in a list 32 B; what is
    left (some 5 B a step over 500 steps) is the bounded tables filling (the loop timing's distinct values)."""
    r = soak.retained("px4", tmp_path, warmup_steps=250, n_steps=500)
    assert r["outcome"] == "COMPLETED", r
    assert r["steps"][2] - r["steps"][1] >= 500
    assert r["per_step"] < 8.0, r


def test_hover_throttle_written_with_a_tiny_motor_compensation_is_exact():
    """What the SITL fuzzing found: THR_MDL_FAC = 1.4e-45, then MPC_THR_HOVER, divided by zero."""
    a = Autopilot(config("px4"), RATE, [], lockstep=True)
    table = a.params.table
    assert table.set(table.params[table.index["THR_MDL_FAC"]], 1.4e-45) == ""
    assert table.set(table.params[table.index["MPC_THR_HOVER"]], 0.4) == ""
    assert a.vehicle.hover_throttle == pytest.approx(0.4, rel=1e-12)
