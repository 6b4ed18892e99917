"""`companion run`: fly a scenario against an autopilot (the SITL, or a real one over a serial link).

Exit codes (docs/mavlink.md): 0 flown and left safe; 1 error; 2 bad arguments or config (also a link
budget that does not fit); 3 autopilot link lost; 4 the autopilot refused (arming, mode); 5 a wait timed
out; 130 interrupted (Ctrl-C or SIGTERM; the vehicle is left safe first).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path


from slungload.io import affinity
from slungload.contract import PAYLOAD_NAME  # noqa: F401  (the contract the state comes from)
from slungload.errors import CompanionError, ConfigError
from slungload.io.config import add_set_argument
from slungload.io.endpoints import parse_mavlink_endpoint
from slungload.io.link import mavlink, open_link
from slungload.io.tlog import TlogWriter
from slungload.references import GridReference

from companion.argtypes import positive_seconds
from companion.flightlog import FLIGHT_COLUMNS, FlightLog
from companion.mavlink import budget
from companion.mavlink.adapters import ADAPTERS, InnerLoopModel
from companion.mavlink.flight import FlightLoop, Neutral, leave_safe, normalization, stream_for, wait_state
from companion.mavlink.session import MODES, LinkLost, Refused, Session, SessionError
from companion.metrics import summarize
from companion.runlog import params_dict, write_log, write_summary
from companion.telemetry import TelemetryPublisher
from slungload.io import telemetry as telemetry_config

# Streams a companion does not need at the control rate; turned off so neither side spends time on them.
UNUSED_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU)
STATE_STREAMS = (("LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAV_DATA_STREAM_POSITION),
                 ("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAV_DATA_STREAM_EXTRA1),
                 ("DEBUG_VECT", mavlink.MAVLINK_MSG_ID_DEBUG_VECT, None))
SETPOINT_MESSAGE = {"actuator": "SET_ACTUATOR_CONTROL_TARGET", "rates": "SET_ATTITUDE_TARGET",
                    "attitude": "SET_ATTITUDE_TARGET"}
# Attitude-loop gain parameters [1/s]: for a P attitude loop this is its bandwidth.
ATTITUDE_GAIN_PARAM = {"px4": "MC_PITCH_P", "ardupilot": "ATC_ANG_PIT_P"}
RATE_BANDWIDTH_PARAM = "SIM_RATE_BW"  # the SITL's rate-loop bandwidth (real autopilots: set mavlink.rate_loop_bandwidth)
GUID_OPTIONS_THRUST = 8  # ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not climb rate


# MAV_SEVERITY -> telemetry event severity.
SEVERITY = {0: "critical", 1: "critical", 2: "critical", 3: "error", 4: "warning", 5: "notice", 6: "info", 7: "debug"}


class Interrupted(BaseException):
    """Ctrl-C or SIGTERM: unwind through the `finally` that leaves the vehicle safe."""


def say(text: str) -> None:
    print(f"companion: {text}", file=sys.stderr, flush=True)


def _on_signal(signum, frame):
    raise Interrupted(signal.Signals(signum).name)


def inner_loop_model(session: Session, scn, ms) -> InnerLoopModel:
    att = ms.attitude_loop_bandwidth or session.read_param(ATTITUDE_GAIN_PARAM.get(session.autopilot, "")) or 0.0
    rate = ms.rate_loop_bandwidth or session.read_param(RATE_BANDWIDTH_PARAM) or 0.0
    if not (att > 0 and rate > 0):
        raise SessionError("the rates/attitude setpoints need the autopilot's loop bandwidths: set "
                           "mavlink.attitude_loop_bandwidth and mavlink.rate_loop_bandwidth [rad/s]")
    return InnerLoopModel(I_theta=scn.model.I_theta, rate_bandwidth=rate, attitude_bandwidth=att)


def request_streams(session: Session, rate_hz: float) -> None:
    for msg_id in UNUSED_STREAMS:
        session.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)  # a refusal changes nothing
    for name, msg_id, legacy in STATE_STREAMS:
        if session.request_message_interval(msg_id, rate_hz):
            continue
        if legacy is None:
            raise Refused(f"the autopilot refused to stream {name} at {rate_hz:g} Hz (SET_MESSAGE_INTERVAL)")
        session.request_data_stream(legacy, rate_hz)


def link_plan(rate_hz: float, setpoint: str) -> budget.Plan:
    return budget.Plan(rate_hz, tuple(n for n, _, _ in STATE_STREAMS), (SETPOINT_MESSAGE[setpoint],),
                       {"HEARTBEAT": 1, "SYS_STATUS": 1, "TIMESYNC": 1, "STATUSTEXT": 1},
                       {"HEARTBEAT": 1, "TIMESYNC": 1})


def take_off(session: Session, altitude: float, mission, hold_thrust) -> None:
    """Arm and climb to `altitude` (paper z, up) with the autopilot's takeoff, then hold."""
    say(f"arming (up to {session.settings.arm_timeout_s:g} s while the autopilot gets ready)")
    session.arm()
    say(f"taking off to {altitude:.2f} m")
    result = session.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, altitude)
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise Refused(f"takeoff refused ({result}): {session.latest_reason(session.clock() - 2)}")

    def at_altitude():
        pos = session.assembler.samples.get("position")
        return pos is not None and abs(-pos.values[2] - altitude) < 0.1 and abs(pos.values[3]) < 0.1

    session.wait(at_altitude, mission.takeoff_timeout_s, f"the vehicle at {altitude:.2f} m")
    session.set_mode(MODES[session.autopilot]["hold"])
    end = session.clock() + mission.hold_before_s
    session.wait(lambda: session.clock() >= end, mission.hold_before_s + 5, "the hold before engaging")


def run(args) -> int:
    from companion.config import load as load_scenario

    scn = load_scenario(args.config, overrides=args.overrides)
    ms = scn.settings["mavlink"]
    mission = scn.settings["mission"]
    setpoint = args.setpoint or ms.setpoint
    duration = args.duration or mission.duration_s or scn.duration
    if getattr(args, "busy_poll", False) and not args.lockstep:
        raise ConfigError("--busy-poll", "applies to --lockstep only (in real time the loop waits for the period)")
    endpoint = parse_mavlink_endpoint(args.connect)
    controller = scn.build_controller()
    rate = controller.rate_hz
    state_rate = ms.state_rate_hz or rate
    if endpoint.kind == "serial":
        report = budget.check(link_plan(state_rate, setpoint), args.baud)
        say(f"link budget: {100 * report['use']:.0f} % of {args.baud} baud at {state_rate:g} Hz")
    out = Path(args.log) if args.log else Path("runs") / f"{scn.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)

    tele_cfg = telemetry_config.apply_arguments(scn.settings["telemetry"], args)
    tlog = TlogWriter()
    link = open_link(endpoint, source_system=ms.system_id, source_component=ms.component_id, baud=args.baud)
    link.tlog = tlog  # in memory during the flight, written at the end
    # In lockstep the loop runs several times faster than real time: rates on the wall clock keep live
    # consumers at the configured rate without the publishing thread taking the loop's time (every step is
    # in the flight log anyway).
    tele = TelemetryPublisher(tele_cfg, pace=tele_cfg.resolved_pace(args.lockstep))

    def on_event(text: str, severity: int) -> None:
        say(f"autopilot: {text}")
        tele.event(f"autopilot: {text}", SEVERITY.get(severity, "info"))

    def phase(name: str, mode: str | None = None) -> None:
        # The heartbeat (1 Hz) may not show a mode change yet: a phase that made one names it.
        tele.status(link="up", session=name, mode=mode or session.mode, armed=session.armed)
        tele.event(f"companion: {name}", "info")

    session = Session(link, ms, on_event=on_event, busy_poll=getattr(args, "busy_poll", False))
    unpinned = None
    if getattr(args, "pin_cpu", None) is not None:
        try:
            # After the telemetry publisher: its sender thread keeps the other CPUs.
            unpinned = affinity.pin_this_thread(args.pin_cpu)
        except (OSError, ValueError) as exc:
            tele.close()
            link.close()
            raise ConfigError("--pin-cpu", f"cannot run on CPU {args.pin_cpu}: {exc}") from None
    log = FlightLog(FLIGHT_COLUMNS)
    loop = None
    engaged = False
    left = None
    outcome = {"result": "error"}
    old_term = signal.signal(signal.SIGTERM, _on_signal)
    old_int = signal.signal(signal.SIGINT, _on_signal)
    code = 1
    try:
        kind = session.connect()
        phase("connected")
        say(f"connected to {kind} system {session.target_system} component {session.target_component}, "
            f"mode {session.mode}, {'armed' if session.armed else 'disarmed'}")
        if args.autopilot != "auto" and kind != args.autopilot:
            raise SessionError(f"--autopilot {args.autopilot} but the heartbeat says {kind}")
        if kind not in MODES:
            raise SessionError(f"autopilot kind {kind!r} is not supported (px4 or ardupilot)")
        norm, source = normalization(session, scn.model.hover_thrust, scn.limits.tau_max, ms.hover_throttle)
        say(f"thrust normalization from {source}: u1_max = {norm.u1_max:.2f} N, hover throttle "
            f"{norm.hover_throttle(scn.model.hover_thrust):.3f}; torque max {norm.tau_max:g} N m")
        inner = None
        if setpoint != "actuator":
            inner = inner_loop_model(session, scn, ms)
            say(f"autopilot loops: attitude {inner.attitude_bandwidth:g} rad/s, rate {inner.rate_bandwidth:g} rad/s")
            if kind == "ardupilot":
                opts = session.read_param("GUID_OPTIONS")
                if opts is None or not int(opts) & GUID_OPTIONS_THRUST:
                    raise SessionError(f"ArduPilot GUID_OPTIONS = {opts}: set bit 3 ({GUID_OPTIONS_THRUST}) so "
                                       "SET_ATTITUDE_TARGET thrust is thrust, not a climb rate")
        adapter = ADAPTERS[setpoint](session.mav, session.target_system, session.target_component, norm, inner)
        request_streams(session, state_rate)
        wait_state(session, 5.0)
        # Compile (or load from numba's cache) the controller kernel now: a first step that takes 0.2 s would
        # leave the state stale in real time.
        controller.compute(0.0, scn.initial_state(), scn.reference.sample(0.0))
        controller.reset()
        neutral = Neutral(session, adapter, scn.model.hover_thrust)
        if args.lockstep:
            session.on_state = neutral  # keep the SITL's clock running while we wait for anything
        start = mission.start
        if start == "auto":
            start = "airborne" if session.armed else "ground"
        if start == "ground":
            if not args.arm:
                raise SessionError("the vehicle is on the ground: pass --arm to arm and take off")
            phase("takeoff")
            take_off(session, float(scn.reference.sample(0.0)[7]), mission, neutral)
        elif not session.armed:
            raise SessionError("mission.start = airborne but the vehicle is not armed")
        say(f"streaming setpoints for {mission.preroll_s:g} s before {MODES[kind]['offboard']}")
        phase("preroll")
        stream_for(session, neutral, mission.preroll_s, args.lockstep)
        reference = GridReference(scn.reference, rate, duration + 5.0)
        # Telemetry off: the loop builds no samples at all for it.
        loop = FlightLoop(session, controller, reference, adapter, scn.model.as_array(), args.lockstep, log,
                          telemetry=tele if tele_cfg.enabled else None)
        loop.duration = duration
        session.on_state = loop  # from the mode request on, every state set is the controller's
        try:
            session.set_mode(MODES[kind]["offboard"])
        except Refused:
            session.on_state = neutral
            raise
        engaged = True
        phase("flying", MODES[kind]["offboard"])
        say(f"{MODES[kind]['offboard']}: flying {scn.name} with {controller.name} at {rate:g} Hz "
            f"({setpoint} setpoints) for {duration:g} s")
        # Wall-clock deadline: real time takes the flight's length; lockstep as long as the link allows.
        budget_s = 30.0 + (duration * rate * 0.02 if args.lockstep else 1.5 * duration)
        session.wait(lambda: loop.finished(session.clock()), budget_s, "the flight to end")
        if loop.stop_reason:
            raise SessionError(f"flight stopped: {loop.stop_reason}")
        left = leave_safe(session, mission.on_complete, MODES[kind], loop)
        engaged = False
        session.on_state = neutral if args.lockstep else None
        phase(left)
        say(left)
        if mission.on_complete == "land":
            session.wait(lambda: not session.armed, mission.land_timeout_s, "landing and disarm")
            say("landed and disarmed")
        outcome = {"result": "ok"}
        code = 0
    except Interrupted as exc:
        outcome = {"result": "interrupted", "reason": str(exc)}
        say(f"interrupted ({exc})")
        code = 130
    except CompanionError as exc:
        outcome = {"result": "error", "reason": str(exc)}
        say(f"error: {exc}")
        code = exc.exit_code
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
        if engaged:
            try:
                left = leave_safe(session, mission.on_error, MODES[session.autopilot], loop)
            except LinkLost as exc:
                # The state went stale because the autopilot went silent: that is the failure to report.
                left = f"could not leave offboard: {exc}"
                if code != 130:
                    code = exc.exit_code
                    outcome = {"result": "error", "reason": str(exc)}
            except CompanionError as exc:
                left = f"could not leave offboard: {exc}"
            say(left)
        link.close()
        if unpinned is not None:
            affinity.unpin_this_thread(unpinned)  # `companion demo` goes on in this thread (the report)
        tele.status(link="closed", session=outcome["result"])
        tele.close()
        wall = (loop.wall_end or time.monotonic()) - loop.wall_start if loop is not None and loop.wall_start else None
        write_flight(out, scn, log, loop, session, tlog, outcome, setpoint, left, duration, wall)
        say(f"wrote {out}")


    return code


def write_flight(out: Path, scn, log: FlightLog, loop, session: Session, tlog: TlogWriter, outcome: dict,
                 setpoint: str, left, duration: float, wall_s: float | None) -> None:
    arr = log.array()
    write_log(out / "log.csv", arr, FLIGHT_COLUMNS)
    # Metrics over the mission (the log goes on while the mode change after it is pending).
    mission = arr[arr[:, 0] <= duration + 1e-9] if len(arr) else arr
    summary = summarize(mission[:, : len(FLIGHT_COLUMNS) - 2], scn.disturbance_start) if len(mission) > 1 else {}
    summary.update({
        "name": scn.name, "config": scn.path, "controller": scn.controller.type,
        "controller_rate_hz": scn.controller.rate_hz, "setpoint": setpoint, "autopilot": session.autopilot,
        "model": params_dict(scn.model), "plant": params_dict(scn.plant), "outcome": outcome, "left_vehicle": left,
        "loop": loop.stats.as_dict() if loop is not None else None,
        "link": session.link.stats.as_dict(), "session_counts": dict(session.counts),
        "timesync_offset_ns": session.timesync.offset_ns,
        "flight_s": float(mission[-1, 0]) if len(mission) else 0.0,
        "wall_time_s": wall_s,
        "real_time_factor": (float(mission[-1, 0]) / wall_s) if wall_s and len(mission) else None,
    })
    write_summary(out / "summary.json", summary)
    tlog.save(out / "session.tlog")


def add_parser(sub) -> None:
    r = sub.add_parser("run", help="fly a scenario over MAVLink (the SITL or a real autopilot)")
    r.add_argument("--connect", required=True, help="endpoint: udpout:127.0.0.1:14540, tcp:127.0.0.1:5760, "
                                                    "udpin:127.0.0.1:14550, or a serial device")
    r.add_argument("--baud", type=int, default=921600, help="serial baud rate (default 921600)")
    r.add_argument("--config", required=True, help="scenario: a shipped name (paper, demo, ...) or a TOML file")
    add_set_argument(r)
    r.add_argument("--setpoint", choices=tuple(ADAPTERS), help="override mavlink.setpoint")
    r.add_argument("--autopilot", choices=("auto", "px4", "ardupilot"), default="auto")
    r.add_argument("--arm", action="store_true", help="arm and take off when the vehicle is on the ground")
    r.add_argument("--duration", type=positive_seconds, help="flight length [s] (default mission.duration_s or simulation.duration)")
    r.add_argument("--log", help="run directory (default runs/NAME-TIMESTAMP)")
    r.add_argument("--lockstep", action="store_true",
                   help="the autopilot is the SITL in lockstep: keep its clock running during every wait")
    affinity.add_arguments(r, "control thread", "the next state set")
    telemetry_config.add_arguments(r)
    r.set_defaults(func=run)
