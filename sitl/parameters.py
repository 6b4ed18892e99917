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

    def integer(name, ptype, obj, a, lo, hi):
        """An integer setting (an enum or an id): stored as an int."""
        return Param(name, ptype, lambda: float(getattr(obj, a)), lambda x: setattr(obj, a, int(x)), lo, hi)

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
            integer("COM_OBL_RC_ACT", INT32, f, "offboard_loss_action", 0, 7),
            integer("NAV_DLL_ACT", INT32, f, "dl_action", 0, 6),
            p("COM_DL_LOSS_T", INT32, f, "dl_loss_s", 5.0, 300.0),
            p("COM_DISARM_LAND", REAL32, f, "disarm_after_land_s", 0.0, 600.0),
            p("COM_DISARM_PRFLT", REAL32, f, "disarm_preflight_s", 0.0, 600.0),
            hover("MPC_THR_HOVER"),
            p("MPC_LAND_SPEED", REAL32, hold, "land_speed", 0.1, 5.0),
            p("MPC_TKO_SPEED", REAL32, hold, "takeoff_speed", 0.1, 10.0),
            p("MIS_TAKEOFF_ALT", REAL32, hold, "takeoff_altitude", 0.5, 100.0),
            loop("THR_MDL_FAC", REAL32, mot, "compensation", 0.0, 1.0),
            p("MPC_TILTMAX_AIR", REAL32, hold, "max_tilt", 1.0, 80.0, deg),
        ]
        out += px4_axes(px, loop, deg)
    else:
        out += [
            ro("SYSID_THISMAV", INT16, lambda: float(sysid), "set by --sysid"),
            p("GUID_TIMEOUT", REAL32, f, "guided_timeout_s", 0.1, 60.0),
            integer("FS_GCS_ENABLE", INT8, f, "gcs_action", 0, 7),
            p("FS_GCS_TIMEOUT", REAL32, f, "gcs_timeout_s", 2.0, 120.0),
            integer("MAV_GCS_SYSID", INT16, f, "gcs_sysid", 1, 255),
            Param("GUID_OPTIONS", INT32, lambda: float(hold.guid_options),
                  lambda x: setattr(hold, "guid_options", int(x)), 0, 2**31 - 1),
            hover("MOT_THST_HOVER"),
            p("LAND_SPEED", INT16, hold, "land_speed", 30.0, 500.0, 100.0),
            p("WPNAV_SPEED_UP", REAL32, hold, "climb_speed_up", 10.0, 2000.0, 100.0),
            p("WPNAV_SPEED_DN", REAL32, hold, "climb_speed_down", 10.0, 2000.0, 100.0),
            p("DISARM_DELAY", INT8, f, "disarm_after_land_s", 0.0, 127.0),
            loop("MOT_THST_EXPO", REAL32, mot, "compensation", 0.0, 1.0),
            p("ANGLE_MAX", INT16, hold, "max_tilt", 1000.0, 8000.0, deg * 100.0),
            p("PILOT_TKOFF_ALT", REAL32, hold, "takeoff_altitude", 50.0, 10000.0, 100.0),
        ]
        out += arducopter_axes(ac, loop, deg)
        if s.loop_rate_hz:
            out.append(ro("SCHED_LOOP_RATE", INT16, lambda: s.loop_rate_hz, "read at boot ([sitl].loop_rate_hz)"))
    return ParamTable(out, bytewise=px4)


# The inner loops' parameters per axis (roll, pitch, yaw): PX4's names, setting prefix, ranges of the attitude P,
# rate P, I, D and limit [deg/s], from PX4's parameter definitions (mc_att_control, mc_rate_control).
PX4_AXES = (("ROLL", "RR", "roll", (0.1, 12.0), (0.01, 0.5), (0.0, 100.0), (0.0, 1.0)),
            ("PITCH", "PR", "pitch", (0.1, 12.0), (0.01, 0.6), (0.0, 100.0), (0.0, 1.0)),
            ("YAW", "YR", "yaw", (0.1, 5.0), (0.01, 0.6), (0.0, 100.0), (0.0, 1.0)))
# ArduCopter's: name infix, limit letter, ranges of ATC_ANG_*_P, ATC_RAT_*_P, _I, _D and ATC_ACCEL_*_MAX [cdeg/s^2].
ARDUCOPTER_AXES = (("RLL", "R", (3.0, 12.0), (0.01, 0.5), (0.0, 2.0), (0.0, 0.05), (0.0, 180000.0)),
                   ("PIT", "P", (3.0, 12.0), (0.01, 0.5), (0.0, 2.0), (0.0, 0.05), (0.0, 180000.0)),
                   ("YAW", "Y", (3.0, 12.0), (0.1, 2.5), (0.0, 1.0), (0.0, 0.02), (0.0, 72000.0)))


def px4_axes(px, loop, deg: float) -> list[Param]:
    """MC_<AXIS>_P, MC_<AXIS>RATE_P/I/D/MAX, MC_<xR>_INT_LIM of the three axes, and MC_YAW_WEIGHT."""
    out = [loop("MC_YAW_WEIGHT", REAL32, px, "mc_yaw_weight", 0.01, 1.0)]
    for name, lim, key, att_p, rate_p, rate_i, rate_d in PX4_AXES:
        out += [loop(f"MC_{name}_P", REAL32, px, f"mc_{key}_p", *att_p),
                loop(f"MC_{name}RATE_P", REAL32, px, f"mc_{key}rate_p", *rate_p),
                loop(f"MC_{name}RATE_I", REAL32, px, f"mc_{key}rate_i", *rate_i),
                loop(f"MC_{name}RATE_D", REAL32, px, f"mc_{key}rate_d", *rate_d),
                loop(f"MC_{name}RATE_MAX", REAL32, px, f"mc_{key}rate_max", 1.0, 1800.0, deg),
                loop(f"MC_{lim}_INT_LIM", REAL32, px, f"mc_{lim.lower()}_int_lim", 0.0, 1.0)]
    return out


def arducopter_axes(ac, loop, deg: float) -> list[Param]:
    """ATC_ANG_<AX>_P, ATC_RAT_<AX>_P/I/D/IMAX/FLTT/FLTE/FLTD, ATC_RATE_<x>_MAX, ATC_ACCEL_<x>_MAX per axis."""
    out = []
    for name, lim, ang_p, rate_p, rate_i, rate_d, accel in ARDUCOPTER_AXES:
        a, r = name.lower(), lim.lower()
        out += [loop(f"ATC_ANG_{name}_P", REAL32, ac, f"atc_ang_{a}_p", *ang_p),
                loop(f"ATC_RAT_{name}_P", REAL32, ac, f"atc_rat_{a}_p", *rate_p),
                loop(f"ATC_RAT_{name}_I", REAL32, ac, f"atc_rat_{a}_i", *rate_i),
                loop(f"ATC_RAT_{name}_D", REAL32, ac, f"atc_rat_{a}_d", *rate_d),
                loop(f"ATC_RAT_{name}_IMAX", REAL32, ac, f"atc_rat_{a}_imax", 0.0, 1.0)]
        out += [loop(f"ATC_RAT_{name}_{f}", REAL32, ac, f"atc_rat_{a}_{f.lower()}", 0.0, 100.0)
                for f in ("FLTT", "FLTE", "FLTD")]
        out += [loop(f"ATC_RATE_{lim}_MAX", REAL32, ac, f"atc_rate_{r}_max", 0.0, 1080.0, deg),
                loop(f"ATC_ACCEL_{lim}_MAX", REAL32, ac, f"atc_accel_{r}_max", *accel, deg * 100.0)]
    return out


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
