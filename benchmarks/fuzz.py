"""Hostile frames against the SITL and the companion (issue 12: 0 crashes, 0 internal errors, 0 non-finite
setpoints).

    .venv/bin/python benchmarks/fuzz.py --target sitl --frames 1000000 [--seed 12]
    .venv/bin/python benchmarks/fuzz.py --target companion --frames 100000 [--seed 12]

Both run in this process, deterministic for their seed, on memory links (`sitl.harness.memory_link`), the
frames from `slungload.io.fuzz.Hostile`: every message class of the dialect, the ones the target handles
far more often, hostile fields, MAVLink 1, flipped bits, cut frames, noise.

* sitl: a real-time `sitl.server.Server` on a fake wall clock (it moves only when the SITL waits), each
  period a batch of hostile datagrams and a companion's hover setpoint, with arm, take-off and engage every
  3 s (the hostile mode changes undo them), so the vehicle flies through the fuzz; both personalities, from
  the ground and airborne, the frames split between the four.  Counted: exceptions out of the server
  (crashes), `SIM_CNT_INTERNAL` (a handler that raised, caught by the SITL: internal errors), steps after
  which the vehicle's state, inputs or disturbances were not finite, and whether a heartbeat came at every
  whole second of autopilot time and the SITL still answers when the fuzzing stops.
* companion: the companion's real `Session` and `FlightLoop` (lockstep, actuator setpoints, its watchdog)
  against a plant stepped per setpoint, fed the autopilot's legit state stream (a state set, SYSTEM_TIME,
  a heartbeat a second) with hostile frames in between, most claiming to come from the autopilot.  The
  watchdog ending a flight on what the hostile frames say (a mode, a crash, an implausible state) is its
  job: the verdict is counted and a fresh flight starts.  Counted: exceptions that are not verdicts
  (crashes: a bug; internal errors: the companion's own errors other than verdicts), and every float of
  every frame the companion sent, decoded, that is not finite (by message type; setpoints must be 0).

Prints the figures; exit 1 unless crashes, internal errors and non-finite setpoints are all 0.  For
docs/reliability.md; tests/test_sitl_fuzz.py and tests/test_reliability.py run bounded versions.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import tempfile
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402

from slungload.io.dialect import mavlink as m  # noqa: E402
from slungload.io.fuzz import Hostile, non_finite, schedule, split_frames  # noqa: E402

# --- the SITL ------------------------------------------------------------------------------------------------

SITL_HANDLED = ("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET",
                "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "REQUEST_DATA_STREAM",
                "MISSION_REQUEST_LIST", "TIMESYNC", "RC_CHANNELS_OVERRIDE", "HEARTBEAT", "SYSTEM_TIME", "PING")
SITL_COMMANDS = (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_NAV_TAKEOFF,
                 m.MAV_CMD_NAV_LAND, m.MAV_CMD_NAV_RETURN_TO_LAUNCH, m.MAV_CMD_SET_MESSAGE_INTERVAL,
                 m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAV_CMD_REQUEST_MESSAGE,
                 m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)
SITL_CASES = (("px4", "airborne"), ("ardupilot", "landed"), ("px4", "landed"), ("ardupilot", "airborne"))


@dataclass
class SitlRun:
    """What one fuzzed SITL run saw."""

    n_sent: int = 0
    left: int = 0  # frames of the schedule not sent
    sent_types: set = field(default_factory=set)
    crash: str = ""  # the traceback of an exception out of the server
    internal_errors: int = 0
    events: str = ""  # events.txt
    rx_messages: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    non_finite_from: float | None = None  # autopilot time [s] of the first step with a non-finite state
    t_us: int = 0
    heartbeats: list = field(default_factory=list)  # autopilot time [us] of each heartbeat written
    answers: list = field(default_factory=list)  # messages written after the fuzzing stopped, decoded

    @property
    def heartbeat_every_second(self) -> bool:
        return {k * 1_000_000 for k in range(1 + self.t_us // 1_000_000)} <= set(self.heartbeats)


def _companion_of_sitl(personality: str, rate_hz: float, period: int) -> list:
    """What a companion sends at its `period`-th: a hover setpoint, and every 3 s arm, take off, engage."""
    px4 = personality == "px4"
    out = [m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, 0.343, 0, 0, 0, 0]) if px4 else
           m.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, [1, 0, 0, 0], 0, 0, 0, 0.5)]
    phase = period % int(3 * rate_hz)
    custom = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if phase == 0:
        out += [m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, custom, 4, 0, 0, 0, 0, 0)] if not px4 \
            else []
        out += [m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
                m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 2.0)]
    elif phase == int(2 * rate_hz):
        out.append(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, custom, 6 if px4 else 4, 0, 0, 0,
                                                  0, 0))
    return out


def fuzz_sitl(work: Path, personality: str, start: str, seed, rounds: int, repeats: int, fuzz_s: float,
              rate_hz: float = 100.0) -> SitlRun:
    """One fuzzed run: the schedule (`rounds` of the dialect, `repeats` more of each handled message) spread
    over `fuzz_s` s of autopilot time at `rate_hz`, then a clean second with a parameter read and a request."""
    from sitl import config, server as server_module
    from sitl.harness import FakeWallClock, memory_link, write_config
    from sitl.personality import PERSONALITIES

    cfg = config.load(write_config(work / "fuzz.toml", sitl=f'[sitl]\npersonality = "{personality}"\n'
                                   f'start = "{start}"\nlockstep_rate_hz = {rate_hz}\nestimator_warmup_s = 0.2\n'))
    rng = random.Random(f"{seed}-{personality}-{start}")
    todo = schedule(rng, SITL_HANDLED, rounds, repeats)
    run = SitlRun(n_sent=len(todo))
    per_step = math.ceil(len(todo) / (fuzz_s * rate_hz))
    parser = m.MAVLink(None)
    clean = {"sent": False}
    steps = [0]

    def on_write(data: bytes) -> None:
        for mid, frame in split_frames(data):
            if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
                run.heartbeats.append(server.ap.t_us)
            if clean["sent"]:
                run.answers.append(parser.decode(bytearray(frame)))

    link, transport = memory_link(cfg.settings.sysid, cfg.settings.compid, on_write)
    sender = m.MAVLink(None, 255, 190)

    def script(t: float, fds) -> None:
        v = server.ap.vehicle
        steps[0] += 1
        if run.non_finite_from is None and not (np.isfinite(v.state).all() and np.isfinite(v.applied).all()
                                                and np.isfinite(v.dist).all()):
            run.non_finite_from = server.ap.t_us / 1e6
        if todo and t < fuzz_s:
            sender.srcSystem, sender.srcComponent = 255, 190
            transport.incoming.extend(msg.pack(sender) for msg in _companion_of_sitl(personality, rate_hz, steps[0]))
            for _ in range(per_step):
                if not todo:
                    break
                msg = hostile.message(todo.pop())
                run.sent_types.add(msg.get_type())
                transport.incoming.append(hostile.datagram(msg, sender))
        elif not clean["sent"] and t >= fuzz_s:
            clean["sent"] = True
            sender.srcSystem, sender.srcComponent = 255, 190
            for msg in (m.MAVLink_param_request_read_message(1, 1, b"SIM_CNT_INTERNAL", -1),
                        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       m.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)):
                transport.incoming.append(msg.pack(sender))

    clock = FakeWallClock(None, script, until=fuzz_s + 1.0)
    with mock.patch.object(server_module, "open_link", lambda *a, **kw: link):
        server = server_module.Server(cfg, ["udpin:127.0.0.1:0"], clock="realtime", rate_hz=rate_hz,
                                      log_dir=str(work / "log"), monotonic=clock)
    clock.server = server
    server.waiter = clock
    pers = PERSONALITIES[personality]
    hostile = Hostile(rng, [md.custom_mode for md in pers.modes], [p.name for p in server.ap.params.table.params],
                      SITL_COMMANDS)
    try:
        server.serve()
    except Exception:  # noqa: BLE001 - a crash is what this counts
        run.crash = traceback.format_exc()
    ap = server.ap
    run.left = len(todo)
    run.internal_errors = ap.counters["internal_errors"]
    run.events = (work / "log" / "events.txt").read_text()
    run.rx_messages, run.crc_errors, run.bad_frames = link.stats.rx_messages, link.stats.crc_errors, \
        link.stats.bad_frames
    run.t_us = ap.t_us
    return run


def sitl_target(frames: int, seed, frames_per_step: int = 10, rate_hz: float = 100.0) -> dict:
    """`frames` hostile frames, split between the four personality and start cases; the figures."""
    n_classes, n_handled = len(m.mavlink_map), len(SITL_HANDLED)
    per_case = frames // len(SITL_CASES)
    # As the test's mix: a third of the frames spread over every class, two thirds over the handled ones.
    rounds = max(1, round(per_case / 3 / n_classes))
    repeats = max(1, round((per_case - rounds * n_classes) / n_handled))
    fuzz_s = math.ceil((rounds * n_classes + repeats * n_handled) / frames_per_step) / rate_hz
    out = Counter()
    with tempfile.TemporaryDirectory() as tmp:
        for personality, start in SITL_CASES:
            work = Path(tmp) / f"{personality}-{start}"
            work.mkdir()
            r = fuzz_sitl(work, personality, start, seed, rounds, repeats, fuzz_s, rate_hz)
            pv = [g for g in r.answers if g.get_type() == "PARAM_VALUE" and g.param_id == "SIM_CNT_INTERNAL"]
            print(f"{personality:9s} {start:8s}: {r.n_sent} frames over {fuzz_s:g} s, {r.rx_messages} messages "
                  f"whole, {r.crc_errors} bad CRC, {r.bad_frames} bad frames; crash {'yes' if r.crash else 'no'}, "
                  f"internal errors {r.internal_errors}, non-finite state "
                  f"{'none' if r.non_finite_from is None else f'from {r.non_finite_from:g} s'}, heartbeat every "
                  f"second {r.heartbeat_every_second}, answers after {bool(pv and pv[0].param_value == 0.0)}")
            if r.crash:
                print(r.crash)
            out.update(frames=r.n_sent, crashes=bool(r.crash), internal_errors=r.internal_errors,
                       non_finite=r.non_finite_from is not None, silent=not r.heartbeat_every_second,
                       deaf=not (pv and pv[0].param_value == 0.0))
    return dict(out)


# --- the companion -------------------------------------------------------------------------------------------

COMPANION_HANDLED = ("HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "EXTENDED_SYS_STATE", "PARAM_VALUE", "TIMESYNC",
                     "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "DEBUG_VECT", "SYSTEM_TIME",
                     "HIGHRES_IMU")
# The autopilot (1, 1) claims most frames, so they pass the companion's source filter.
AUTOPILOT_SOURCES = ((1, 1, 1, 1, 2, 255), (1, 1, 1, 0, 190))
SETPOINT_TYPES = ("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")
PX4_OFFBOARD = 393216  # PX4's OFFBOARD custom mode
FLIGHT_S = 30.0  # the companion's flight: a fresh one after this, or after a verdict


class CompanionRig:
    """The companion's Session and FlightLoop (lockstep, actuator setpoints, the watchdog) on a memory link,
    engaged in OFFBOARD, against a plant stepped with each setpoint; `feed(datagrams)` runs one step."""

    def __init__(self, scn, reference, on_write):
        from companion.flightlog import FLIGHT_COLUMNS, FlightLog
        from companion.mavlink.adapters import ActuatorAdapter
        from companion.mavlink.flight import FlightLoop
        from companion.mavlink.session import Session
        from companion.mavlink.watchdog import Watchdog
        from sitl.harness import memory_link
        from slungload.contract import Normalization
        from slungload.io.schema import MavlinkSettings, WatchdogSettings
        from slungload.plant import Plant

        self.link, self.transport = memory_link(1, 191, on_write)
        self.now = 0.0
        p = scn.model.as_array()
        self.wd = Watchdog(WatchdogSettings(), p, True, warn=lambda text: None)
        self.session = Session(self.link, MavlinkSettings(link_lost_s=1e9), clock=lambda: self.now,
                               watchdog=self.wd, lockstep=True)
        ctrl = scn.build_controller()
        self.norm = Normalization(u1_max=scn.limits.u1_max, tau_max=scn.limits.tau_max)
        adapter = ActuatorAdapter(self.session.mav, 1, 1, self.norm)
        self.loop = FlightLoop(self.session, ctrl, reference, adapter, p, True,
                               FlightLog(FLIGHT_COLUMNS), clock=lambda: self.now)
        self.session.on_state = self.loop
        self.wd.engage("OFFBOARD")
        self.plant = Plant(scn.plant, scn.plant_rate_hz, scn.plant_limits.u1_max, scn.plant_limits.tau_max,
                           scn.initial_state())
        self.period_ms = int(round(1000 / ctrl.rate_hz))


def _state_set(ap, state, t_ms: int, heartbeat: bool) -> list[bytes]:
    """The autopilot's legit datagrams of one step: a state set (and a heartbeat), then SYSTEM_TIME (the tick)."""
    from slungload import frames as fr

    s = fr.mavlink_from_state(state)
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED
    msgs = [ap.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, PX4_OFFBOARD, m.MAV_STATE_ACTIVE)] \
        if heartbeat else []
    msgs += [ap.local_position_ned_encode(t_ms, s["x"], 0.0, s["z"], s["vx"], 0.0, s["vz"]),
             ap.attitude_encode(t_ms, 0.0, s["pitch"], 0.0, 0.0, s["pitch_rate"], 0.0),
             ap.debug_vect_encode(b"PAYLOAD", t_ms * 1000, s["payload_angle"], s["payload_rate"], math.nan),
             ap.system_time_encode(0, t_ms)]
    return [msg.pack(ap) for msg in msgs]


@dataclass
class CompanionRun:
    """What the fuzzed companion did."""

    n_sent: int = 0
    steps: int = 0
    flights: int = 1
    verdicts: Counter = field(default_factory=Counter)  # by the watchdog's verdict class
    stops: Counter = field(default_factory=Counter)  # flights the loop stopped itself (its stop_reason), by reason
    crashes: list = field(default_factory=list)  # tracebacks of exceptions that are not the companion's
    internal_errors: list = field(default_factory=list)  # the companion's own errors that are not verdicts
    sent: Counter = field(default_factory=Counter)  # frames the companion sent, by type
    non_finite: Counter = field(default_factory=Counter)  # frames with a non-finite float, by type
    setpoints: int = 0

    @property
    def non_finite_setpoints(self) -> int:
        return sum(self.non_finite[t] for t in SETPOINT_TYPES)


def fuzz_companion(frames: int, seed, frames_per_step: int = 1, scenario: str = "demo") -> CompanionRun:
    """`frames` hostile frames to the companion, `frames_per_step` with each step of its legit state stream."""
    from companion.config import load as load_scenario
    from companion.mavlink.session import SessionError
    from companion.mavlink.watchdog import Verdict
    from slungload.contract import CH_PITCH, CH_THROTTLE
    from slungload.errors import CompanionError
    from slungload.references import GridReference

    scn = load_scenario(scenario)
    reference = GridReference(scn.reference, scn.build_controller().rate_hz, FLIGHT_S)
    rng = random.Random(f"{seed}-companion")
    n_classes, n_handled = len(m.mavlink_map), len(COMPANION_HANDLED)
    rounds = max(1, round(frames / 3 / n_classes))
    repeats = max(1, round((frames - rounds * n_classes) / n_handled))
    todo = schedule(rng, COMPANION_HANDLED, rounds, repeats)[:frames]
    run = CompanionRun(n_sent=len(todo))
    parser = m.MAVLink(None)
    last_controls = []

    def on_write(data: bytes) -> None:
        for _, frame in split_frames(data):
            msg = parser.decode(bytearray(frame))
            kind = msg.get_type()
            run.sent[kind] += 1
            if non_finite(msg):
                run.non_finite[kind] += 1
            if kind == "SET_ACTUATOR_CONTROL_TARGET":
                last_controls.append(msg.controls)

    hostile = Hostile(rng, [PX4_OFFBOARD, 50593792, 65536, 0, 4], ["MPC_THR_HOVER", "COM_OF_LOSS_T", "SIM_LS_RATE"],
                      (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_REQUEST_MESSAGE),
                      AUTOPILOT_SOURCES)
    ap = m.MAVLink(None, srcSystem=1, srcComponent=1)
    sender = m.MAVLink(None, 1, 1)
    rig = CompanionRig(scn, reference, on_write)
    t_ms = 1000
    while todo:
        datagrams = _state_set(ap, rig.plant.state.copy(), t_ms, t_ms % 1000 == 0)
        for _ in range(frames_per_step):
            if todo:
                datagrams.insert(rng.randrange(len(datagrams)), hostile.datagram(hostile.message(todo.pop()), sender))
        rig.transport.incoming.extend(datagrams)
        rig.now += rig.period_ms * 1e-3
        last_controls.clear()
        run.steps += 1
        ended = None
        try:
            rig.session.pump()
        except Verdict as exc:
            run.verdicts[type(exc).__name__] += 1
            ended = exc
        except (CompanionError, SessionError) as exc:
            run.internal_errors.append(f"{type(exc).__name__}: {exc}")
            ended = exc
        except Exception:  # noqa: BLE001 - a crash is what this counts
            run.crashes.append(traceback.format_exc())
            ended = True
        if ended is None and rig.loop.finished(rig.now):
            reason = rig.loop.stop_reason
            run.stops["flown" if reason is None else reason.split(":")[0]] += 1
            ended = True
        if ended is not None or not np.isfinite(rig.plant.state).all() or abs(rig.plant.state[2]) > 1e3:
            rig = CompanionRig(scn, reference, on_write)  # the next flight
            run.flights += 1
            t_ms = 1000
            continue
        if last_controls:
            c = last_controls[-1]
            rig.plant.step(rig.norm.thrust(c[CH_THROTTLE]), rig.norm.torque(c[CH_PITCH]),
                           duration=rig.period_ms * 1e-3)
        t_ms += rig.period_ms
    run.setpoints = sum(run.sent[t] for t in SETPOINT_TYPES)
    return run


def companion_target(frames: int, seed) -> dict:
    r = fuzz_companion(frames, seed)
    print(f"companion: {r.n_sent} hostile frames over {r.steps} steps in {r.flights} flights; verdicts "
          f"{dict(r.verdicts)}; loop stops {dict(r.stops)}; sent {sum(r.sent.values())} frames, {r.setpoints} "
          f"setpoints; non-finite {dict(r.non_finite)}; crashes {len(r.crashes)}, internal errors "
          f"{len(r.internal_errors)}")
    for text in r.crashes[:3] + r.internal_errors[:3]:
        print(text)
    return dict(frames=r.n_sent, crashes=len(r.crashes), internal_errors=len(r.internal_errors),
                non_finite=r.non_finite_setpoints)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", choices=("sitl", "companion"), required=True)
    ap.add_argument("--frames", type=int, default=None, help="hostile frames (default: sitl 10^6, companion 10^5)")
    ap.add_argument("--seed", default="12")
    a = ap.parse_args()
    if a.target == "sitl":
        out = sitl_target(a.frames or 1_000_000, a.seed)
        bad = out["crashes"] + out["internal_errors"] + out["non_finite"] + out["silent"] + out["deaf"]
    else:
        out = companion_target(a.frames or 100_000, a.seed)
        bad = out["crashes"] + out["internal_errors"] + out["non_finite"]
    print(f"# benchmarks/fuzz.py --target {a.target} --frames {out['frames']} --seed {a.seed}: {out}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
