"""The ``[telemetry]`` configuration: `TelemetryConfig`, its validation, the TOML section and the
command-line flags of the programs that publish (docs/telemetry.md, "Configuration").
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

from slungload.errors import ConfigError
from slungload.io.endpoints import check_zenoh_endpoint

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_VEHICLE = "uav1"
MODES = ("client", "peer")
# Rates are per topic [Hz]; 0 turns a topic off.  These are the rated topics (the others are sent as they happen).
DEFAULT_RATES = {"state": 250.0, "reference": 250.0, "control": 250.0, "timing": 10.0, "status": 1.0,
                 "truth": 250.0}
MAX_RATE_HZ = 10000.0
DEFAULT_QUEUE = 1024  # steps held while the sender thread is busy or connecting (4 s at 250 Hz)
# The sender thread looks at its queue every FLUSH_INTERVAL s instead of being woken by every step: the
# loop's hand-off is then a deque append with no system call (docs/performance.md, "Telemetry", has the numbers).
DEFAULT_FLUSH_INTERVAL = 0.01
# What the topic rates are judged on: the samples' own time, or the wall clock (a loop faster than real time).
PACES = ("sample", "wall")

_VEHICLE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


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
        check_zenoh_endpoint(ep, item(keys["connect"], i), cfg.allow_non_loopback)
    for i, ep in enumerate(cfg.listen):
        check_zenoh_endpoint(ep, item(keys["listen"], i), cfg.allow_non_loopback, allow_port_zero=True)
    if cfg.mode == "client" and cfg.listen:
        raise ConfigError(keys["listen"], 'a client does not listen; use mode = "peer" to accept connections')
    if cfg.enabled and not cfg.connect and not cfg.listen:
        raise ConfigError(keys["connect"], "needs at least one endpoint to connect to (or, for a peer, to listen on)")
    if cfg.queue < 1:
        raise ConfigError(keys["queue"], f"must be >= 1, got {cfg.queue}")
    return cfg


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
