"""The MAVLink face of the SITL: what PX4 or ArduPilot say and answer, over any number of links.

`Autopilot` owns the `Vehicle` and one `Session` per link (each with its
own stream intervals, as each autopilot keeps them per telemetry port).  It
handles every incoming message (`handle`), steps the vehicle (`step`) and
sends what is due after each step (`send_due`).  It does no waiting: the
clocks are in `sitl.server`.  docs/mavlink.md describes the protocol.
"""

from __future__ import annotations

import math
import time
import traceback
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from slungload.io.schema import STATE_STREAMS
from sitl.params import INT8, INT16, INT32, REAL32, Param, ParamTable
from sitl.vehicle import SEV_CRITICAL, SEV_ERROR, SEV_NOTICE, SEV_WARNING, Vehicle
from slungload import frames
from slungload.contract import ACTUATOR_GROUP, PAYLOAD_NAME
from slungload.io.link import Link, mavlink

FORCE_MAGIC = 21196
STREAM_MSG = {"local_position_ned": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
              "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE,
              "attitude_quaternion": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
              "highres_imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
              "payload": mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
              "sys_status": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
              "system_time": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME}
MSG_STREAM = {v: k for k, v in STREAM_MSG.items()}
# Send order within one step: status first, the state set last, ending with PAYLOAD.
STREAM_ORDER = ("sys_status", "system_time") + STATE_STREAMS
STATE_IDS = tuple(STREAM_MSG[k] for k in STATE_STREAMS)
# ArduPilot's REQUEST_DATA_STREAM groups, for the messages this SITL has.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("highres_imu",),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("sys_status",),
    mavlink.MAV_DATA_STREAM_POSITION: ("local_position_ned",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("attitude", "attitude_quaternion", "payload"),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("system_time",),
}
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
CAP_PX4 = CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
# ArduPilot casts integer parameters to float: PARAM_FLOAT, and the newer name of the same, PARAM_ENCODE_C_CAST.
CAP_ARDUPILOT = (CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS)
MAG_NED = (0.21, 0.0, 0.42)  # [gauss] a constant field, rotated into the body for HIGHRES_IMU
STATUSTEXT_REPEAT_S = 1.0  # the same refusal is reported at most once a second (all are counted)


@dataclass
class Session:
    """One link and its per-link stream state."""

    link: Link
    interval_us: dict = field(default_factory=dict)  # stream -> interval [us], 0 = off
    next_due_us: dict = field(default_factory=dict)


# MAV_SEVERITY -> telemetry event severity.
TELEMETRY_SEVERITY = {0: "critical", 1: "critical", 2: "critical", 3: "error", 4: "warning", 5: "notice", 6: "info",
                      7: "debug"}


class Autopilot:
    """The protocol state machine; `vehicle` is the flight logic and physics underneath."""

    def __init__(self, cfg, rate_hz: float, links: list[Link], lockstep: bool, truth_log=None, event_log=None,
                 truth_pub=None):
        self.cfg = cfg
        self.settings = s = cfg.settings
        self.vehicle = Vehicle(cfg.world, s, rate_hz)
        self.pers = self.vehicle.pers
        self.px4 = self.pers.name == "px4"
        self.sysid, self.compid = s.sysid, s.compid
        self.lockstep = lockstep
        self.truth_log = truth_log
        self.event_log = event_log
        self.truth_pub = truth_pub  # slungload.io.telemetry.TruthPublisher: the true state for monitors
        self.sessions = [Session(link) for link in links]
        r = self.vehicle.rate_hz
        self._rate_int = int(r) if float(r).is_integer() and 1_000_000 % int(r) == 0 else 0
        for sess in self.sessions:
            for k in STREAM_ORDER:
                rate = s.streams[k] if s.streams_at_boot else 0.0
                sess.interval_us[k] = _interval_us(rate)
                sess.next_due_us[k] = 0
        self.counters = {"wrong_target": 0, "unsupported_commands": 0, "ignored_messages": 0, "bad_params": 0,
                         "bad_commands": 0, "internal_errors": 0}
        self.params = self._build_params()
        self._said: dict[str, float] = {}
        self._statustext_id = 0
        self.unix_at_boot_us = int(time.time() * 1e6)
        self._rng = np.random.default_rng(s.noise.seed)
        self._meas = deque()
        self._build_messages()
        self._handlers = {
            "SET_ACTUATOR_CONTROL_TARGET": self._on_actuator, "SET_ATTITUDE_TARGET": self._on_attitude,
            "COMMAND_LONG": self._on_command, "COMMAND_INT": self._on_command, "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_list, "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_SET": self._on_param_set, "TIMESYNC": self._on_timesync,
            "REQUEST_DATA_STREAM": self._on_request_data_stream, "HEARTBEAT": _ignore,
            "MISSION_REQUEST_LIST": self._on_mission_list, "SYSTEM_TIME": _ignore, "PING": _ignore,
        }
        self.steps = 0
        self.measure()

    # --- parameters ----------------------------------------------------------------------------------------------

    def _build_params(self) -> ParamTable:
        s, v = self.settings, self.vehicle
        f, inner, hold, noise, lim = s.failsafe, s.inner, s.hold, s.noise, s.limits

        def attr(obj, name, scale=1.0):
            return (lambda: getattr(obj, name) * scale), (lambda x: setattr(obj, name, x / scale))

        def p(name, ptype, obj, a, lo, hi, scale=1.0):
            g, st = attr(obj, a, scale)
            return Param(name, ptype, g, st, lo, hi)

        def ro(name, ptype, getter, why="read-only"):
            return Param(name, ptype, getter, None, why_readonly=why)

        hover = "read-only (hover thrust/u1_max)"
        deg = 180.0 / math.pi
        out = [
            p("SIM_RATE_BW", REAL32, inner, "rate_bandwidth", 1.0, 1000.0),
            ro("SIM_LS_RATE", REAL32, lambda: v.rate_hz),
            ro("SIM_WARMUP_S", REAL32, lambda: s.estimator_warmup_s),
            ro("SIM_START", INT32, lambda: 1.0 if s.start == "airborne" else 0.0),
            ro("SIM_SEED", INT32, lambda: float(noise.seed)),
            p("SIM_NOISE_POS", REAL32, noise, "position", 0.0, 100.0),
            p("SIM_NOISE_VEL", REAL32, noise, "velocity", 0.0, 100.0),
            p("SIM_NOISE_ATT", REAL32, noise, "attitude", 0.0, 100.0),
            p("SIM_NOISE_RATE", REAL32, noise, "rate", 0.0, 100.0),
            p("SIM_NOISE_ACC", REAL32, noise, "accel", 0.0, 100.0),
            p("SIM_NOISE_PANG", REAL32, noise, "payload_angle", 0.0, 100.0),
            p("SIM_NOISE_PRATE", REAL32, noise, "payload_rate", 0.0, 100.0),
            p("SIM_DELAY_S", REAL32, noise, "delay_s", 0.0, 1.0),
            p("SIM_TILT_MAX", REAL32, lim, "tilt_max", 0.1, math.pi),
            p("SIM_TD_SPD_MAX", REAL32, lim, "touchdown_speed_max", 0.1, 100.0),
            p("SIM_TENSION_MIN", REAL32, lim, "tension_min", -1000.0, 1000.0),
            ro("SIM_CNT_CRC", INT32, lambda: float(self.link_total("crc_errors"))),
            ro("SIM_CNT_FRAME", INT32, lambda: float(self.link_total("bad_frames"))),
            ro("SIM_CNT_UNKMSG", INT32, lambda: float(self.link_total("unknown_messages"))),
            ro("SIM_CNT_TARGET", INT32, lambda: float(self.counters["wrong_target"])),
            ro("SIM_CNT_SP_REJ", INT32, lambda: float(v.counters["setpoints_rejected"])),
            ro("SIM_CNT_SP_IGN", INT32, lambda: float(v.counters["setpoints_ignored_mode"])),
            ro("SIM_CNT_CMD_UNS", INT32, lambda: float(self.counters["unsupported_commands"])),
            ro("SIM_CNT_BAD_CMD", INT32, lambda: float(self.counters["bad_commands"])),
            ro("SIM_CNT_PARAM", INT32, lambda: float(self.counters["bad_params"])),
            ro("SIM_CNT_SLACK", INT32, lambda: float(v.counters["slack_cable"])),
            ro("SIM_CNT_INTERNAL", INT32, lambda: float(self.counters["internal_errors"])),
        ]
        for key, name in (("local_position_ned", "SIM_SR_LPOS"), ("attitude", "SIM_SR_ATT"),
                          ("attitude_quaternion", "SIM_SR_ATTQ"), ("highres_imu", "SIM_SR_IMU"),
                          ("payload", "SIM_SR_PAYLOAD"), ("sys_status", "SIM_SR_SYS"),
                          ("system_time", "SIM_SR_TIME")):
            out.append(Param(name, REAL32, (lambda k=key: s.streams[k]),
                             (lambda x, k=key: self._set_default_rate(k, x)), 0.0, 10000.0))
        if self.px4:
            out += [
                ro("MAV_SYS_ID", INT32, lambda: float(self.sysid), "set by --sysid"),
                ro("MAV_COMP_ID", INT32, lambda: float(self.compid)),
                p("COM_OF_LOSS_T", REAL32, f, "offboard_loss_s", 0.01, 60.0),
                p("COM_FAIL_ACT_T", REAL32, f, "hold_before_land_s", 0.0, 600.0),
                p("COM_DISARM_LAND", REAL32, f, "disarm_after_land_s", 0.0, 600.0),
                p("COM_DISARM_PRFLT", REAL32, f, "disarm_preflight_s", 0.0, 600.0),
                ro("MPC_THR_HOVER", REAL32, lambda: v.hover_throttle, hover),
                p("MPC_LAND_SPEED", REAL32, hold, "land_speed", 0.1, 5.0),
                p("MPC_TKO_SPEED", REAL32, hold, "takeoff_speed", 0.1, 10.0),
                p("MIS_TAKEOFF_ALT", REAL32, hold, "takeoff_altitude", 0.5, 100.0),
                p("MC_PITCH_P", REAL32, inner, "attitude_bandwidth", 0.5, 100.0),
                p("MC_PITCHRATE_MAX", REAL32, inner, "max_rate", 1.0, 2000.0, deg),
                p("MPC_TILTMAX_AIR", REAL32, inner, "max_tilt", 1.0, 80.0, deg),
            ]
        else:
            out += [
                ro("SYSID_THISMAV", INT16, lambda: float(self.sysid), "set by --sysid"),
                p("GUID_TIMEOUT", REAL32, f, "guided_timeout_s", 0.1, 60.0),
                Param("GUID_OPTIONS", INT32, lambda: float(hold.guid_options),
                      lambda x: setattr(hold, "guid_options", int(x)), 0, 2**31 - 1),
                ro("MOT_THST_HOVER", REAL32, lambda: v.hover_throttle, hover),
                p("LAND_SPEED", INT16, hold, "land_speed", 30.0, 500.0, 100.0),
                p("WPNAV_SPEED_UP", REAL32, hold, "climb_speed_up", 10.0, 2000.0, 100.0),
                p("WPNAV_SPEED_DN", REAL32, hold, "climb_speed_down", 10.0, 2000.0, 100.0),
                p("DISARM_DELAY", INT8, f, "disarm_after_land_s", 0.0, 127.0),
                p("ATC_ANG_PIT_P", REAL32, inner, "attitude_bandwidth", 0.5, 100.0),
                p("ATC_RATE_P_MAX", REAL32, inner, "max_rate", 1.0, 2000.0, deg),
                p("ANGLE_MAX", INT16, inner, "max_tilt", 1000.0, 8000.0, deg * 100.0),
                p("PILOT_TKOFF_ALT", REAL32, hold, "takeoff_altitude", 50.0, 10000.0, 100.0),
            ]
        return ParamTable(out, bytewise=self.px4)

    def _set_default_rate(self, key: str, hz: float) -> None:
        self.settings.streams[key] = hz
        for sess in self.sessions:
            sess.interval_us[key] = _interval_us(hz)
            sess.next_due_us[key] = self.t_us

    def link_total(self, name: str) -> int:
        return sum(getattr(sess.link.stats, name) for sess in self.sessions)

    # --- time ----------------------------------------------------------------------------------------------------

    @property
    def t_us(self) -> int:
        """The autopilot clock [us], exact for any rate (no accumulated rounding)."""
        return self.vehicle.boot_ticks * 1_000_000 // self._rate_int if self._rate_int else \
            int(round(self.vehicle.t_boot * 1e6))

    # --- messages out --------------------------------------------------------------------------------------------

    def _build_messages(self) -> None:
        m = mavlink
        self.m_lpos = m.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.m_att = m.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.m_attq = m.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)
        self.m_imu = m.MAVLink_highres_imu_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1013.25, 0.0,
                                                   0.0, 20.0, 0x1BFF, 0)
        self.m_payload = m.MAVLink_debug_vect_message(PAYLOAD_NAME.encode(), 0, 0.0, 0.0, math.nan)
        self._state_msgs = {"local_position_ned": self.m_lpos, "attitude": self.m_att,
                            "attitude_quaternion": self.m_attq, "highres_imu": self.m_imu,
                            "payload": self.m_payload}

    def measure(self) -> None:
        """Sample the sensors after a step: the (delayed, noisy) state set that the streams send."""
        v = self.vehicle
        s = v.state
        n = self.settings.noise
        xdd, zdd, tension = v.sensed()
        t_us = self.t_us
        rec = [t_us, *s.tolist(), xdd, zdd, tension]
        if n.position or n.velocity or n.attitude or n.rate or n.accel or n.payload_angle or n.payload_rate:
            e = self._rng.standard_normal(10)
            rec[1] += n.position * e[0]
            rec[3] += n.position * e[1]
            rec[2] += n.velocity * e[2]
            rec[4] += n.velocity * e[3]
            rec[5] += n.attitude * e[4]
            rec[6] += n.rate * e[5]
            rec[7] += n.payload_angle * e[6]
            rec[8] += n.payload_rate * e[7]
            rec[9] += n.accel * e[8]
            rec[10] += n.accel * e[9]
        delay = int(round(n.delay_s * v.rate_hz))
        if delay == 0 and not self._meas:
            self._fill(rec)
            return
        self._meas.append(rec)
        while len(self._meas) > delay + 1:
            self._meas.popleft()
        self._fill(self._meas[0])

    def _fill(self, rec) -> None:
        t_us, x, xd, z, zd, th, thd, al, ald, xdd, zdd, tension = rec
        t_ms = t_us // 1000
        pitch = frames.pitch_from_theta(th)
        q = frames.body_rate_from_thetad(thd)
        m = self.m_lpos
        m.time_boot_ms = t_ms
        m.x, m.y, m.z, m.vx, m.vy, m.vz = x, 0.0, -z, xd, 0.0, -zd
        m = self.m_att
        m.time_boot_ms = t_ms
        m.pitch, m.pitchspeed = pitch, q
        m = self.m_attq
        m.time_boot_ms = t_ms
        m.q1, m.q2, m.q3, m.q4 = frames.quaternion_from_pitch(pitch)
        m.pitchspeed = q
        m = self.m_imu
        m.time_usec = t_us
        m.xacc, m.yacc, m.zacc = frames.specific_force_frd(xdd, zdd, th, self.vehicle.params.g)
        m.ygyro = q
        m.xmag, m.zmag = frames.ned_to_frd(MAG_NED[0], MAG_NED[2], pitch)
        m.pressure_alt = z
        m.abs_pressure = 1013.25 * (1.0 - 2.25577e-5 * z) ** 5.25588
        m = self.m_payload
        m.time_usec = t_us
        m.x = -al  # the contract's NED payload angle (frames: payload angle = -alpha)
        m.y = -ald
        m.z = tension

    def heartbeat(self):
        v = self.vehicle
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | v.mode.flags
        if v.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if v.crashed:
            status = mavlink.MAV_STATE_EMERGENCY
        elif v.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif v.armed:
            status = mavlink.MAV_STATE_ACTIVE
        elif not v.warmed_up:
            status = mavlink.MAV_STATE_BOOT if self.px4 else mavlink.MAV_STATE_CALIBRATING
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, self.pers.autopilot, base,
                                                 v.mode.custom_mode, status, 3)

    def sys_status(self):
        errors = self.link_total("crc_errors") + self.link_total("bad_frames")
        rx = self.link_total("rx_messages") + errors
        drop = min(10000, int(10000 * errors / rx)) if rx else 0
        vc = self.vehicle.counters
        return mavlink.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS if not self.vehicle.crashed else 0, 100, 16800, -1, -1, drop,
            min(errors, 65535), min(vc["setpoints_rejected"], 65535), min(vc["setpoints_ignored_mode"], 65535),
            min(self.counters["wrong_target"], 65535), min(self.link_total("unknown_messages"), 65535))

    def system_time(self):
        t = self.t_us
        return mavlink.MAVLink_system_time_message(self.unix_at_boot_us + t, (t // 1000) & 0xFFFFFFFF)

    def autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message(
            CAP_PX4 if self.px4 else CAP_ARDUPILOT, (1 << 24) | (14 << 16) | (0 << 8) | 255 if self.px4
            else (4 << 24) | (7 << 16) | (0 << 8) | 255, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x534954,
            [0] * 18)

    def _stream_message(self, key: str):
        if key in self._state_msgs:
            return self._state_msgs[key]
        return self.sys_status() if key == "sys_status" else self.system_time()

    def send_due(self) -> None:
        """After a step: every stream due in sim time, status first, the state set last (PAYLOAD ends it)."""
        t = self.t_us
        self.flush_events()
        for sess in self.sessions:
            due = []
            iv = sess.interval_us
            nd = sess.next_due_us
            for k in STREAM_ORDER:
                i = iv[k]
                if i and t >= nd[k]:
                    due.append(self._stream_message(k))
                    n = nd[k] + i
                    nd[k] = n if n > t else t + i
            if due:
                sess.link.send_all(due)

    def send_state_set(self, sess: Session | None = None) -> None:
        """The current state set of every streamed state message (the lockstep keep-alive), whether due or not."""
        for ss in ([sess] if sess else self.sessions):
            msgs = [self._state_msgs[k] for k in STATE_STREAMS if ss.interval_us[k]]
            if msgs:
                ss.link.send_all(msgs)

    def send_heartbeat(self) -> None:
        hb = self.heartbeat()
        for sess in self.sessions:
            sess.link.send(hb)

    def say(self, severity: int, text: str, key: str | None = None) -> None:
        """STATUSTEXT to every link (and the event log); a repeated `key` at most once a second."""
        now = time.monotonic()
        if key is not None:
            if now - self._said.get(key, -math.inf) < STATUSTEXT_REPEAT_S:
                return
            self._said[key] = now
        if self.event_log is not None:
            self.event_log.write(f"{self.vehicle.t_boot:.6f} {severity} {text}\n")
        if self.truth_pub is not None:
            self.truth_pub.event(text, TELEMETRY_SEVERITY.get(severity, "info"), t=self.vehicle.t_boot)
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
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
        """One lockstep period: physics (if the world runs), truth log, sensors, due streams."""
        v = self.vehicle
        log = self.truth_log
        pub = self.truth_pub
        moved = False
        if (log is not None or pub is not None) and v.world_running and not v.crashed:
            # The state at the start of the step, with the inputs and disturbance applied over it.
            t0 = v.t_world
            s0 = v.state.copy()
            moved = v.tick()
        else:
            v.tick()
        self.steps += 1
        self.measure()
        self.send_due()
        if moved:
            # After the state set is sent: in lockstep the companion computes meanwhile.
            if log is not None:
                log.add(t0, s0, v.applied, v.dist, v.t_boot - v.dt)
            if pub is not None:
                pub.publish(t0, s0, v.dist)

    # --- messages in ---------------------------------------------------------------------------------------------

    def handle(self, sess: Session, msg) -> bool:
        """Process one message; True if it was a setpoint (in lockstep, the caller then steps).

        A message this code mishandles is reported and counted, never allowed to stop the vehicle.
        """
        h = self._handlers.get(msg.get_type())
        if h is None:
            self.counters["ignored_messages"] += 1
            return False
        try:
            return bool(h(sess, msg))
        except Exception as exc:  # noqa: BLE001 - the SITL must outlive any one bad message
            self.counters["internal_errors"] += 1
            if self.event_log is not None:
                self.event_log.write(f"{self.vehicle.t_boot:.6f} internal error on {msg.get_type()}: "
                                     f"{traceback.format_exc()}")
            self.say(SEV_ERROR, f"internal error on {msg.get_type()}: {type(exc).__name__}", key="internal")
            return False

    def _targeted(self, msg, system_only: bool = False) -> bool:
        ts = msg.target_system
        tc = 0 if system_only else msg.target_component
        if ts in (0, self.sysid) and tc in (0, self.compid):
            return True
        self.counters["wrong_target"] += 1
        return False

    def _setpoint_outcome(self, status: str, reason: str) -> None:
        if status == "rejected":
            self.say(SEV_WARNING, reason, key="sp_rej:" + reason.split(":")[0][:20])
        elif status == "ignored":
            self.say(SEV_NOTICE, reason, key="sp_ign")

    def _on_actuator(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False  # another vehicle's setpoint: not ours to apply, nor a tick of our clock
        if msg.group_mlx != ACTUATOR_GROUP:
            self.vehicle.counters["setpoints_rejected"] += 1
            self.say(SEV_WARNING, f"actuator group {msg.group_mlx} not supported (use 0)", key="sp_group")
            return True
        self._setpoint_outcome(*self.vehicle.offer_actuator(msg.controls))
        return True

    def _on_attitude(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        self._setpoint_outcome(*self.vehicle.offer_attitude(msg.type_mask, msg.q, msg.body_pitch_rate, msg.thrust))
        return True

    def _ack(self, sess, msg, command: int, result: int) -> None:
        sess.link.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()))

    def _refused(self) -> int:
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED

    def _on_command(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
        }.get(cmd)
        if handler is None:
            self.counters["unsupported_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
            return False
        handler(sess, msg, cmd, p)
        return False

    def _result(self, sess, msg, cmd, ok: bool, reason: str, refused: int | None = None) -> None:
        if ok:
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, self._refused() if refused is None else refused)
            self.say(SEV_CRITICAL, reason, key="cmd:" + reason[:24])
        self.flush_events()

    def _cmd_arm(self, sess, msg, cmd, p) -> None:
        force = abs(p[1] - FORCE_MAGIC) < 0.5
        if not math.isfinite(p[0]):
            return self._result(sess, msg, cmd, False, "arm: param1 not finite", mavlink.MAV_RESULT_DENIED)
        v = self.vehicle
        ok, reason = v.arm(force) if p[0] > 0.5 else v.disarm(force)
        self._result(sess, msg, cmd, ok, reason)

    def _cmd_set_mode(self, sess, msg, cmd, p) -> None:
        if not all(math.isfinite(x) for x in p[:3]):
            return self._result(sess, msg, cmd, False, "set mode: parameters not finite", mavlink.MAV_RESULT_DENIED)
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._result(sess, msg, cmd, False, "set mode: only custom modes are supported",
                                mavlink.MAV_RESULT_DENIED)
        self._set_mode(sess, msg, cmd, self.pers.custom_from_command(p[1], p[2]))

    def _set_mode(self, sess, msg, cmd, custom: int) -> None:
        mode = self.pers.by_custom(custom)
        if mode is None:
            name = self.pers.describe(custom)
            return self._result(sess, msg, cmd, False, f"Mode {name} not available in the SITL",
                                mavlink.MAV_RESULT_DENIED if self.px4 else mavlink.MAV_RESULT_FAILED)
        ok, reason = self.vehicle.set_mode(mode)
        self._result(sess, msg, cmd, ok, reason)

    def _on_set_mode(self, sess, msg) -> bool:
        if not self._targeted(msg, system_only=True):
            return False
        # ArduPilot acks the SET_MODE message with command = its message id (11); PX4 turns it into DO_SET_MODE.
        cmd = mavlink.MAV_CMD_DO_SET_MODE if self.px4 else mavlink.MAVLINK_MSG_ID_SET_MODE
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._result(sess, msg, cmd, False, "set mode: only custom modes are supported",
                         mavlink.MAV_RESULT_DENIED)
            return False
        self._set_mode(sess, msg, cmd, msg.custom_mode)
        return False

    def _cmd_takeoff(self, sess, msg, cmd, p) -> None:
        alt = p[6] if math.isfinite(p[6]) and p[6] > 0 else None
        ok, reason = self.vehicle.takeoff(alt)
        self._result(sess, msg, cmd, ok, reason)

    def _cmd_land(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.LAND" if self.px4 else "LAND"))
        self._result(sess, msg, cmd, ok, reason)

    def _cmd_rtl(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.RTL" if self.px4 else "RTL"))
        self._result(sess, msg, cmd, ok, reason)

    def _cmd_set_interval(self, sess, msg, cmd, p) -> None:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        key = MSG_STREAM.get(mid)
        if key is None or not math.isfinite(p[1]):
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
            self.say(SEV_WARNING, f"SET_MESSAGE_INTERVAL: message {mid} cannot be streamed", key="interval")
            return
        us = p[1]
        if us == 0:
            iv = _interval_us(self.settings.streams[key])
        elif us < 0:
            iv = 0
        else:
            iv = max(1, int(us))
        sess.interval_us[key] = iv
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        if iv:
            # Send it once at once (no deadlock in lockstep), then on its interval.
            sess.link.send(self._stream_message(key))
            sess.next_due_us[key] = self.t_us + iv

    def _cmd_get_interval(self, sess, msg, cmd, p) -> None:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        key = MSG_STREAM.get(mid)
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        iv = 0 if key is None else (sess.interval_us[key] or -1)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            iv = 1_000_000
        sess.link.send(mavlink.MAVLink_message_interval_message(mid, iv))

    def _one_message(self, mid: int):
        if mid in MSG_STREAM:
            return self._stream_message(MSG_STREAM[mid])
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        return None

    def _cmd_request_message(self, sess, msg, cmd, p) -> None:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        out = self._one_message(mid)
        if out is None:
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
            return
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(out)

    def _cmd_capabilities(self, sess, msg, cmd, p) -> None:
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(self.autopilot_version())

    def _on_request_data_stream(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        sid = msg.req_stream_id
        keys = [k for g in DATA_STREAMS.values() for k in g] if sid == mavlink.MAV_DATA_STREAM_ALL \
            else DATA_STREAMS.get(sid, ())
        rate = msg.req_message_rate if msg.start_stop else 0
        now = self.t_us
        out = []
        for k in keys:
            sess.interval_us[k] = _interval_us(rate)
            sess.next_due_us[k] = now + sess.interval_us[k]
            if rate:
                out.append(self._stream_message(k))
        if out:
            sess.link.send_all(out)
        return False

    def _on_timesync(self, sess, msg) -> bool:
        if msg.tc1 == 0:
            # tc1: our clock [ns] (the autopilot's boot clock); ts1 echoed so the peer can match its request.
            sess.link.send(mavlink.MAVLink_timesync_message(self.t_us * 1000, msg.ts1))
        return False

    def _on_mission_list(self, sess, msg) -> bool:
        if self._targeted(msg):
            # No missions here; an empty list keeps a ground station's connect sequence short.
            sess.link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                                 getattr(msg, "mission_type", 0)))
        return False

    def _on_param_list(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        sess.link.send_all([self.params.value_message(i) for i in range(len(self.params))])
        return False

    def _param_id(self, raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return raw.split("\x00", 1)[0]

    def _on_param_read(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        name = self._param_id(msg.param_id)
        found = self.params.lookup(name, msg.param_index)
        if found is None:
            self.counters["bad_params"] += 1
            what = f"index {msg.param_index}" if msg.param_index >= 0 else name
            self.say(SEV_WARNING, f"unknown parameter {what}", key="param_read")
            return False
        sess.link.send(self.params.value_message(found[0]))
        return False

    def _on_param_set(self, sess, msg) -> bool:
        if not self._targeted(msg):
            return False
        name = self._param_id(msg.param_id)
        found = self.params.lookup(name, -1)
        if found is None:
            self.counters["bad_params"] += 1
            self.say(SEV_WARNING, f"unknown parameter {name}", key="param_set")
            return False
        i, prm = found
        reason = self.params.set(prm, msg.param_value)
        if reason:
            self.counters["bad_params"] += 1
            self.say(SEV_WARNING, reason, key="param_set:" + name)
        # Answer with the value now in force (the new one, or the old one the set did not change).
        echo = None if self.px4 else 65535
        out = self.params.value_message(i, echo)
        for ss in self.sessions:
            ss.link.send(out)
        return False


def _interval_us(rate_hz: float) -> int:
    return int(round(1e6 / rate_hz)) if rate_hz > 0 else 0


def _ignore(sess, msg) -> bool:
    return False
