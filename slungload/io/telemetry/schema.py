"""The telemetry payload schema, version `SCHEMA_VERSION` (docs/telemetry.md): key expressions, the topics and
their typed fields, the bodies built from the programs' values, `encode` and the checking `decode`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import Enum

from slungload import frames
from slungload.references import F_ORDER, REF_F, REF_Z, Z_ORDER

SCHEMA_VERSION = 1
KEY_PREFIX = "slungload"
ENCODING = "application/json"  # the zenoh encoding of every payload (schema: ENCODING_SCHEMA)
ENCODING_SCHEMA = f"slungload.io.telemetry.v{SCHEMA_VERSION}"
SOURCES = ("companion", "sitl")
# Who said an event: the publishing program itself (its source), or the autopilot whose STATUSTEXT the companion relays.
ORIGINS = SOURCES + ("autopilot",)
SEVERITIES = ("debug", "info", "notice", "warning", "error", "critical")
# Topics published under slungload/<vehicle>/<topic>.  `events` are sent as they happen; `status` on every change
# and repeated at its rate; the others are streams at a rate per topic.
TOPICS = ("state", "reference", "control", "timing", "status", "events", "truth")
RELIABLE_TOPICS = ("status", "events")  # rare and wanted: never dropped for congestion or a full queue
# Each publisher also answers queries on these keys (a zenoh queryable): its latest status and its recent events,
# so a monitor that joins late still gets them (docs/telemetry.md, "Late joiners").
QUERYABLE_TOPICS = RELIABLE_TOPICS
EVENT_HISTORY = 32  # the recent events a publisher keeps for queries


def key_expr(vehicle: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{vehicle}/{topic}"


class Kind(Enum):
    """The JSON type of a field."""

    NUMBER = "number"  # a JSON number, or null where the value was not finite (or is unknown)
    INTEGER = "integer"
    BOOL = "bool"
    STRING = "string"


_PYTHON_TYPES = {Kind.NUMBER: (int, float), Kind.INTEGER: (int,), Kind.BOOL: (bool,), Kind.STRING: (str,)}


@dataclass(frozen=True)
class Field:
    """One field of a payload: `length` makes it a list of that many values; `optional` fields may be null or
    absent (a field added within a schema version is optional, so payloads of earlier publishers still decode)."""

    name: str
    kind: Kind
    unit: str = ""
    meaning: str = ""
    length: int | None = None
    optional: bool = False

    @property
    def type_name(self) -> str:
        """As docs/telemetry.md writes it: ``number``, ``number[7]``, ``integer?``."""
        return self.kind.value + (f"[{self.length}]" if self.length is not None else "") + ("?" if self.optional else "")

    def accepts(self, value) -> bool:
        if value is None and self.optional:
            return True
        if self.length is None:
            return _scalar_ok(value, self.kind)
        return isinstance(value, list) and len(value) == self.length and all(_scalar_ok(v, self.kind) for v in value)


def _scalar_ok(value, kind: Kind) -> bool:
    if value is None:
        return kind is Kind.NUMBER
    if isinstance(value, bool):  # a bool is a Python int, but not a JSON number
        return kind is Kind.BOOL
    return isinstance(value, _PYTHON_TYPES[kind])


NUMBER, INTEGER, BOOL, STRING = Kind.NUMBER, Kind.INTEGER, Kind.BOOL, Kind.STRING

STATE_FIELDS = ("x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad")
STATE_UNITS = ("m", "m/s", "m", "m/s", "rad", "rad/s", "rad", "rad/s")
STATE_MEANINGS = ("position, forward", "velocity, forward", "altitude, up", "climb rate", "pitch angle",
                  "pitch rate", "cable (payload) angle", "cable angle rate")
DIST_FIELDS = ("dist_fx", "dist_fz", "dist_tau")

# A 3D flight's fields (`[world] model = "3d"`, companion.telemetry's `publish_step3d`): optional, so planar
# publishers and readers are as they were; in 3D the planar fields carry the North channel (as in log.csv).
STATE3D = (
    Field("p_n", NUMBER, "m", "position, North (NED)", optional=True),
    Field("p_e", NUMBER, "m", "position, East", optional=True),
    Field("p_d", NUMBER, "m", "position, Down", optional=True),
    Field("v_n", NUMBER, "m/s", "velocity, North", optional=True),
    Field("v_e", NUMBER, "m/s", "velocity, East", optional=True),
    Field("v_d", NUMBER, "m/s", "velocity, Down", optional=True),
    Field("q", NUMBER, "", "attitude quaternion (w, x, y, z), body FRD to NED", length=4, optional=True),
    Field("roll", NUMBER, "rad", "roll (ZYX Euler angles of q)", optional=True),
    Field("pitch", NUMBER, "rad", "pitch", optional=True),
    Field("yaw", NUMBER, "rad", "yaw (heading)", optional=True),
    Field("yawd", NUMBER, "rad/s", "yaw rate", optional=True),
    Field("w", NUMBER, "rad/s", "body rates (p, q, r), FRD", length=3, optional=True),
    Field("c", NUMBER, "", "unit cable vector, vehicle to payload (NED)", length=3, optional=True),
    Field("alpha_n", NUMBER, "rad", "cable angle asin c_n (positive: payload north of the vehicle)", optional=True),
    Field("alpha_e", NUMBER, "rad", "cable angle asin c_e (positive: payload east of the vehicle)", optional=True),
    Field("east", NUMBER, "m, m/s, m, m/s, rad, rad/s, rad, rad/s",
          "the East channel as a planar state (p_e, v_e, z, zd, theta_e, thetad_e, alpha_pe, alphad_pe)",
          length=8, optional=True),
    Field("alpha_n_est", NUMBER, "rad", "swing estimator: asin c_n (null without an estimator)", optional=True),
    Field("alpha_e_est", NUMBER, "rad", "swing estimator: asin c_e", optional=True),
    Field("alpha_n_sigma", NUMBER, "rad", "swing estimator: 1-sigma of alpha_n_est", optional=True),
    Field("alpha_e_sigma", NUMBER, "rad", "swing estimator: 1-sigma of alpha_e_est", optional=True),
    Field("m_c_est", NUMBER, "kg", "swing estimator: payload mass", optional=True),
    Field("f_n_est", NUMBER, "N", "swing estimator: force on the body, North", optional=True),
    Field("f_e_est", NUMBER, "N", "swing estimator: force on the body, East", optional=True),
)
# The SITL's truth in a 3D world: the state's 3D fields (no estimator's) and the disturbance in NED / FRD.
TRUTH3D = tuple(f for f in STATE3D if not f.name.endswith(("_est", "_sigma"))) + (
    Field("dist_n", NUMBER, "N", "disturbance force on the body, North (null if not given)", optional=True),
    Field("dist_e", NUMBER, "N", "disturbance force on the body, East", optional=True),
    Field("dist_d", NUMBER, "N", "disturbance force on the body, Down", optional=True),
    Field("dist_tau_frd", NUMBER, "N m", "disturbance torque on the body (x, y, z), FRD", length=3, optional=True),
)
REFERENCE3D = (
    Field("F_e_d", NUMBER, "m, m/s, ..., m/s^6", "East flat-output reference and its derivatives 1..6 (null where "
                                                   "not given)", length=F_ORDER + 1, optional=True),
    Field("yaw_d", NUMBER, "rad, rad/s", "yaw reference and its rate", length=2, optional=True),
)
CONTROL3D = (
    Field("e_Fe", NUMBER, "m", "East flat-output error F_e - F_e_d", optional=True),
    Field("e_h", NUMBER, "m", "horizontal flat-output error, sqrt(e_F^2 + e_Fe^2)", optional=True),
    Field("theta_n_sp", NUMBER, "rad", "thrust tilt setpoint toward North", optional=True),
    Field("theta_e_sp", NUMBER, "rad", "thrust tilt setpoint toward East", optional=True),
    Field("q_sp", NUMBER, "", "attitude setpoint quaternion (w, x, y, z), body FRD to NED", length=4, optional=True),
    Field("roll_sp", NUMBER, "rad", "attitude setpoint: roll (ZYX Euler angles of q_sp)", optional=True),
    Field("pitch_sp", NUMBER, "rad", "attitude setpoint: pitch", optional=True),
    Field("yaw_sp", NUMBER, "rad", "attitude setpoint: yaw", optional=True),
    Field("rates_sp", NUMBER, "rad/s", "body rates sent or fed forward (p, q, r), FRD", length=3, optional=True),
    Field("sat_tilt", BOOL, "", "tilt clipped to its limit", optional=True),
)

HEADER = (
    Field("v", INTEGER, "", f"schema version, {SCHEMA_VERSION}"),
    Field("vehicle", STRING, "", "vehicle id (the <vehicle> of the key expression)"),
    Field("topic", STRING, "", "topic (the <topic> of the key expression)"),
    Field("source", STRING, "", "publishing program: companion or sitl"),
    Field("run", STRING, "", "random id of the publishing session; a new one means the program restarted"),
    Field("seq", INTEGER, "", "sample number on this topic in this run, from 0 (gaps are lost samples)"),
    Field("t", NUMBER, "s", "sample time on the publisher's clock (controller or simulation time); null before the "
                            "first step"),
    Field("wall", NUMBER, "s", "Unix time when the publisher handed the sample over"),
)
SCHEMA = {
    "state": tuple(Field(f, NUMBER, u, m) for f, u, m in zip(STATE_FIELDS, STATE_UNITS, STATE_MEANINGS)) + STATE3D,
    "reference": (
        Field("F_d", NUMBER, "m, m/s, ..., m/s^6", "flat-output reference F_d and its derivatives 1..6",
              length=F_ORDER + 1),
        Field("z_d", NUMBER, "m, m/s, m/s^2, m/s^3", "altitude reference z_d and its derivatives 1..3",
              length=Z_ORDER + 1),
    ) + REFERENCE3D,
    "control": (
        Field("u1", NUMBER, "N", "total thrust command"),
        Field("tau", NUMBER, "N m", "pitch torque command"),
        Field("s", NUMBER, "m/s", "altitude sliding variable (null where the controller has none)"),
        Field("sigma", NUMBER, "m/s^5", "flat-output sliding variable (null where none)"),
        Field("e_F", NUMBER, "m", "flat-output error F - F_d"),
        Field("e_z", NUMBER, "m", "altitude error z - z_d"),
        Field("sat_u1", BOOL, "", "thrust clipped to its limits"),
        Field("sat_tau", BOOL, "", "torque clipped to its limits"),
    ) + CONTROL3D,
    "timing": (
        Field("period", NUMBER, "s", "time since the previous step began (last step)"),
        Field("period_max", NUMBER, "s", "largest period since the previous timing sample"),
        Field("latency", NUMBER, "s", "state received to setpoint sent, last step (compute + send)"),
        Field("latency_max", NUMBER, "s", "largest latency since the previous timing sample"),
        Field("overruns", INTEGER, "", "steps so far that overran their period (the loop's count)", optional=True),
        Field("steps", INTEGER, "", "steps handed to telemetry so far"),
        Field("dropped", INTEGER, "", "samples telemetry did not publish so far (queue full or zenoh unreachable)"),
    ),
    "status": (
        Field("link", STRING, "", "MAVLink link state (e.g. up, down)", optional=True),
        Field("session", STRING, "", "companion session state (e.g. connecting, active, closed)", optional=True),
        Field("mode", STRING, "", "flight mode", optional=True),
        Field("armed", BOOL, "", "vehicle armed", optional=True),
    ),
    "events": (
        Field("text", STRING, "", "what happened"),
        Field("severity", STRING, "", "one of " + ", ".join(SEVERITIES)),
        Field("origin", STRING, "", "who said it: " + ", ".join(ORIGINS) + " (absent: the source itself)",
              optional=True),
    ),
    "truth": tuple(Field(f, NUMBER, u, f"true {m}") for f, u, m in zip(STATE_FIELDS, STATE_UNITS, STATE_MEANINGS)) + (
        Field("dist_fx", NUMBER, "N", "disturbance force along x on the body (null if not given)"),
        Field("dist_fz", NUMBER, "N", "disturbance force along z on the body (null if not given)"),
        Field("dist_tau", NUMBER, "N m", "disturbance pitch torque (null if not given)"),
    ) + TRUTH3D,
}
HEADER_NAMES = frozenset(f.name for f in HEADER)


# ------------------------------------------------------------------------------------------------------ bodies

def json_number(v):
    """A float for JSON: non-finite values (and None) become null."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def state_body(values) -> dict:
    if len(values) != len(STATE_FIELDS):
        raise ValueError(f"a state has {len(STATE_FIELDS)} values, got {len(values)}")
    return dict(zip(STATE_FIELDS, map(json_number, values)))


def reference_body(ref) -> dict:
    if len(ref) < REF_Z + Z_ORDER + 1:
        raise ValueError(f"a reference sample has {REF_Z + Z_ORDER + 1} values, got {len(ref)}")
    return {"F_d": [json_number(v) for v in ref[REF_F:REF_F + F_ORDER + 1]],
            "z_d": [json_number(v) for v in ref[REF_Z:REF_Z + Z_ORDER + 1]]}


def control_body(cmd) -> dict:
    return {"u1": json_number(cmd.u1), "tau": json_number(cmd.tau), "s": json_number(cmd.s),
            "sigma": json_number(cmd.sigma), "e_F": json_number(cmd.e_F), "e_z": json_number(cmd.e_z),
            "sat_u1": bool(cmd.sat_u1), "sat_tau": bool(cmd.sat_tau)}


def state3d_fields(s3, east, yaw, yawd) -> dict:
    """The 3D fields of a state or truth sample (STATE3D, no estimator's) of the 19-vector `s3` (slungload.plant3d
    layout), its East channel `east` (8) and its yaw and yaw rate [rad, rad/s]."""
    q = s3[6:10]
    roll, pitch, _ = frames.euler_from_quaternion(*q)
    c_n, c_e = s3[13], s3[14]
    num = json_number
    return {"p_n": num(s3[0]), "p_e": num(s3[1]), "p_d": num(s3[2]), "v_n": num(s3[3]), "v_e": num(s3[4]),
            "v_d": num(s3[5]), "q": [num(v) for v in q], "roll": num(roll), "pitch": num(pitch), "yaw": num(yaw),
            "yawd": num(yawd), "w": [num(v) for v in s3[10:13]], "c": [num(v) for v in s3[13:16]],
            "alpha_n": num(math.asin(max(-1.0, min(1.0, c_n)))), "alpha_e": num(math.asin(max(-1.0, min(1.0, c_e)))),
            "east": [num(v) for v in east]}


def truth_body(raw) -> dict:
    """(state, disturbance): planar, the paper-frame 8-vector and [fx, fz, tau]; 3D, the 19-vector and
    [f_n, f_e, f_d, tau_x, tau_y, tau_z] (NED / FRD), the planar fields then carrying the North channel."""
    values, dist = raw
    if len(values) == 19:
        return _truth3d_body(values, dist)
    body = state_body(values)
    if dist is not None and len(dist) != len(DIST_FIELDS):
        raise ValueError(f"a disturbance has {len(DIST_FIELDS)} values [fx, fz, tau], got {len(dist)}")
    body.update(zip(DIST_FIELDS, map(json_number, dist) if dist is not None else (None, None, None)))
    return body


def check_extra(fields: dict) -> dict:
    """Extra status fields must be JSON scalars (strings, booleans, finite numbers, null)."""
    for k, v in fields.items():
        if not isinstance(k, str) or k in HEADER_NAMES:
            raise ValueError(f"status field {k!r} is not allowed")
        if not (v is None or isinstance(v, (str, bool, int)) or (isinstance(v, float) and math.isfinite(v))):
            raise ValueError(f"status field {k!r} must be a string, boolean, finite number or None, got {v!r}")
    return fields


# ------------------------------------------------------------------------------------------------------ payloads

def encode(vehicle: str, topic: str, source: str, run: str, seq: int, t, wall: float, body: dict) -> bytes:
    """One payload: the header fields, then the topic's fields, as compact UTF-8 JSON."""
    payload = {"v": SCHEMA_VERSION, "vehicle": vehicle, "topic": topic, "source": source, "run": run, "seq": seq,
               "t": json_number(t), "wall": wall}
    payload.update(body)
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()


class PayloadError(ValueError):
    """A payload that does not follow the schema (the reason is the message)."""


def decode(key: str, payload: bytes) -> dict:
    """The sample of a payload received on `key`, checked against the schema; raises PayloadError.

    Unknown fields are kept (readers ignore what they do not know); a missing optional field reads as null;
    a missing or mistyped field, another schema version, or a header that disagrees with the key expression
    is an error.
    """
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != KEY_PREFIX:
        raise PayloadError(f"key {key!r} is not {KEY_PREFIX}/<vehicle>/<topic>")
    try:
        d = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise PayloadError(f"not JSON: {exc}") from None
    if not isinstance(d, dict):
        raise PayloadError(f"expected a JSON object, got {type(d).__name__}")
    if d.get("v") != SCHEMA_VERSION or isinstance(d.get("v"), bool):
        raise PayloadError(f"schema version {d.get('v')!r}, this reader knows {SCHEMA_VERSION}")
    for f in HEADER:
        if f.name not in d or not f.accepts(d[f.name]):
            raise PayloadError(f"header field {f.name!r} missing or not a {f.type_name}")
    if d["vehicle"] != parts[1] or d["topic"] != parts[2]:
        raise PayloadError(f"header says {d['vehicle']}/{d['topic']} but the key is {key}")
    if d["topic"] not in SCHEMA:
        raise PayloadError(f"unknown topic {d['topic']!r}")
    for f in SCHEMA[d["topic"]]:
        if f.optional and f.name not in d:
            d[f.name] = None
        elif f.name not in d or not f.accepts(d[f.name]):
            raise PayloadError(f"{d['topic']}.{f.name} missing or not a {f.type_name}")
    if d["topic"] == "events":
        if d["severity"] not in SEVERITIES:
            raise PayloadError(f"events.severity {d['severity']!r} is not one of {', '.join(SEVERITIES)}")
        if d["origin"] is not None and d["origin"] not in ORIGINS:
            raise PayloadError(f"events.origin {d['origin']!r} is not one of {', '.join(ORIGINS)}")
    return d


def _truth3d_body(s3, dist) -> dict:
    north, east, yaw, yawd = frames.channels_from_state3d(s3)
    body = state_body(north.tolist())
    body.update(state3d_fields(s3, east.tolist(), yaw, yawd))
    if dist is not None and len(dist) != 6:
        raise ValueError(f"a 3D disturbance has 6 values [f_n, f_e, f_d, tau_x, tau_y, tau_z], got {len(dist)}")
    d = dist if dist is not None else (None,) * 6
    planar = (None, None, None) if dist is None else (d[0], frames.z_from_down(d[2]), frames.tau_from_body_moment(d[4]))
    body.update(zip(DIST_FIELDS, map(json_number, planar)))
    body.update(dist_n=json_number(d[0]), dist_e=json_number(d[1]), dist_d=json_number(d[2]),
                dist_tau_frd=[json_number(v) for v in d[3:6]])
    return body
