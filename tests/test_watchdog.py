"""The flight watchdog, outcome by outcome: in process, fed synthetic MAVLink messages and states (no
timing, no processes), then a few lockstep flights against the SITL for the outcomes a test must see end
to end (a ground station taking over, a crash, ArduPilot ignoring actuator setpoints).

Each test fails if its detection breaks: the in-process flights run the real Session and FlightLoop
against a small plant that flies (or ignores) the setpoints, and check both that a clean flight is not
judged and that the fault is, with its outcome."""

import json
import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest

from companion.config import load as load_scenario
from companion.flightlog import FLIGHT_COLUMNS, FlightLog
from companion.mavlink.adapters import ActuatorAdapter
from companion.mavlink.flight import FlightLoop
from companion.mavlink.session import Session
from companion.mavlink.watchdog import (
    AutopilotFailsafe, ClockAnomaly, Crashed, Degraded, ImplausibleState, SetpointsIgnored, TakenOver, Watchdog,
)
from companion.mission import Outcome
from slungload import frames
from slungload.contract import CH_PITCH, CH_THROTTLE, Normalization
from slungload.io.dialect import mavlink
from slungload.io.link import LinkStats
from slungload.io.ports import free_udp_port
from slungload.io.schema import MavlinkSettings, WatchdogSettings
from slungload.plant import Plant
from slungload.references import GridReference
from tests.procs import ROOT, companion, sitl

SCN = load_scenario("demo")
P = SCN.model.as_array()
AP = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the autopilot's side of the link
PX4_MODE = {"LOITER": 50593792, "OFFBOARD": 393216}


def parsed(msg):
    return mavlink.MAVLink(None).parse_buffer(msg.pack(AP))[0]


def heartbeat(mode="OFFBOARD", armed=True, status=mavlink.MAV_STATE_ACTIVE):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return parsed(AP.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, PX4_MODE[mode],
                                      status))


def state_set(state, t_ms: int):
    m = frames.mavlink_from_state(state)
    return [parsed(AP.local_position_ned_encode(t_ms, m["x"], 0.0, m["z"], m["vx"], 0.0, m["vz"])),
            parsed(AP.attitude_encode(t_ms, 0.0, m["pitch"], 0.0, 0.0, m["pitch_rate"], 0.0)),
            parsed(AP.debug_vect_encode(b"PAYLOAD", t_ms * 1000, m["payload_angle"], m["payload_rate"], math.nan))]


def watchdog(lockstep=True, **settings):
    warnings = []
    wd = Watchdog(WatchdogSettings(**settings), P, lockstep, warn=warnings.append)
    return wd, warnings


def verdict(wd):
    with pytest.raises(Exception) as exc:
        wd.check()
    wd.check()  # raised once: the teardown that follows pumps too
    return exc.value


class FakeLink:
    """What a Session needs of a link: messages in (`inbox`), messages out (`sent`)."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.inbox: list = []
        self.sent: list = []
        self.stats = LinkStats()

    def poll(self):
        msgs, self.inbox = self.inbox, []
        return msgs

    def send(self, msg):
        self.sent.append(msg)

    def fileno(self):
        return None


class Rig:
    """The real Session and FlightLoop (lockstep, actuator setpoints) against a plant stepped per setpoint.

    `flies`: the plant takes the setpoints (else it holds still, as ArduPilot's GUIDED hold with
    setpoints it does not support).  `fault(k, state, t_ms)` may change what is sent at step k.
    """

    def __init__(self, flies=True, mode="OFFBOARD", lockstep=True, **settings):
        self.link = FakeLink()
        self.now = 0.0
        self.wd, self.warnings = watchdog(lockstep, **settings)
        self.session = Session(self.link, MavlinkSettings(link_lost_s=1e9), clock=lambda: self.now,
                               watchdog=self.wd, lockstep=lockstep)
        self.link.inbox.append(heartbeat("OFFBOARD"))
        self.session.pump()
        ctrl = SCN.build_controller()
        self.norm = Normalization(u1_max=SCN.limits.u1_max, tau_max=SCN.limits.tau_max)
        adapter = ActuatorAdapter(self.session.mav, 1, 1, self.norm)
        self.loop = FlightLoop(self.session, ctrl, GridReference(SCN.reference, ctrl.rate_hz, 30.0), adapter, P,
                               lockstep, FlightLog(FLIGHT_COLUMNS), clock=lambda: self.now)
        self.session.on_state = self.loop
        self.wd.engage("OFFBOARD")
        self.plant = Plant(SCN.plant, SCN.plant_rate_hz, SCN.plant_limits.u1_max, SCN.plant_limits.tau_max,
                           SCN.initial_state())
        self.flies, self.mode, self.period_ms = flies, mode, int(round(1000 / ctrl.rate_hz))
        self.session.step_period_s = self.period_ms * 1e-3  # real time: a step per period of the clock
        self.lockstep = lockstep
        self.t_ms = 1000

    def fly(self, seconds: float, fault=None, period_s=None):
        """Step for `seconds` of autopilot time; return the step at which the watchdog raised (None if not)."""
        for k in range(int(seconds * 1000 / self.period_ms)):
            state = self.plant.state.copy()
            msgs = state_set(state, self.t_ms) if fault is None else fault(k, state, self.t_ms)
            if self.t_ms % 1000 == 0:
                msgs.insert(0, heartbeat(self.mode))
            if self.lockstep:
                msgs.append(parsed(AP.system_time_encode(0, self.t_ms)))  # the SITL's tick ends every step
            self.link.inbox += msgs
            self.now += self.period_ms * 1e-3 if period_s is None else period_s(k)
            before = len(self.link.sent)
            try:
                self.session.pump()
            except Exception as exc:  # noqa: BLE001 - the verdict, checked by the caller
                self.raised = exc
                return k
            setpoints = [m for m in self.link.sent[before:] if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]
            if setpoints and self.flies:
                c = setpoints[-1].controls
                self.plant.step(self.norm.thrust(c[CH_THROTTLE]), self.norm.torque(c[CH_PITCH]),
                                duration=self.period_ms * 1e-3)
            self.t_ms += self.period_ms
        return None

    def setpoints_after(self, k_sent: int) -> int:
        return sum(m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" for m in self.link.sent[k_sent:])


@pytest.fixture(scope="module")
def clean_flight():
    f = Rig()
    assert f.fly(8.0) is None  # flown for 8 s, nothing judged
    return f


def test_a_clean_flight_is_not_judged(clean_flight):
    f = clean_flight
    assert not f.wd.tripped and f.warnings == []
    assert f.loop.stats.steps == 4000 and abs(f.plant.state[0] - f.loop.reference.sample(8.0)[0]) < 0.01


# --- the autopilot says ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("msg,cls", [
    (heartbeat(status=mavlink.MAV_STATE_EMERGENCY), Crashed),
    (heartbeat(status=mavlink.MAV_STATE_CRITICAL), AutopilotFailsafe),
    (heartbeat("LOITER"), TakenOver),
    (heartbeat(armed=False), Crashed),
    (parsed(AP.statustext_encode(mavlink.MAV_SEVERITY_EMERGENCY, b"Crash: tilt 1.20 rad beyond limit 1.2")), Crashed),
    (parsed(AP.statustext_encode(mavlink.MAV_SEVERITY_CRITICAL, b"Failsafe: offboard lost for 1 s, hold")),
     AutopilotFailsafe),
    (parsed(AP.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND)), Crashed),
])
def test_what_the_autopilot_says_ends_the_flight(msg, cls):
    f = Rig()
    f.link.inbox.append(msg)
    k0 = len(f.link.sent)
    assert f.fly(1.0) == 0 and type(f.raised) is cls
    assert f.setpoints_after(k0) == 0  # not one more setpoint
    assert Outcome(cls.exit_code).name == {Crashed: "CRASHED", AutopilotFailsafe: "FAILSAFE",
                                           TakenOver: "TAKEN_OVER"}[cls]


def test_mode_and_arming_are_judged_only_while_engaged():
    wd, _ = watchdog()
    wd.on_heartbeat("LOITER", False, mavlink.MAV_STATE_STANDBY)  # before engaging: our own phases
    wd.on_statustext(mavlink.MAV_SEVERITY_NOTICE, "setpoint ignored in AUTO.LOITER")  # the pre-roll, as it should
    wd.engage("OFFBOARD")
    wd.on_heartbeat("OFFBOARD", True, mavlink.MAV_STATE_ACTIVE)
    wd.disengage()
    wd.on_heartbeat("LAND", False, mavlink.MAV_STATE_STANDBY)  # landed and disarmed after the flight
    wd.check()
    assert not wd.tripped


def test_a_refusal_is_setpoints_ignored_once_a_heartbeat_shows_our_mode():
    wd, _ = watchdog()
    wd.on_statustext(mavlink.MAV_SEVERITY_NOTICE, "SET_ACTUATOR_CONTROL_TARGET is not supported by ArduPilot")
    wd.engage("GUIDED")
    assert not wd.tripped  # not until a heartbeat says the vehicle is still ours
    wd.on_heartbeat("GUIDED", True, mavlink.MAV_STATE_ACTIVE)
    assert isinstance(verdict(wd), SetpointsIgnored) and Outcome.SETPOINTS_IGNORED.exit_code == 9


def test_news_about_setpoints_is_no_refusal():
    # ArduPilot's guided timeout ends when setpoints come again (a link that came back): flying on is right.
    wd, _ = watchdog()
    wd.engage("GUIDED")
    wd.on_statustext(mavlink.MAV_SEVERITY_INFO, "Guided: attitude setpoints resumed")
    wd.on_heartbeat("GUIDED", True, mavlink.MAV_STATE_ACTIVE)
    wd.check()
    assert not wd.tripped


def test_a_refusal_of_another_stream_is_not_about_our_setpoints():
    # On the ground in lockstep the companion keeps the clock running with actuator setpoints that ArduPilot
    # refuses; the flight itself streams SET_ATTITUDE_TARGET.
    wd = Watchdog(WatchdogSettings(), P, True, setpoint_message="SET_ATTITUDE_TARGET")
    wd.on_statustext(mavlink.MAV_SEVERITY_NOTICE, "SET_ACTUATOR_CONTROL_TARGET is not supported by ArduPilot")
    wd.engage("GUIDED")
    wd.on_heartbeat("GUIDED", True, mavlink.MAV_STATE_ACTIVE)
    wd.check()
    assert not wd.tripped
    wd.on_statustext(mavlink.MAV_SEVERITY_NOTICE, "SET_ATTITUDE_TARGET is not supported in GUIDED")
    wd.on_heartbeat("GUIDED", True, mavlink.MAV_STATE_ACTIVE)
    assert isinstance(verdict(wd), SetpointsIgnored)


def test_setpoints_ignored_after_a_mode_change_is_a_takeover():
    wd, _ = watchdog()
    wd.engage("OFFBOARD")
    wd.on_statustext(mavlink.MAV_SEVERITY_NOTICE, "setpoint ignored in AUTO.LOITER")
    wd.on_heartbeat("LOITER", True, mavlink.MAV_STATE_ACTIVE)
    assert isinstance(verdict(wd), TakenOver)


def test_setpoints_ignored_from_the_vehicle_response():
    # No refusal at all: the vehicle holds still whatever is commanded.
    f = Rig(flies=False)
    k = f.fly(6.0)
    assert k is not None and type(f.raised) is SetpointsIgnored, f.wd.verdict
    assert "pitch responds" in str(f.raised)
    assert k * f.period_ms * 1e-3 <= 2.0 + 1.0 + 0.1  # the window, then the next heartbeat


def test_the_response_of_a_clean_flight_is_near_one(clean_flight):
    r = clean_flight.wd._response
    c, m = np.array(r.blocks).T
    gain = np.polyfit(c, m, 1)[0]
    assert 0.9 < gain < 1.1


# --- the state ---------------------------------------------------------------------------------------------------

def fault_at(step, change):
    def fault(k, state, t_ms):
        if k >= step:
            change(state)
        return state_set(state, t_ms)
    return fault


@pytest.mark.parametrize("change,words", [
    (lambda s: s.__setitem__(0, 1e30), "position"),  # x = 1e30
    (lambda s: s.__setitem__(0, s[0] + 3.0), "position jumped"),  # a 3 m jump
    (lambda s: s.__setitem__(4, 1e6), "pitch"),  # pitch 1e6
    (lambda s: s.__setitem__(5, 50.0), "pitch rate"),
    (lambda s: s.__setitem__(1, 40.0), "speed"),
])
def test_implausible_states_stop_the_loop_at_once(change, words):
    f = Rig()
    k0 = len(f.link.sent)
    k = f.fly(2.0, fault_at(250, change))
    assert k == 250 and type(f.raised) is ImplausibleState and words in str(f.raised), f.raised
    assert f.setpoints_after(k0) == 250  # the implausible state got no setpoint
    assert Outcome.IMPLAUSIBLE_STATE.exit_code == 10


def test_a_non_unit_quaternion_is_implausible():
    f = Rig()

    def fault(k, state, t_ms):
        msgs = state_set(state, t_ms)
        if k == 100:
            msgs.insert(1, parsed(AP.attitude_quaternion_encode(t_ms, 3, 0, 1, 0, 0, 0, 0, [0, 0, 0, 0])))
        return msgs
    assert f.fly(1.0, fault) == 100 and type(f.raised) is ImplausibleState and "norm 3.16" in str(f.raised)


def test_a_tilt_beyond_the_envelope_or_a_hard_touchdown_is_a_crash():
    wd, _ = watchdog()
    wd.on_state(1.0, np.array([0, 0, 2.0, 0, 1.1, 0, 0.0, 0]))
    assert isinstance(verdict(wd), Crashed)
    wd, _ = watchdog()
    wd.on_state(1.0, np.array([0, 0, 0.29, -2.5, 0.0, 0, 0.0, 0]))  # the payload (l = 0.3 m) at the ground, falling
    assert "hit the ground at 2.50 m/s" in str(verdict(wd))
    wd, _ = watchdog()
    wd.on_state(1.0, np.array([0, 0, 0.29, -0.3, 0.0, 0, 0.0, 0]))  # a gentle touchdown is no crash
    assert not wd.tripped


# --- the clock ---------------------------------------------------------------------------------------------------

def shifted(step, shift_ms):
    def fault(k, state, t_ms):
        return state_set(state, t_ms + shift_ms if k >= step else t_ms)
    return fault


def wrapping(step):
    """time_boot_ms running up to its uint32 limit and wrapping to 0 at `step` (2 ms steps from 10 s)."""
    def fault(k, state, t_ms):
        return state_set(state, (t_ms - (10_000 + 2 * step)) % 2 ** 32)
    return fault


@pytest.mark.parametrize("fault,words", [
    (shifted(200, -3000), "backwards by 2.998 s"),
    (shifted(200, 1_000_000), "jumped 1000.002 s ahead"),
    (wrapping(200), "wrapped"),
])
def test_clock_anomalies(fault, words):
    f = Rig()
    f.t_ms = 10_000
    k0 = len(f.link.sent)
    k = f.fly(2.0, fault)
    assert k == 200 and type(f.raised) is ClockAnomaly and words in str(f.raised), f.raised
    assert f.setpoints_after(k0) == 200
    assert Outcome.CLOCK_ANOMALY.exit_code == 11


def test_a_clock_ahead_of_the_receive_time_in_real_time():
    wd, _ = watchdog(lockstep=False)
    for i in range(100):  # a stall here: 2 s of samples lost, then the buffered ones read late, at once
        t_rx = i * 0.01 if i < 50 else 2.5 + i * 1e-4
        wd.on_sample("attitude", i * 0.01 + (2.0 if i >= 60 else 0.0), t_rx)
    assert not wd.tripped
    wd.on_sample("attitude", 1001.0, 2.6)  # 1000 s ahead
    assert "jumped 997.920 s ahead" in str(verdict(wd))  # of the best offset seen (the samples that came at once)


def test_a_clock_that_stalls_in_real_time():
    wd, _ = watchdog(lockstep=False)
    for i in range(100):  # samples every 10 ms, the autopilot time frozen from the 20th on
        wd.on_sample("attitude", min(i, 20) * 0.01, i * 0.01)
    assert "stalled" in str(verdict(wd))
    wd, _ = watchdog(lockstep=True)  # in lockstep the SITL repeats its set while no setpoint comes
    for i in range(100):
        wd.on_sample("attitude", 0.2, i * 0.01)
    assert not wd.tripped


# --- the loop and the link ---------------------------------------------------------------------------------------

def test_missed_periods_warn_then_degrade():
    # Real time at 500 Hz with 40 % of the periods missed: a warning for the share missed and the first bad
    # window, the verdict at the second.
    f = Rig(lockstep=False)
    f.session.assembler.max_age_s = 1e9
    k = f.fly(4.0, period_s=lambda k: 0.002 * (2 if k % 3 else 1))  # 2 of every 5 periods missed
    assert k is not None and type(f.raised) is Degraded, f.wd.verdict
    assert len(f.warnings) == 2 and "of the control periods missed" in f.warnings[0]
    assert "periods missed" in f.warnings[1] and "2 windows in a row" in str(f.raised)
    assert Outcome.DEGRADED.exit_code == 12


@pytest.mark.parametrize("every,warned", [(50, True), (200, False)])  # 2 % and 0.5 % of the periods missed
def test_more_than_one_percent_missed_is_a_warning_only(every, warned):
    f = Rig(lockstep=False)
    f.session.assembler.max_age_s = 1e9
    assert f.fly(4.0, period_s=lambda k: 0.002 * (2 if k % every == 0 else 1)) is None
    assert len(f.warnings) == int(warned)
    assert not warned or "% of the control periods missed so far" in f.warnings[0]
    assert f.loop.stats.missed == 2000 // every - 1  # the first step has no period before it


def test_message_loss_degrades():
    wd, warnings = watchdog(lockstep=False)
    counts = [0, 0]
    wd.link_counts = lambda: tuple(counts)
    for i in range(2000):
        counts[0] += i % 2  # every other message lost
        counts[1] += 1
        wd.on_step(i * 0.002, 0.0005, 0)
    assert isinstance(verdict(wd), Degraded) and "lost" in warnings[-1]


# --- the session -------------------------------------------------------------------------------------------------

def test_statustext_chunks_are_shown_whole_once():
    link, events = FakeLink(), []
    session = Session(link, MavlinkSettings(), on_event=lambda text, sev: events.append(text))
    text = "Mode change refused: SET_ACTUATOR_CONTROL_TARGET is not supported by ArduPilot"
    data = text.encode()
    link.inbox = [parsed(AP.statustext_encode(mavlink.MAV_SEVERITY_NOTICE, data[i:i + 50], 7, i // 50))
                  for i in range(0, len(data), 50)]
    link.inbox.append(parsed(AP.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"Mode OFFBOARD")))
    session.pump()
    assert events == [text, "Mode OFFBOARD"]
    assert session.latest_reason(-1) == f"{text}; Mode OFFBOARD"


def test_a_chunked_statustext_without_its_last_chunk_is_shown_after_a_second():
    link, events, now = FakeLink(), [], [0.0]
    session = Session(link, MavlinkSettings(link_lost_s=1e9), clock=lambda: now[0],
                      on_event=lambda text, sev: events.append(text))
    text = "x" * 100  # two full chunks: nothing says the second was the last
    link.inbox = [parsed(AP.statustext_encode(mavlink.MAV_SEVERITY_INFO, text[i:i + 50].encode(), 9, i // 50))
                  for i in (0, 50)]
    session.pump()
    assert events == []
    now[0] = 1.01
    session.pump()
    assert events == [text]
    session.pump()
    assert events == [text]  # once


# --- end to end: lockstep flights against the SITL ---------------------------------------------------------------

def summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


def sent_after_modes(run_dir, *modes):
    """The types of the messages the companion sent after it received heartbeats in `modes`, in that order."""
    from pymavlink import mavutil
    tlog = mavutil.mavlink_connection(str(run_dir / "session.tlog"))
    todo, after = list(modes), []
    while (m := tlog.recv_msg()) is not None:
        if m.get_srcComponent() == 191:
            if not todo:
                after.append(m.get_type())
        elif todo and m.get_type() == "HEARTBEAT" and m.custom_mode == PX4_MODE[todo[0]]:
            todo.pop(0)
    assert not todo, f"no heartbeat in {todo[0]} in the tlog"
    return after


def station_wait_mode(gcs, mode: str, timeout: float) -> None:
    """A ground station's heartbeat every 0.5 s (the SITL learns where it is) until the vehicle is in `mode`."""
    deadline = time.monotonic() + timeout
    while True:
        gcs.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        try:
            gcs.wait_heartbeat(0.5, lambda m: m.custom_mode == PX4_MODE[mode])
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def test_e2e_a_ground_station_taking_over_stops_the_companion(tmp_path):
    from sitl.harness import Client

    p1, p2 = free_udp_port(), free_udp_port()
    cfg = ROOT / "configs" / "demo.toml"
    with sitl(cfg, f"udpin:127.0.0.1:{p1}", f"udpin:127.0.0.1:{p2}"):
        comp = companion("run", "--connect", f"udpout:127.0.0.1:{p1}", "--config", str(cfg), "--log",
                         str(tmp_path), "--lockstep", "--duration", "60", "--no-telemetry", background=True)
        try:
            gcs = Client(f"udpout:127.0.0.1:{p2}", source_system=255, source_component=190)
            try:
                station_wait_mode(gcs, "OFFBOARD", 60)
                time.sleep(1.0)
                gcs.clear()
                assert gcs.set_mode_px4(4, 3).result == mavlink.MAV_RESULT_ACCEPTED  # AUTO.LOITER
                _, err = comp.communicate(timeout=60)
            finally:
                gcs.close()
        finally:
            if comp.poll() is None:
                comp.kill()
    assert comp.returncode == Outcome.TAKEN_OVER.exit_code, err
    s = summary(tmp_path)
    assert s["outcome"]["name"] == "TAKEN_OVER" and s["outcome"]["exit_code"] == 8
    assert "no mode requested" in s["left_vehicle"] and "LOITER" in s["left_vehicle"]
    # From the first heartbeat showing LOITER on: no setpoint, no command, only heartbeats and timesyncs.
    after = sent_after_modes(tmp_path, "OFFBOARD", "LOITER")
    assert set(after) <= {"HEARTBEAT", "TIMESYNC"}, set(after)


def fly_demo(run_dir, overrides: list[str], *args: str):
    """A lockstep flight of the demo against the SITL, both with the same `--set` overrides; (result, summary)."""
    port = free_udp_port()
    cfg = ROOT / "configs" / "demo.toml"
    sets = [a for o in overrides for a in ("--set", o)]
    with sitl(cfg, f"udpin:127.0.0.1:{port}", extra=sets):
        r = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(cfg), "--log", str(run_dir),
                      "--lockstep", "--no-telemetry", *sets, *args, timeout=120)
    assert "Traceback" not in r.stderr, r.stderr
    return r, summary(run_dir)


@pytest.mark.parametrize("tilt_max,words", [
    (1.0, "beyond tilt_max_rad = 1"),  # the companion's envelope sees it first
    (1.5, "the autopilot says: Crash: tilt"),  # the SITL's crash (at 1.2 rad) first
])
def test_e2e_a_crash_is_reported(tmp_path, tilt_max, words):
    # A torque beyond the controller's tau_max that tips the vehicle over 1 s into the flight.
    r, s = fly_demo(tmp_path, ["disturbance=[{channel = 'tau', kind = 'constant', value = 3.0, start = 1.0}]",
                               f"watchdog.tilt_max_rad={tilt_max}"], "--duration", "10")
    assert r.returncode == Outcome.CRASHED.exit_code, r.stderr
    assert s["outcome"]["name"] == "CRASHED" and words in s["outcome"]["reason"], s["outcome"]


def test_e2e_actuator_setpoints_against_ardupilot_are_ignored(tmp_path):
    r, s = fly_demo(tmp_path, ["sitl.personality=ardupilot"], "--duration", "12", "--setpoint", "actuator")
    assert r.returncode == Outcome.SETPOINTS_IGNORED.exit_code, r.stderr
    assert s["outcome"]["name"] == "SETPOINTS_IGNORED" and "not supported by ArduPilot" in s["outcome"]["reason"]
    assert s["left_vehicle"] == "switched to BRAKE"  # mission.on_error: ArduPilot holds in BRAKE


def test_a_3d_state_is_judged_per_channel_and_on_the_whole_tilt():
    # Each channel's jumps are judged against its own previous state; the tilt is the thrust's whole tilt.
    wd, _ = watchdog(tilt_max_rad=0.5)
    north = np.array([0.0, 0.0, 2.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    east = np.array([1.0, 0.0, 2.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    wd.on_state3d(1.0, north, east)
    wd.on_state3d(1.01, north, east)  # East is 1 m from North, as it was: no jump
    assert not wd.tripped
    wd.on_state3d(1.02, north, east * np.array([1, 1, 1, 1, 1.5, 1, 1, 1]))  # 0.3 and 0.45: 0.54 in all
    assert type(verdict(wd)) is Crashed
    wd, _ = watchdog()
    wd.on_state3d(1.0, north, east)
    wd.on_state3d(1.01, north, east + np.array([0, 0, 0, 0, 0, 0, 0.8, 0]))
    assert type(verdict(wd)) is ImplausibleState


@pytest.mark.parametrize("wall_per_tick", [0.0005, 0.05])
def test_lockstep_timesync_runs_on_the_autopilot_clock(wall_per_tick):
    # However fast the wall clock runs against the SITL's ticks, TIMESYNC goes out once a second of autopilot time,
    # at the same ticks: the round trips, and the predictor's delay taken from them, are the same on every run.
    link, now = FakeLink(), [0.0]
    session = Session(link, MavlinkSettings(link_lost_s=1e9), clock=lambda: now[0], lockstep=True)
    link.inbox.append(heartbeat("OFFBOARD"))
    session.pump()
    stamps = []
    for t_ms in range(1000, 5000, 4):
        link.inbox.append(parsed(AP.system_time_encode(0, t_ms)))
        now[0] += wall_per_tick
        before = len(link.sent)
        session.pump()
        stamps += [m.ts1 for m in link.sent[before:] if m.get_type() == "TIMESYNC"]
    assert stamps == [t * 1_000_000 for t in (1000, 2000, 3000, 4000)]
