"""Telemetry over zenoh, shared by the companion and the SITL.

Everything a program needs to publish or read telemetry, without importing
`companion` (the SITL may not):

* the ``[telemetry]`` configuration (`TelemetryConfig`, `parse_section`,
  `config_from_document`) and the matching command-line flags
  (`add_arguments`, `apply_arguments`);
* `zenoh_config`, the one place a zenoh configuration is made: multicast
  scouting and gossip off, explicit ``tcp/HOST:PORT`` endpoints, loopback
  only unless the user explicitly allows other addresses;
* the payload schema, version `SCHEMA_VERSION` (`SCHEMA`, `encode`, `decode`),
  documented in docs/telemetry.md;
* `Sender`: a zenoh session owned by a background thread and fed through a
  bounded queue, so that the caller's hand-off is a few list operations and a
  deque append, and never waits on the network, a missing router or a slow
  subscriber;
* `TruthPublisher`, which the SITL calls with its true state
  (``slungload/<vehicle>/truth``).

The companion's control-loop publisher is `companion.telemetry.TelemetryPublisher`.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import logging
import math
import re
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

from slungload.io.config import Section
from slungload.errors import ConfigError
from slungload.references import F_ORDER, REF_F, REF_Z, Z_ORDER

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
KEY_PREFIX = "slungload"
ENCODING = "application/json"  # the zenoh encoding of every payload (schema: ENCODING_SCHEMA)
ENCODING_SCHEMA = f"slungload.io.telemetry.v{SCHEMA_VERSION}"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_VEHICLE = "uav1"
MODES = ("client", "peer")
SOURCES = ("companion", "sitl")
SEVERITIES = ("debug", "info", "notice", "warning", "error", "critical")

# Topics published under slungload/<vehicle>/<topic>.  Rates are per topic [Hz]; 0 turns a topic off.
# `events` are sent as they happen; `status` is sent on every change and repeated at its rate.
TOPICS = ("state", "reference", "control", "timing", "status", "events", "truth")
RATED_TOPICS = ("state", "reference", "control", "timing", "status", "truth")
DEFAULT_RATES = {"state": 250.0, "reference": 250.0, "control": 250.0, "timing": 10.0, "status": 1.0,
                 "truth": 250.0}
MAX_RATE_HZ = 10000.0
DEFAULT_QUEUE = 1024  # steps held while the sender thread is busy or connecting (4 s at 250 Hz)
# The sender thread looks at its queue every FLUSH_INTERVAL s instead of being woken by every step: the
# loop's hand-off is then a deque append with no system call (docs/performance.md, "Telemetry", has the numbers).
DEFAULT_FLUSH_INTERVAL = 0.01
RETRY_S = 1.0  # between attempts to open a client session when no router answers

STATE_FIELDS = ("x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad")
STATE_UNITS = ("m", "m/s", "m", "m/s", "rad", "rad/s", "rad", "rad/s")
STATE_MEANINGS = ("position, forward", "velocity, forward", "altitude, up", "climb rate", "pitch angle",
                  "pitch rate", "cable (payload) angle", "cable angle rate")
CONTROL_FIELDS = ("u1", "tau", "s", "sigma", "e_F", "e_z", "sat_u1", "sat_tau")
DIST_FIELDS = ("dist_fx", "dist_fz", "dist_tau")

# Payload schema, version 1: (field, JSON type, unit, meaning) per topic, after the header fields.
# Types: "number" is a JSON number, or null where the value was not finite (or is unknown);
# "number[n]" a list of n of those; "bool", "string", "integer" may be null where marked "?".
HEADER = (
    ("v", "integer", "", f"schema version, {SCHEMA_VERSION}"),
    ("vehicle", "string", "", "vehicle id (the <vehicle> of the key expression)"),
    ("topic", "string", "", "topic (the <topic> of the key expression)"),
    ("source", "string", "", "publishing program: companion or sitl"),
    ("run", "string", "", "random id of the publishing session; a new one means the program restarted"),
    ("seq", "integer", "", "sample number on this topic in this run, from 0 (gaps are lost samples)"),
    ("t", "number", "s", "sample time on the publisher's clock (controller or simulation time); null before the first step"),
    ("wall", "number", "s", "Unix time when the publisher handed the sample over"),
)
SCHEMA = {
    "state": tuple((f, "number", u, m) for f, u, m in zip(STATE_FIELDS, STATE_UNITS, STATE_MEANINGS)),
    "reference": (
        ("F_d", f"number[{F_ORDER + 1}]", "m, m/s, ..., m/s^6", "flat-output reference F_d and its derivatives 1..6"),
        ("z_d", f"number[{Z_ORDER + 1}]", "m, m/s, m/s^2, m/s^3", "altitude reference z_d and its derivatives 1..3"),
    ),
    "control": (
        ("u1", "number", "N", "total thrust command"),
        ("tau", "number", "N m", "pitch torque command"),
        ("s", "number", "m/s", "altitude sliding variable (null where the controller has none)"),
        ("sigma", "number", "m/s^5", "flat-output sliding variable (null where none)"),
        ("e_F", "number", "m", "flat-output error F - F_d"),
        ("e_z", "number", "m", "altitude error z - z_d"),
        ("sat_u1", "bool", "", "thrust clipped to its limits"),
        ("sat_tau", "bool", "", "torque clipped to its limits"),
    ),
    "timing": (
        ("period", "number", "s", "time since the previous step began (last step)"),
        ("period_max", "number", "s", "largest period since the previous timing sample"),
        ("latency", "number", "s", "state received to setpoint sent, last step (compute + send)"),
        ("latency_max", "number", "s", "largest latency since the previous timing sample"),
        ("overruns", "integer?", "", "steps so far that overran their period (the loop's count)"),
        ("steps", "integer", "", "steps handed to telemetry so far"),
        ("dropped", "integer", "", "samples telemetry did not publish so far (queue full or zenoh unreachable)"),
    ),
    "status": (
        ("link", "string?", "", "MAVLink link state (e.g. up, down)"),
        ("session", "string?", "", "companion session state (e.g. connecting, active, closed)"),
        ("mode", "string?", "", "flight mode"),
        ("armed", "bool?", "", "vehicle armed"),
    ),
    "events": (
        ("text", "string", "", "what happened"),
        ("severity", "string", "", "one of " + ", ".join(SEVERITIES)),
    ),
    "truth": tuple((f, "number", u, f"true {m}") for f, u, m in zip(STATE_FIELDS, STATE_UNITS, STATE_MEANINGS)) + (
        ("dist_fx", "number", "N", "disturbance force along x on the body (null if not given)"),
        ("dist_fz", "number", "N", "disturbance force along z on the body (null if not given)"),
        ("dist_tau", "number", "N m", "disturbance pitch torque (null if not given)"),
    ),
}

_VEHICLE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_ENDPOINT = re.compile(r"^tcp/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})$")


# --------------------------------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class TelemetryConfig:
    """The validated ``[telemetry]`` section (defaults: one machine, a router on tcp/127.0.0.1:7447)."""

    enabled: bool = True
    vehicle_id: str = DEFAULT_VEHICLE
    mode: str = "client"  # client | peer
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()  # peer only
    allow_non_loopback: bool = False
    queue: int = DEFAULT_QUEUE
    flush_interval: float = DEFAULT_FLUSH_INTERVAL  # [s]; 0: the caller wakes the sender at every step
    rates: dict = field(default_factory=lambda: dict(DEFAULT_RATES))  # topic -> Hz
    pace: str = "auto"  # what the rates are judged on: sample | wall | auto (wall in lockstep, else sample)

    def resolved_pace(self, lockstep: bool) -> str:
        return ("wall" if lockstep else "sample") if self.pace == "auto" else self.pace


def check_vehicle_id(vehicle: str, key: str) -> str:
    """A vehicle id is one key-expression chunk: letters, digits, '_', '-', '.' (no '/', '*', '$', '?', '#', '@')."""
    if not isinstance(vehicle, str) or not _VEHICLE.match(vehicle):
        raise ConfigError(key, f"a vehicle id is 1-64 letters, digits, '_', '-' or '.' (not starting with '-' "
                               f"or '.'), got {vehicle!r}")
    return vehicle


def check_endpoint(endpoint: str, key: str, allow_non_loopback: bool = False, allow_port_zero: bool = False) -> str:
    """Accept ``tcp/HOST:PORT`` where HOST is loopback (127.0.0.0/8, ::1, localhost) unless explicitly allowed."""
    m = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ConfigError(key, f"expected an endpoint tcp/HOST:PORT (e.g. {DEFAULT_ENDPOINT}), got {endpoint!r}")
    port = int(m["port"])
    if port > 65535 or (port == 0 and not allow_port_zero):
        raise ConfigError(key, f"port must be in 1..65535, got {port} in {endpoint}")
    host = m["host"].strip("[]")
    if host == "localhost":
        return endpoint
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False  # a host name other than localhost may resolve anywhere
    if not loopback:
        if not allow_non_loopback:
            raise ConfigError(key, f"{endpoint} is not a loopback address; telemetry stays on this machine unless "
                                   f"you pass --allow-non-loopback (or set telemetry.allow_non_loopback = true)")
        return endpoint  # loopback-ok: the user explicitly allowed non-loopback endpoints
    return endpoint


def validate(cfg: TelemetryConfig, keys: dict | None = None) -> TelemetryConfig:
    """Check a configuration as a whole; `keys` maps field names to the key (or flag) to name in errors."""
    keys = {"vehicle_id": "telemetry.vehicle_id", "mode": "telemetry.mode", "connect": "telemetry.connect",
            "listen": "telemetry.listen", "queue": "telemetry.queue", **(keys or {})}
    check_vehicle_id(cfg.vehicle_id, keys["vehicle_id"])
    if cfg.mode not in MODES:
        raise ConfigError(keys["mode"], f"must be one of {', '.join(MODES)}; got {cfg.mode!r}")
    def item(base, i):  # a TOML list element is named by index; a repeated flag by its name
        return base if base.startswith("-") else f"{base}[{i}]"

    for i, ep in enumerate(cfg.connect):
        check_endpoint(ep, item(keys["connect"], i), cfg.allow_non_loopback)
    for i, ep in enumerate(cfg.listen):
        check_endpoint(ep, item(keys["listen"], i), cfg.allow_non_loopback, allow_port_zero=True)
    if cfg.mode == "client" and cfg.listen:
        raise ConfigError(keys["listen"], 'a client does not listen; use mode = "peer" to accept connections')
    if cfg.enabled and not cfg.connect and not cfg.listen:
        raise ConfigError(keys["connect"], "needs at least one endpoint to connect to (or, for a peer, to listen on)")
    if cfg.queue < 1:
        raise ConfigError(keys["queue"], f"must be >= 1, got {cfg.queue}")
    return cfg


def _strings(sec: Section, name: str, default: tuple) -> tuple[str, ...]:
    v = sec.raw(name, list(default))
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise ConfigError(sec.key(name), f"expected a list of endpoint strings, got {v!r}")
    return tuple(v)


def parse_section(sec: Section) -> TelemetryConfig:
    """Validate a ``[telemetry]`` table (the companion registers this in `companion.config.OTHER_SECTIONS`)."""
    base = TelemetryConfig()
    rates = dict(DEFAULT_RATES)
    rsec = sec.table("rates", required=False)
    if rsec is not None:
        for topic in RATED_TOPICS:
            rates[topic] = rsec.number(topic, DEFAULT_RATES[topic], nonneg=True, hi=MAX_RATE_HZ)
        rsec.done()
    allow = sec.boolean("allow_non_loopback", False)
    cfg = TelemetryConfig(
        enabled=sec.boolean("enabled", True),
        vehicle_id=sec.string("vehicle_id", base.vehicle_id),
        mode=sec.string("mode", base.mode, choices=MODES),
        connect=_strings(sec, "connect", base.connect),
        listen=_strings(sec, "listen", base.listen),
        allow_non_loopback=allow,
        queue=sec.integer("queue", base.queue, lo=1, hi=1_000_000),
        flush_interval=sec.number("flush_interval", base.flush_interval, nonneg=True, hi=1.0),
        rates=rates,
        pace=sec.string("pace", base.pace, choices=("auto",) + PACES),
    )
    sec.done()
    return validate(cfg)


def config_from_document(data: dict) -> TelemetryConfig:
    """The telemetry configuration of a parsed TOML document (defaults when it has no [telemetry])."""
    if "telemetry" not in data:
        return TelemetryConfig()
    return parse_section(Section(data["telemetry"], "telemetry"))


def add_arguments(parser) -> None:
    """Flags that override ``[telemetry]`` for a program that publishes (the companion's run, the SITL)."""
    g = parser.add_argument_group("telemetry (zenoh; docs/telemetry.md)")
    g.add_argument("--no-telemetry", action="store_true", help="do not publish telemetry")
    g.add_argument("--vehicle-id", help=f"telemetry vehicle id (key slungload/<id>/...; default {DEFAULT_VEHICLE})")
    g.add_argument("--zenoh-mode", choices=MODES, help="zenoh session mode (default client)")
    g.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})")
    g.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on (peer)")
    g.add_argument("--allow-non-loopback", action="store_true",
                   help="accept endpoints that are not on this machine (off by default)")


def apply_arguments(cfg: TelemetryConfig, args) -> TelemetryConfig:
    """`cfg` with the flags of `add_arguments` applied, validated; errors name the flag."""
    changes = {}
    if getattr(args, "no_telemetry", False):
        changes["enabled"] = False
    if getattr(args, "vehicle_id", None) is not None:
        changes["vehicle_id"] = args.vehicle_id
    if getattr(args, "zenoh_mode", None) is not None:
        changes["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_connect", None):
        changes["connect"] = tuple(args.zenoh_connect)
    if getattr(args, "zenoh_listen", None):
        changes["listen"] = tuple(args.zenoh_listen)
    if getattr(args, "allow_non_loopback", False):
        changes["allow_non_loopback"] = True
    keys = {"vehicle_id": "--vehicle-id" if "vehicle_id" in changes else "telemetry.vehicle_id",
            "mode": "--zenoh-mode" if "mode" in changes else "telemetry.mode",
            "connect": "--zenoh-connect" if "connect" in changes else "telemetry.connect",
            "listen": "--zenoh-listen" if "listen" in changes else "telemetry.listen"}
    return validate(replace(cfg, **changes), keys)


def zenoh_config(mode: str, listen=(), connect=(), allow_non_loopback: bool = False):
    """A zenoh configuration: multicast scouting and gossip off, only the given endpoints, loopback unless allowed.

    zenoh's own defaults multicast scouting messages and listen on every interface;
    every session this project opens is configured here instead.
    """
    import zenoh

    if mode not in MODES + ("router",):
        raise ConfigError("mode", f"must be one of client, peer, router; got {mode!r}")
    for ep in connect:
        check_endpoint(ep, "connect", allow_non_loopback)
    for ep in listen:
        check_endpoint(ep, "listen", allow_non_loopback, allow_port_zero=mode == "peer")
    if mode == "client" and listen:
        raise ConfigError("listen", "a client does not listen")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def key_expr(vehicle: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{vehicle}/{topic}"


# ------------------------------------------------------------------------------------------------------ the schema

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


def truth_body(raw) -> dict:
    values, dist = raw
    body = state_body(values)
    if dist is not None and len(dist) != len(DIST_FIELDS):
        raise ValueError(f"a disturbance has {len(DIST_FIELDS)} values [fx, fz, tau], got {len(dist)}")
    body.update(zip(DIST_FIELDS, map(json_number, dist) if dist is not None else (None, None, None)))
    return body


def check_extra(fields: dict) -> dict:
    """Extra status fields must be JSON scalars (strings, booleans, finite numbers, null)."""
    for k, v in fields.items():
        if not isinstance(k, str) or k in {f for f, *_ in HEADER}:
            raise ValueError(f"status field {k!r} is not allowed")
        if not (v is None or isinstance(v, (str, bool, int)) or (isinstance(v, float) and math.isfinite(v))):
            raise ValueError(f"status field {k!r} must be a string, boolean, finite number or None, got {v!r}")
    return fields


def encode(vehicle: str, topic: str, source: str, run: str, seq: int, t, wall: float, body: dict) -> bytes:
    """One payload: the header fields, then the topic's fields, as compact UTF-8 JSON."""
    payload = {"v": SCHEMA_VERSION, "vehicle": vehicle, "topic": topic, "source": source, "run": run, "seq": seq,
               "t": json_number(t), "wall": wall}
    payload.update(body)
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()


class PayloadError(ValueError):
    """A payload that does not follow the schema (the reason is the message)."""


_HEADER_TYPES = {name: kind for name, kind, *_ in HEADER}


def _check(value, kind: str) -> bool:
    if kind.endswith("?"):
        if value is None:
            return True
        kind = kind[:-1]
    if kind == "number":
        return value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))
    if kind.startswith("number["):
        n = int(kind[7:-1])
        return isinstance(value, list) and len(value) == n and all(_check(v, "number") for v in value)
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "string":
        return isinstance(value, str)
    raise AssertionError(kind)


def decode(key: str, payload: bytes) -> dict:
    """The sample of a payload received on `key`, checked against the schema; raises PayloadError.

    Unknown fields are kept (readers ignore what they do not know); a missing
    or mistyped field, another schema version, or a header that disagrees with
    the key expression is an error.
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
    for name, kind in _HEADER_TYPES.items():
        if name not in d or not _check(d[name], kind if name != "t" else "number?"):
            raise PayloadError(f"header field {name!r} missing or not a {kind}")
    if d["vehicle"] != parts[1] or d["topic"] != parts[2]:
        raise PayloadError(f"header says {d['vehicle']}/{d['topic']} but the key is {key}")
    if d["topic"] not in SCHEMA:
        raise PayloadError(f"unknown topic {d['topic']!r}")
    for name, kind, *_ in SCHEMA[d["topic"]]:
        if name not in d or not _check(d[name], kind):
            raise PayloadError(f"{d['topic']}.{name} missing or not a {kind}")
    if d["topic"] == "events" and d["severity"] not in SEVERITIES:
        raise PayloadError(f"events.severity {d['severity']!r} is not one of {', '.join(SEVERITIES)}")
    return d


# ------------------------------------------------------------------------------------------------------ publishing

class Decimator:
    """Let samples through at about `rate_hz`, judged on the sample time (a rate at or above the step rate passes every step).

    Slots are a fixed schedule (the average rate is exact); a step is due when
    it falls within half a step (or half a period, if shorter) before its
    slot, so a loop at the topic's rate with jitter up to a sixth of its
    period publishes every step, and a faster loop is cut to the rate.
    """

    __slots__ = ("period", "next_due", "last_t")

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.next_due = -math.inf
        self.last_t = -math.inf

    def due(self, t: float) -> bool:
        if self.period == math.inf:
            return False
        if t < self.last_t:  # the clock went back (a new run): start over
            self.next_due = -math.inf
        step = t - self.last_t
        self.last_t = t
        if t < self.next_due - 0.5 * min(self.period, step):
            return False
        # Keep the schedule (average rate exact) unless we fell a whole period behind it.
        self.next_due = self.next_due + self.period if t - self.next_due < self.period else t + self.period
        return True


RELIABLE_TOPICS = ("status", "events")
# What the topic rates are judged on: the samples' own time, or the wall clock (a loop faster than real time).
PACES = ("sample", "wall")
CLOSE_LINGER_S = 0.1


class Sender:
    """A zenoh session for one publishing program, owned by a background thread and fed by a bounded queue.

    `submit_step` appends ``(t, wall, ((topic, raw), ...))`` to the queue (when
    the queue is full the step is dropped and counted); it makes no system
    call unless ``flush_interval`` is 0, when it also wakes the thread.  The
    thread looks at the queue every ``flush_interval`` s, turns each `raw`
    into the topic's fields with ``bodies[topic]``, encodes and ``put()``s.
    Opening the session, a missing router (reported once, retried every
    `RETRY_S`) and slow subscribers (zenoh's congestion control drops) are all
    the thread's business.  The latest status is repeated at the status rate
    so that a monitor that joins late sees it.
    """

    def __init__(self, config: TelemetryConfig, vehicle_id: str | None, source: str, bodies: dict):
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}")
        self.config = config
        self.vehicle_id = check_vehicle_id(vehicle_id if vehicle_id is not None else config.vehicle_id, "vehicle_id")
        self.source = source
        self.run = secrets.token_hex(4)
        self.dropped = 0  # samples not published: queue full, or zenoh unreachable
        self.published = 0
        self.connected = False
        self.error: str | None = None  # the last connection or publishing error, for `stats()`
        self._bodies = {"status": dict, "events": dict, **bodies}
        self._seq = dict.fromkeys(self._bodies, 0)
        self._queue: deque = deque()
        self._cap = config.queue
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._bad_sample_reported = False
        # None: the caller wakes the thread at every step; else the thread looks every `_poll` s by itself.
        self._poll = config.flush_interval or None
        self._status: dict | None = None
        self._status_t = None
        rate = config.rates.get("status", DEFAULT_RATES["status"])
        self._status_period = 1.0 / rate if rate > 0 else None
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{source}-{self.vehicle_id}", daemon=True)
        self._thread.start()
        atexit.register(self.close, 1.0)  # a program that forgets close() still sends its last samples

    # --- the caller's side (any thread): cheap, never blocks
    def submit(self, topic: str, t, wall: float, raw) -> None:
        if topic in RELIABLE_TOPICS and not self._closed:
            # Rare and wanted: never dropped for a full queue (the cap bounds the streams, not these).
            self._queue.append((t, wall, ((topic, raw),)))
            self._wake.set()
            return
        self.submit_step(t, wall, ((topic, raw),))

    def submit_step(self, t, wall: float, samples) -> None:
        """Hand over the samples of one step, ``((topic, raw), ...)`` all at time `t`: one queue entry."""
        if self._closed:
            return
        q = self._queue
        if len(q) >= self._cap:
            self.dropped += len(samples)
            return
        q.append((t, wall, samples))
        # The thread drains until the queue is empty before it waits again, so only the entry that finds the
        # queue empty needs to wake it (a wake-up costs the caller a futex call, the rest is a deque append).
        if len(q) == 1 and (self._poll is None or samples[0][0] in ("status", "events")):
            self._wake.set()

    def stats(self) -> dict:
        return {"vehicle": self.vehicle_id, "source": self.source, "run": self.run, "connected": self.connected,
                "published": self.published, "dropped": self.dropped, "queued": len(self._queue),
                "error": self.error}

    def close(self, timeout: float = 2.0) -> None:
        """Publish what is queued (within `timeout`), close the session and stop the thread; idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("telemetry (%s %s): the sender did not stop within %.1f s; abandoning it",
                        self.source, self.vehicle_id, timeout)

    # --- the thread
    def _open_session(self):
        import zenoh

        cfg = self.config
        return zenoh.open(zenoh_config(cfg.mode, cfg.listen, cfg.connect, cfg.allow_non_loopback))

    def _where(self) -> str:
        eps = list(self.config.connect) + [f"listen {e}" for e in self.config.listen]
        return f"{', '.join(eps)} ({self.config.mode})"

    def _merge_status(self, t, raw) -> dict:
        self._status = {**(self._status or {f: None for f, *_ in SCHEMA["status"]}), **raw}
        self._status_t = t
        return self._status

    def _discard_queue(self) -> None:
        q = self._queue
        while q:
            t, _, samples = q.popleft()
            for topic, raw in samples:
                if topic == "status":
                    self._merge_status(t, raw)  # kept: the heartbeat publishes it once connected
                else:
                    self.dropped += 1

    def _connect(self):
        import zenoh

        reported = False
        while not self._stop.is_set():
            try:
                session = self._open_session()
            except zenoh.ZError as exc:
                self.error = str(exc).split(" at /")[0].strip()  # drop zenoh's source location
                if not reported:
                    log.warning("telemetry (%s %s): cannot reach zenoh at %s: %s; retrying every %g s, samples are "
                                "dropped meanwhile", self.source, self.vehicle_id, self._where(), self.error, RETRY_S)
                    reported = True
                self._discard_queue()
                self._stop.wait(RETRY_S)
                continue
            self.error = None
            if reported:
                log.warning("telemetry (%s %s): connected to zenoh at %s", self.source, self.vehicle_id, self._where())
            elif self.config.mode == "peer" and not (session.info.routers_zid() or session.info.peers_zid()):
                # A peer opens without anyone to talk to and keeps trying to connect: say so once.
                log.warning("telemetry (%s %s): no zenoh router or peer at %s yet; publishing anyway, it will connect "
                            "when one appears", self.source, self.vehicle_id, self._where())
            return session
        return None

    def _run(self) -> None:
        import zenoh

        try:
            session = self._connect()
            if session is None:
                return
            try:
                self.connected = True
                encoding = zenoh.Encoding(ENCODING).with_schema(ENCODING_SCHEMA)
                # Streams may drop under congestion; the rare status and events must arrive.
                pubs = {topic: session.declare_publisher(
                    key_expr(self.vehicle_id, topic), encoding=encoding,
                    congestion_control=zenoh.CongestionControl.BLOCK if topic in RELIABLE_TOPICS
                    else zenoh.CongestionControl.DROP)
                    for topic in self._bodies}
                self._serve(pubs)
                for pub in pubs.values():
                    pub.undeclare()
                time.sleep(CLOSE_LINGER_S)  # the last samples are still in zenoh's queue: let them out
            finally:
                self.connected = False
                session.close()
        except Exception as exc:  # telemetry must never take the program down: report, stop publishing
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("telemetry (%s %s): stopped publishing: %s", self.source, self.vehicle_id, self.error)
            self._closed = True

    def _serve(self, pubs) -> None:
        next_beat = time.monotonic() + (self._status_period or math.inf)
        while True:
            self._wake.wait(min(self._poll or 1.0, max(0.0, next_beat - time.monotonic())))
            self._wake.clear()
            stopping = self._stop.is_set()
            self._drain(pubs)
            now = time.monotonic()
            if self._status is not None and now >= next_beat:
                self._publish(pubs, "status", self._status_t, time.time(), self._status)
            if now >= next_beat:
                next_beat = now + self._status_period
            if stopping:
                return

    def _drain(self, pubs) -> None:
        q = self._queue
        while q:
            t, wall, samples = q.popleft()
            for topic, raw in samples:
                if topic == "status":
                    raw = self._merge_status(t, raw)
                try:
                    body = self._bodies[topic](raw)
                    payload = encode(self.vehicle_id, topic, self.source, self.run, self._seq[topic], t, wall, body)
                except (TypeError, ValueError, AttributeError, IndexError) as exc:
                    # A sample the caller got wrong (e.g. a state of the wrong length) is skipped, not fatal.
                    self.dropped += 1
                    if not self._bad_sample_reported:
                        self._bad_sample_reported = True
                        log.error("telemetry (%s %s): skipped a %s sample that cannot be encoded: %s (reported once)",
                                  self.source, self.vehicle_id, topic, exc)
                    continue
                self._put(pubs, topic, payload)
                # Give the GIL back between samples so a caller waiting for it (the control loop) waits at most
                # one sample's encoding, not a whole backlog's.
                time.sleep(0)

    def _publish(self, pubs, topic: str, t, wall: float, body: dict) -> None:
        self._put(pubs, topic, encode(self.vehicle_id, topic, self.source, self.run, self._seq[topic], t, wall, body))

    def _put(self, pubs, topic: str, payload: bytes) -> None:
        self._seq[topic] += 1
        pubs[topic].put(payload)
        self.published += 1


class PublisherBase:
    """What every publishing program shares: events, counters, close (a context manager).

    Subclasses set ``_sender`` (a `Sender`, or None when telemetry is off) and ``_last_t``.
    """

    _sender: "Sender | None" = None
    _last_t = None

    def event(self, text: str, severity: str = "info", *, t: float | None = None) -> None:
        """Publish an event now (severity: debug, info, notice, warning, error, critical)."""
        if severity not in SEVERITIES:
            raise ValueError(f"severity must be one of {', '.join(SEVERITIES)}, got {severity!r}")
        if self._sender is not None:
            self._sender.submit("events", self._last_t if t is None else t, time.time(),
                                {"text": str(text), "severity": severity})

    def stats(self) -> dict:
        """Counters: published, dropped (queue full or unreachable), queued, connected, run id, last error."""
        return self._sender.stats() if self._sender else {"enabled": False}

    def close(self, timeout: float = 2.0) -> None:
        """Publish what is queued (within `timeout`) and close the session; idempotent."""
        if self._sender is not None:
            self._sender.close(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TruthPublisher(PublisherBase):
    """The SITL's true state on ``slungload/<vehicle>/truth`` (and its events), rate-limited on the sample time.

    Call `publish` every physics or controller step; steps beyond
    ``rates.truth`` are skipped at the cost of a comparison.  Never blocks;
    safe without a router (reported once); `close` when done.
    """

    def __init__(self, config: TelemetryConfig | None = None, vehicle_id: str | None = None, *,
                 pace: str = "sample"):
        """`pace` = "wall": the truth rate is judged on the wall clock (lockstep runs faster than real time)."""
        if pace not in PACES:
            raise ValueError(f"pace must be one of {PACES}, got {pace!r}")
        self._wall_paced = pace == "wall"
        self.config = config or TelemetryConfig()
        self._sender = None
        if self.config.enabled:
            self._sender = Sender(self.config, vehicle_id, "sitl", {"truth": truth_body})
        self._truth = Decimator(self.config.rates.get("truth", DEFAULT_RATES["truth"]))
        self.vehicle_id = self._sender.vehicle_id if self._sender else (vehicle_id or self.config.vehicle_id)
        self._last_t = None

    def publish(self, t: float, state, disturbance=None) -> None:
        """`state` = [x, xd, z, zd, theta, thetad, alpha, alphad] (paper frame, SI); `disturbance` = [fx N, fz N, tau N m] or None."""
        if self._sender is None or not self._truth.due(time.monotonic() if self._wall_paced else t):
            return
        self._last_t = t
        values = state.tolist() if hasattr(state, "tolist") else list(state)
        dist = None if disturbance is None else (
            disturbance.tolist() if hasattr(disturbance, "tolist") else list(disturbance))
        self._sender.submit("truth", t, time.time(), (values, dist))

