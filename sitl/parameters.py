"""The SITL's parameters: the table as each autopilot names them, their MAVLink encoding and the protocol.

`build_table` lists the parameters of a personality, each bound to the
setting it reads and writes; `ParamTable` holds them in index order and
encodes them; `Parameters` answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and
PARAM_SET.

PX4 sends integer parameters bytewise (the int32's bits in the float field,
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot casts them to float
(MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT).  Parameters keep their autopilot's
units (PX4 MC_PITCHRATE_MAX in deg/s, ArduPilot LAND_SPEED in cm/s) and
ranges; the SITL's own ``SIM_*`` parameters are SI.  There is no bandwidth
parameter: the inner loops are set by their real gains, as on the autopilots.  The table is in docs/mavlink.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

from slungload.io.dialect import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT_TYPES = (INT32, INT16, INT8)
_F = struct.Struct("<f")
_I = struct.Struct("<i")


@dataclass
class Param:
    name: str
    type: int
    get: Callable[[], float]
    set: Callable[[float], None] | None = None  # None: read-only
    lo: float = -math.inf
    hi: float = math.inf
    why_readonly: str = "read-only"


def encode(value: float, ptype: int, bytewise: bool) -> float:
    """The float that goes in PARAM_VALUE.param_value."""
    if ptype in INT_TYPES:
        iv = int(round(value))
        if bytewise:
            return _F.unpack(_I.pack(iv))[0]
        return float(iv)
    return float(value)


def decode(raw: float, ptype: int, bytewise: bool) -> float:
    """The value a PARAM_SET carries (raises ValueError if it is not one)."""
    if ptype in INT_TYPES:
        if bytewise:
            return float(_I.unpack(_F.pack(raw))[0])
        if not math.isfinite(raw) or raw != round(raw):
            raise ValueError(f"{raw!r} is not an integer")
        return float(int(raw))
    if not math.isfinite(raw):
        raise ValueError(f"{raw!r} is not finite")
    return float(raw)


class ParamTable:
    """Parameters in index order (sorted by name, as PX4 lists them)."""

    def __init__(self, params: list[Param], bytewise: bool):
        self.params = sorted(params, key=lambda p: p.name)
        self.index = {p.name: i for i, p in enumerate(self.params)}
        self.bytewise = bytewise
        for p in self.params:
            if len(p.name) > 16:
                raise ValueError(f"parameter name {p.name} longer than 16 characters")

    def __len__(self) -> int:
        return len(self.params)

    def lookup(self, name: str | None, index: int) -> tuple[int, Param] | None:
        if index is not None and index >= 0:
            return (index, self.params[index]) if index < len(self.params) else None
        i = self.index.get(name)
        return None if i is None else (i, self.params[i])

    def value_message(self, i: int, echo_index: int | None = None):
        p = self.params[i]
        return mavlink.MAVLink_param_value_message(
            p.name.encode(), encode(p.get(), p.type, self.bytewise), p.type, len(self.params),
            i if echo_index is None else echo_index)

    def set(self, p: Param, raw: float) -> str:
        """Apply a PARAM_SET; returns "" or the reason it was refused."""
        if p.set is None:
            return f"{p.name} is {p.why_readonly}"
        try:
            v = decode(raw, p.type, self.bytewise)
        except ValueError as exc:
            return f"{p.name}: {exc}"
        if not (p.lo <= v <= p.hi):
            return f"{p.name}: {v:g} outside [{p.lo:g}, {p.hi:g}]"
        p.set(v)
        return ""


def build_table(settings, vehicle, px4: bool, sysid: int, compid: int, counters: dict,
                link_total: Callable[[str], int], set_stream_rate: Callable[[str, float], None]) -> ParamTable:
    """The parameters of the PX4 or the ArduPilot personality, bound to `settings` and `vehicle`.

    `counters` are the autopilot's, `link_total(name)` sums a link counter, `set_stream_rate(key, hz)` changes a
    default stream rate.
    """
    s, v = settings, vehicle
    f, hold, noise, lim, mot = s.failsafe, s.hold, s.noise, s.limits, s.motors

    def p(name, ptype, obj, a, lo, hi, scale=1.0):
        return Param(name, ptype, lambda: getattr(obj, a) * scale, lambda x: setattr(obj, a, x / scale), lo, hi)

    def loop(name, ptype, obj, a, lo, hi, scale=1.0):
        """A parameter of the inner loops or motors: the vehicle takes its new value at once."""
        def put(x):
            setattr(obj, a, x / scale)
            v.refresh_loops()
        return Param(name, ptype, lambda: getattr(obj, a) * scale, put, lo, hi)

    def ro(name, ptype, getter, why="read-only"):
        return Param(name, ptype, getter, None, why_readonly=why)

    px, ac = s.px4, s.ardupilot
    def hover(name):
        """MPC_THR_HOVER / MOT_THST_HOVER: written, it sets the world's motors (`Vehicle.set_hover_throttle`)."""
        return Param(name, REAL32, lambda: v.hover_throttle, v.set_hover_throttle, 0.1, 0.8)
    deg = 180.0 / math.pi
    out = [
        ro("SIM_LS_RATE", REAL32, lambda: v.rate_hz),
        ro("SIM_WARMUP_S", REAL32, lambda: s.estimator_warmup_s),
        ro("SIM_START", INT32, lambda: 1.0 if s.start == "airborne" else 0.0),
        ro("SIM_SEED", INT32, lambda: float(noise.seed)),
        p("SIM_NOISE_POS", REAL32, noise, "position", 0.0, 100.0),
        p("SIM_NOISE_VEL", REAL32, noise, "velocity", 0.0, 100.0),
        p("SIM_NOISE_ATT", REAL32, noise, "attitude", 0.0, 100.0),
        p("SIM_NOISE_RATE", REAL32, noise, "rate", 0.0, 100.0),
        p("SIM_NOISE_ACC", REAL32, noise, "accel", 0.0, 100.0),
        p("SIM_NOISE_PANG", REAL32, s.payload_sensor, "noise_angle", 0.0, 100.0),
        p("SIM_NOISE_PRATE", REAL32, s.payload_sensor, "noise_rate", 0.0, 100.0),
        p("SIM_DELAY_POS", REAL32, noise, "position_delay_s", 0.0, 1.0),
        p("SIM_DELAY_ATT", REAL32, noise, "attitude_delay_s", 0.0, 1.0),
        p("SIM_DELAY_PAY", REAL32, s.payload_sensor, "delay_s", 0.0, 1.0),
        loop("SIM_MOT_TC", REAL32, mot, "time_constant", 0.0, 1.0),
        loop("SIM_THR_CURVE", REAL32, mot, "thrust_expo", 0.0, 1.0),
        p("SIM_TILT_MAX", REAL32, lim, "tilt_max", 0.1, math.pi),
        p("SIM_TD_SPD_MAX", REAL32, lim, "touchdown_speed_max", 0.1, 100.0),
        p("SIM_TENSION_MIN", REAL32, lim, "tension_min", -1000.0, 1000.0),
        ro("SIM_CNT_CRC", INT32, lambda: float(link_total("crc_errors"))),
        ro("SIM_CNT_FRAME", INT32, lambda: float(link_total("bad_frames"))),
        ro("SIM_CNT_UNKMSG", INT32, lambda: float(link_total("unknown_messages"))),
        ro("SIM_CNT_TARGET", INT32, lambda: float(counters["wrong_target"])),
        ro("SIM_CNT_SP_REJ", INT32, lambda: float(v.counters["setpoints_rejected"])),
        ro("SIM_CNT_SP_IGN", INT32, lambda: float(v.counters["setpoints_ignored_mode"])),
        ro("SIM_CNT_CMD_UNS", INT32, lambda: float(counters["unsupported_commands"])),
        ro("SIM_CNT_BAD_CMD", INT32, lambda: float(counters["bad_commands"])),
        ro("SIM_CNT_PARAM", INT32, lambda: float(counters["bad_params"])),
        ro("SIM_CNT_SLACK", INT32, lambda: float(v.counters["slack_cable"])),
        ro("SIM_CNT_INTERNAL", INT32, lambda: float(counters["internal_errors"])),
    ]
    for key, name in (("local_position_ned", "SIM_SR_LPOS"), ("attitude", "SIM_SR_ATT"),
                      ("attitude_quaternion", "SIM_SR_ATTQ"), ("highres_imu", "SIM_SR_IMU"),
                      ("payload", "SIM_SR_PAYLOAD"), ("sys_status", "SIM_SR_SYS"),
                      ("system_time", "SIM_SR_TIME")):
        out.append(Param(name, REAL32, (lambda k=key: s.streams[k]), (lambda x, k=key: set_stream_rate(k, x)),
                         0.0, 10000.0))
    if px4:
        out += [
            ro("MAV_SYS_ID", INT32, lambda: float(sysid), "set by --sysid"),
            ro("MAV_COMP_ID", INT32, lambda: float(compid)),
            p("COM_OF_LOSS_T", REAL32, f, "offboard_loss_s", 0.01, 60.0),
            p("COM_FAIL_ACT_T", REAL32, f, "hold_before_land_s", 0.0, 600.0),
            p("COM_DISARM_LAND", REAL32, f, "disarm_after_land_s", 0.0, 600.0),
            p("COM_DISARM_PRFLT", REAL32, f, "disarm_preflight_s", 0.0, 600.0),
            hover("MPC_THR_HOVER"),
            p("MPC_LAND_SPEED", REAL32, hold, "land_speed", 0.1, 5.0),
            p("MPC_TKO_SPEED", REAL32, hold, "takeoff_speed", 0.1, 10.0),
            p("MIS_TAKEOFF_ALT", REAL32, hold, "takeoff_altitude", 0.5, 100.0),
            loop("MC_PITCH_P", REAL32, px, "mc_pitch_p", 0.1, 12.0),
            loop("MC_PITCHRATE_P", REAL32, px, "mc_pitchrate_p", 0.01, 0.6),
            loop("MC_PITCHRATE_I", REAL32, px, "mc_pitchrate_i", 0.0, 100.0),
            loop("MC_PITCHRATE_D", REAL32, px, "mc_pitchrate_d", 0.0, 1.0),
            loop("MC_PITCHRATE_MAX", REAL32, px, "mc_pitchrate_max", 1.0, 1800.0, deg),
            loop("MC_PR_INT_LIM", REAL32, px, "mc_pr_int_lim", 0.0, 1.0),
            loop("THR_MDL_FAC", REAL32, mot, "compensation", 0.0, 1.0),
            p("MPC_TILTMAX_AIR", REAL32, hold, "max_tilt", 1.0, 80.0, deg),
        ]
    else:
        out += [
            ro("SYSID_THISMAV", INT16, lambda: float(sysid), "set by --sysid"),
            p("GUID_TIMEOUT", REAL32, f, "guided_timeout_s", 0.1, 60.0),
            Param("GUID_OPTIONS", INT32, lambda: float(hold.guid_options),
                  lambda x: setattr(hold, "guid_options", int(x)), 0, 2**31 - 1),
            hover("MOT_THST_HOVER"),
            p("LAND_SPEED", INT16, hold, "land_speed", 30.0, 500.0, 100.0),
            p("WPNAV_SPEED_UP", REAL32, hold, "climb_speed_up", 10.0, 2000.0, 100.0),
            p("WPNAV_SPEED_DN", REAL32, hold, "climb_speed_down", 10.0, 2000.0, 100.0),
            p("DISARM_DELAY", INT8, f, "disarm_after_land_s", 0.0, 127.0),
            loop("ATC_ANG_PIT_P", REAL32, ac, "atc_ang_pit_p", 3.0, 12.0),
            loop("ATC_RAT_PIT_P", REAL32, ac, "atc_rat_pit_p", 0.01, 0.5),
            loop("ATC_RAT_PIT_I", REAL32, ac, "atc_rat_pit_i", 0.0, 2.0),
            loop("ATC_RAT_PIT_D", REAL32, ac, "atc_rat_pit_d", 0.0, 0.05),
            loop("ATC_RAT_PIT_IMAX", REAL32, ac, "atc_rat_pit_imax", 0.0, 1.0),
            loop("ATC_RAT_PIT_FLTT", REAL32, ac, "atc_rat_pit_fltt", 0.0, 100.0),
            loop("ATC_RAT_PIT_FLTE", REAL32, ac, "atc_rat_pit_flte", 0.0, 100.0),
            loop("ATC_RAT_PIT_FLTD", REAL32, ac, "atc_rat_pit_fltd", 0.0, 100.0),
            loop("ATC_RATE_P_MAX", REAL32, ac, "atc_rate_p_max", 0.0, 1080.0, deg),
            loop("ATC_ACCEL_P_MAX", REAL32, ac, "atc_accel_p_max", 0.0, 180000.0, deg * 100.0),
            loop("MOT_THST_EXPO", REAL32, mot, "compensation", 0.0, 1.0),
            p("ANGLE_MAX", INT16, hold, "max_tilt", 1000.0, 8000.0, deg * 100.0),
            p("PILOT_TKOFF_ALT", REAL32, hold, "takeoff_altitude", 50.0, 10000.0, 100.0),
        ]
        if s.loop_rate_hz:
            out.append(ro("SCHED_LOOP_RATE", INT16, lambda: s.loop_rate_hz, "read at boot ([sitl].loop_rate_hz)"))
    return ParamTable(out, bytewise=px4)


def param_name(raw) -> str:
    """The name in a PARAM_* message's param_id (bytes or str, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


class Parameters:
    """The parameter protocol over every link; `say(severity, text, key)` reports a refusal."""

    def __init__(self, table: ParamTable, sessions, counters: dict, say: Callable, px4: bool):
        self.table = table
        self.sessions = sessions
        self.counters = counters
        self.say = say
        self.px4 = px4

    def on_list(self, sess, msg) -> None:
        sess.link.send_all([self.table.value_message(i) for i in range(len(self.table))])

    def on_read(self, sess, msg) -> None:
        name = param_name(msg.param_id)
        found = self.table.lookup(name, msg.param_index)
        if found is None:
            self.counters["bad_params"] += 1
            what = f"index {msg.param_index}" if msg.param_index >= 0 else name
            self.say(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {what}", key="param_read")
            return
        sess.link.send(self.table.value_message(found[0]))

    def on_set(self, sess, msg) -> None:
        name = param_name(msg.param_id)
        found = self.table.lookup(name, -1)
        if found is None:
            self.counters["bad_params"] += 1
            self.say(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {name}", key="param_set")
            return
        i, prm = found
        reason = self.table.set(prm, msg.param_value)
        if reason:
            self.counters["bad_params"] += 1
            self.say(mavlink.MAV_SEVERITY_WARNING, reason, key="param_set:" + name)
        # Answer on every link with the value now in force (the new one, or the old one the set did not change);
        # ArduPilot sends index 65535 in that answer.
        out = self.table.value_message(i, None if self.px4 else 65535)
        for ss in self.sessions:
            ss.link.send(out)
