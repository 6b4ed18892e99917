"""The MAVLink face of the SITL: what PX4 or ArduPilot say and answer, over any number of links.

`Autopilot` owns the `Vehicle` and one `Session` per link, and dispatches:
each incoming message to its handler (`handle`: setpoints and the RC throttle override to
the vehicle, commands to `sitl.commands`, parameters to `sitl.parameters`, stream requests
to `sitl.streams`), each step to the vehicle, the sensor model
(`sitl.sensors`) and the streams (`step`).  It does no waiting: the clocks are
in `sitl.server`.  docs/mavlink.md describes the protocol, docs/sitl.md the
modules.

With ``[sitl.link]`` delays a link's messages pass through `sitl.linkdelay.DelayLine`s in autopilot time:
what arrives is held (`hold`) and handled when due, at the start of the first step at or after it; what is
sent is held by the session's `sitl.streams.DelayedLink`.  With no delay on a direction nothing is held.
``[sitl.faults]`` makes those lines `sitl.faults.FaultLine`s (an uplink's in a `sitl.faults.Uplink`).
"""

from __future__ import annotations

import math
import time
import traceback

from sitl import faults, sensors
from sitl.commands import Commands
from sitl.parameters import Parameters, build_table
from sitl.sensors import PayloadSystem, Sensors, StateMessages
from sitl.signing import refuse_setup_without_key
from sitl.streams import DelayedLink, Session, Streams
from sitl.vehicle import Vehicle
from slungload.contract import ACTUATOR_GROUP
from slungload.io.dialect import mavlink, telemetry_severity
from slungload.io.link import Link

STATUSTEXT_REPEAT_S = 1.0  # the same refusal is reported at most once a second (all are counted)
STATUSTEXT_CHUNK = 50  # bytes of text per STATUSTEXT

# Whom a message must be addressed to: None (anyone), the system, or the system and component.
ANY, SYSTEM, COMPONENT = None, "system", "component"
# The messages that tick the lockstep clock (when addressed to us), valid or not.
SETPOINTS = frozenset(("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"))


class Autopilot:
    """The protocol state machine; `vehicle` is the flight logic and physics underneath.

    `monotonic` is the wall clock that limits repeated STATUSTEXTs (injectable for tests).
    """

    def __init__(self, cfg, rate_hz: float, links: list[Link], lockstep: bool, truth_log=None, event_log=None,
                 truth_pub=None, monotonic=time.monotonic):
        self.cfg = cfg
        self.settings = s = cfg.settings
        self.vehicle = Vehicle(cfg.world, s, rate_hz)
        if truth_log is not None:
            truth_log.attach(self.vehicle)
        self.pers = self.vehicle.pers
        self.px4 = self.pers.name == "px4"
        self.sysid, self.compid = s.sysid, s.compid
        self.lockstep = lockstep
        self.truth_log = truth_log
        self.event_log = event_log
        self.truth_pub = truth_pub  # slungload.io.telemetry.TruthPublisher: the true state for monitors
        self.monotonic = monotonic
        self.sessions = [self._session(i, link, s) for i, link in enumerate(links)]
        self._uplink_held = any(sess.up is not None for sess in self.sessions)
        self._downlink_held = any(sess.held is not None for sess in self.sessions)
        r = self.vehicle.rate_hz
        self._rate_int = int(r) if float(r).is_integer() and 1_000_000 % int(r) == 0 else 0
        self.counters = {"wrong_target": 0, "unsupported_commands": 0, "ignored_messages": 0, "bad_params": 0,
                         "bad_commands": 0, "internal_errors": 0}
        self._said: dict[str, float] = {}
        self._statustext_id = 0
        self.unix_at_boot_us = int(time.time() * 1e6)
        v = self.vehicle
        self.sensors = Sensors(s.noise, s.payload_sensor, v.rate_hz, v.params.g)
        self.state_msgs = StateMessages(v.is_3d, s.payload_sensor.enabled)
        # The payload's position as a second system ([sitl.payload_position]), None when off.
        self.payload_system = PayloadSystem(s.payload_position, s.home, v.rate_hz, v.params.l, s.noise.seed) \
            if s.payload_position.enabled else None
        self.streams = Streams(self.sessions, s.streams, s.streams_at_boot, self.stream_message, lambda: self.t_us,
                               tick=self._tick_message if lockstep else None, phase_s=s.stream_phase,
                               max_rate_hz=s.max_stream_rate_hz if self.px4 else 0.0,
                               loop_rate_hz=0.0 if self.px4 else s.loop_rate_hz,
                               absent=() if s.payload_sensor.enabled else ("payload",),
                               others=self._payload_frames if self.payload_system is not None else None)
        self.params = Parameters(
            build_table(s, self.vehicle, self.px4, self.sysid, self.compid, self.counters, self.link_total,
                        self.streams.set_default_rate),
            self.sessions, self.counters, self.say, self.px4)
        self.commands = Commands(self.vehicle, self.streams, self.counters, self.say, self.flush_events, {
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda: sensors.autopilot_version(self.px4),
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION:
                lambda: sensors.flight_information(self.vehicle, self.unix_at_boot_us, self.t_us),
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: lambda: sensors.gps_global_origin(s.home, self.t_us)})
        # Message type -> (whom it must be addressed to, handler(sess, msg) -> True if it was a setpoint).
        self._handlers = {
            "SET_ACTUATOR_CONTROL_TARGET": (COMPONENT, self._on_actuator),
            "SET_ATTITUDE_TARGET": (COMPONENT, self._on_attitude),
            "SET_POSITION_TARGET_LOCAL_NED": (COMPONENT, self._on_position_target),
            "COMMAND_LONG": (COMPONENT, self.commands.on_command),
            "COMMAND_INT": (COMPONENT, self.commands.on_command),
            "SET_MODE": (SYSTEM, self.commands.on_set_mode),
            "PARAM_REQUEST_LIST": (COMPONENT, self.params.on_list),
            "PARAM_REQUEST_READ": (COMPONENT, self.params.on_read),
            "PARAM_SET": (COMPONENT, self.params.on_set),
            "REQUEST_DATA_STREAM": (COMPONENT, self.streams.request_data_stream),
            "MISSION_REQUEST_LIST": (COMPONENT, self._on_mission_list),
            "RC_CHANNELS_OVERRIDE": (COMPONENT, self._on_rc_override),
            "TIMESYNC": (ANY, self._on_timesync),
            "SETUP_SIGNING": (COMPONENT, self._on_setup_signing),
            "HEARTBEAT": (ANY, self._on_heartbeat), "SYSTEM_TIME": (ANY, _ignore), "PING": (ANY, _ignore),
        }
        self.signing = None  # a sitl.signing.SitlSigning when the SITL has a key (set by the server)
        self.steps = 0
        self._epoch_started = False
        self.measure()

    def _session(self, i: int, link: Link, s) -> Session:
        """The session of the i-th link, with a line on each direction that [sitl.link] delays or [sitl.faults]
        disturbs (`sitl.faults.lines`)."""
        up, down = faults.lines(i, s, int(round(1e6 / self.vehicle.rate_hz)))
        sess = Session(link, up=up)
        if down is not None:
            sess.held = sess.link = DelayedLink(link, down, lambda: self.t_us)
        return sess

    def link_total(self, name: str) -> int:
        return sum(getattr(sess.link.stats, name) for sess in self.sessions)

    # --- time ----------------------------------------------------------------------------------------------------

    @property
    def t_us(self) -> int:
        """The autopilot clock [us], exact for any rate (no accumulated rounding)."""
        return self.vehicle.boot_ticks * 1_000_000 // self._rate_int if self._rate_int else \
            int(round(self.vehicle.t_boot * 1e6))

    # --- messages out --------------------------------------------------------------------------------------------

    def measure(self) -> None:
        """Sample the sensors after a step into the state set that the streams send: the 3D state in a 3D world,
        the paper-frame state in the plane."""
        v = self.vehicle
        if v.is_3d:
            meas = self.sensors.sample3d(self.t_us, v.state3d, v.specific_force_frd(), v.tension)
        else:
            xdd, zdd, tension = v.sensed()
            meas = self.sensors.sample(self.t_us, v.state, xdd, zdd, tension)
        self.state_msgs.fill(meas)

    def _payload_frames(self) -> list:
        """The payload system's frames after this step (packed with its own ids)."""
        v = self.vehicle
        return self.payload_system.frames(self.t_us, v.state3d, v.home_ned[2])

    def heartbeat(self):
        return sensors.heartbeat(self.vehicle, self.pers.autopilot, self.px4)

    def stream_message(self, key: str) -> tuple:
        """The messages of stream `key` as they are now."""
        msgs = self.state_msgs.by_stream.get(key)
        return msgs if msgs is not None else (self._status_message(key),)

    def _status_message(self, key: str):
        v = self.vehicle
        home = self.settings.home
        sm = self.state_msgs
        if key == "sys_status":
            return sensors.sys_status(v, self.link_total, self.counters["wrong_target"])
        if key == "global_position_int":
            return sensors.global_position_int(home, sm.local_position_ned, v.home_ned[2], sm.attitude.yaw)
        if key == "gps_raw_int":
            return sensors.gps_raw_int(home, sm.local_position_ned, v.warmed_up)
        if key == "home_position":
            return sensors.home_position(home, v, self.t_us)
        if key == "extended_sys_state":
            return sensors.extended_sys_state(v)
        if key == "battery_status":
            return sensors.battery_status(v)
        return sensors.system_time(self.unix_at_boot_us, self.t_us)

    def _tick_message(self):
        return sensors.system_time(self.unix_at_boot_us, self.t_us)

    def send_due(self) -> None:
        """After a step: the vehicle's events, then every stream due."""
        self.flush_events()
        self.streams.send_due()

    def send_state_set(self) -> None:
        """The lockstep keep-alive: everything the link delays still hold (autopilot time stands still while no
        setpoint comes, so nothing would ever fall due), then the current state set of every streamed state
        message, whether due or not."""
        if self._uplink_held:
            for sess in self.sessions:
                if sess.up is not None:
                    for m in sess.up.pop_all():
                        self.handle(sess, m)
        self.streams.send_state_set(self.state_msgs.by_stream)

    def release(self) -> None:
        """Real time, between steps: what the downlink delays have made due."""
        if self._downlink_held:
            self.streams.release()

    def send_heartbeat(self) -> None:
        hb = self.heartbeat()
        for sess in self.sessions:
            sess.link.send(hb)

    def say(self, severity: int, text: str, key: str | None = None) -> None:
        """STATUSTEXT to every link (and the event log); a repeated `key` at most once a second of wall time."""
        if key is not None:
            now = self.monotonic()
            if now - self._said.get(key, -math.inf) < STATUSTEXT_REPEAT_S:
                return
            self._said[key] = now
        if self.event_log is not None:
            self.event_log.write(f"{self.vehicle.t_boot:.6f} {severity} {text}\n")
        if self.truth_pub is not None:
            self.truth_pub.event(text, telemetry_severity(severity), t=self.vehicle.t_boot)
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)] or [b""]
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
        sid = self._statustext_id if len(chunks) > 1 else 0
        msgs = [mavlink.MAVLink_statustext_message(severity, c, sid, i) for i, c in enumerate(chunks)]
        for sess in self.sessions:
            sess.link.send_all(msgs)

    def flush_events(self) -> None:
        ev = self.vehicle.events
        if ev:
            self.vehicle.events = []
            for sev, text in ev:
                self.say(sev, text)

    # --- stepping ------------------------------------------------------------------------------------------------

    def step(self) -> None:
        """One lockstep period: what the uplink delays have made due, physics (if the world runs), truth log,
        sensors, due streams."""
        if self._uplink_held:
            self.deliver_due()
        v = self.vehicle
        if v.world_running and v.world_ticks == 0 and not self._epoch_started:
            self.start_epoch()
        log = self.truth_log
        pub = self.truth_pub
        moved = False
        if (log is not None or pub is not None) and v.world_running and not v.crashed:
            # The state at the start of the step, with the inputs and disturbance applied over it.
            t0 = v.t_world
            s0 = v.state3d.copy() if v.is_3d else v.state.copy()  # the truth topic's (the 3D log keeps a trace)
            moved = v.tick()
        else:
            v.tick()
        self.steps += 1
        self.measure()
        self.send_due()
        if moved:
            # After the state set is sent: in lockstep the companion computes meanwhile.
            if log is not None:
                log.record(v, t0, s0)
            if pub is not None:
                pub.publish(t0, s0, v.dist)

    def start_epoch(self) -> None:
        """The world starts: streams, link jitter and sensor noise start from it, as they did at boot.

        What the autopilot did before (how many steps a companion took to connect, which the wall clock
        decides in lockstep) then changes nothing of the flight: the same setpoints give the same truth.
        """
        self._epoch_started = True
        now = self.t_us
        self.streams.rephase()
        self.sensors.restart()
        if self.payload_system is not None:
            self.payload_system.restart()
        for sess in self.sessions:
            for line in (sess.up, sess.held.line if sess.held is not None else None):
                if line is not None:
                    line.start(now)

    # --- messages in ---------------------------------------------------------------------------------------------

    def hold(self, sess: Session, msg) -> bool:
        """A message arrived on a link with an uplink delay: held until due (`deliver_due`); True if it is a
        setpoint addressed to us, which ticks the lockstep clock on arrival."""
        sess.up.push(self.t_us, msg)
        if msg.get_type() not in SETPOINTS:
            return False
        return self._addressed(msg, False)

    def deliver_due(self) -> None:
        """Handle what the uplink delays have made due, link by link, in arrival order."""
        t = self.t_us
        for sess in self.sessions:
            if sess.up is not None:
                for m in sess.up.pop_due(t):
                    self.handle(sess, m)

    def handle(self, sess: Session, msg) -> bool:
        """Process one message; True if it was a setpoint (in lockstep, the caller then steps).

        A message addressed to another system or component is counted (``wrong_target``) and dropped (a setpoint
        for another vehicle is not ours to apply, nor a tick of our clock).  A message
        this code mishandles is reported and counted, never allowed to stop the vehicle.
        """
        if self.signing is not None and not self.signing.admit(msg):
            return False
        entry = self._handlers.get(msg.get_type())
        if entry is None:
            self.counters["ignored_messages"] += 1
            return False
        target, h = entry
        if target is not None and not self._targeted(msg, target == SYSTEM):
            return False
        try:
            return bool(h(sess, msg))
        except Exception as exc:  # noqa: BLE001 - the SITL must outlive any one bad message
            self.counters["internal_errors"] += 1
            if self.event_log is not None:
                self.event_log.write(f"{self.vehicle.t_boot:.6f} internal error on {msg.get_type()}: "
                                     f"{traceback.format_exc()}")
            self.say(mavlink.MAV_SEVERITY_ERROR, f"internal error on {msg.get_type()}: {type(exc).__name__}",
                     key="internal")
            return False

    def _addressed(self, msg, system_only: bool) -> bool:
        tc = 0 if system_only else msg.target_component
        return msg.target_system in (0, self.sysid) and tc in (0, self.compid)

    def _targeted(self, msg, system_only: bool) -> bool:
        if self._addressed(msg, system_only):
            return True
        self.counters["wrong_target"] += 1
        return False

    def _setpoint_outcome(self, status: str, reason: str) -> None:
        if status == "rejected":
            self.say(mavlink.MAV_SEVERITY_WARNING, reason, key="sp_rej:" + reason.split(":")[0][:20])
        elif status == "ignored":
            self.say(mavlink.MAV_SEVERITY_NOTICE, reason, key="sp_ign")

    def _on_actuator(self, sess, msg) -> bool:
        if msg.group_mlx != ACTUATOR_GROUP:
            self.vehicle.counters["setpoints_rejected"] += 1
            self.say(mavlink.MAV_SEVERITY_WARNING, f"actuator group {msg.group_mlx} not supported (use 0)",
                     key="sp_group")
            return True
        self._setpoint_outcome(*self.vehicle.offer_actuator(msg.controls))
        return True

    def _on_attitude(self, sess, msg) -> bool:
        self._setpoint_outcome(*self.vehicle.offer_attitude(
            msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust))
        return True

    def _on_position_target(self, sess, msg) -> bool:
        self._setpoint_outcome(*self.vehicle.offer_position_target(
            msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)))
        return True

    def _on_timesync(self, sess, msg) -> bool:
        if msg.tc1 == 0:
            # tc1: our clock [ns] (the autopilot's boot clock); ts1 echoed so the peer can match its request.
            sess.link.send(mavlink.MAVLink_timesync_message(self.t_us * 1000, msg.ts1))
        return False

    def _on_setup_signing(self, sess, msg) -> bool:
        if self.signing is None:
            return refuse_setup_without_key(self)
        return self.signing.on_setup_signing(sess, msg)

    def _on_rc_override(self, sess, msg) -> bool:
        self.vehicle.rc_override(msg.chan3_raw)  # the throttle stick, for the arming check
        self.vehicle.gcs_seen(msg.get_srcSystem())
        return False

    def _on_heartbeat(self, sess, msg) -> bool:
        self.vehicle.gcs_seen(msg.get_srcSystem(), msg.type)  # for ArduPilot's GCS failsafe, PX4's NAV_DLL_ACT
        return False

    def _on_mission_list(self, sess, msg) -> bool:
        # No missions here; an empty list keeps a ground station's connect sequence short.
        sess.link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                             getattr(msg, "mission_type", 0)))
        return False


def _ignore(sess, msg) -> bool:
    return False
