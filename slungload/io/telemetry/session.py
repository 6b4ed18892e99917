"""The zenoh side of telemetry: `zenoh_config`, the one place this project makes a zenoh configuration, and
what every session's owner shares (the retry period, zenoh's errors as one line).

zenoh's own defaults multicast scouting messages and listen on every interface; every session this
project opens (publishers, monitors, `companion router`) is configured here instead: multicast scouting
and gossip off, only the given ``tcp/HOST:PORT`` endpoints, loopback unless explicitly allowed.
"""

from __future__ import annotations

import json

from slungload.errors import ConfigError
from slungload.io.endpoints import check_zenoh_endpoint
from slungload.io.telemetry.config import MODES

RETRY_S = 1.0  # between attempts to open a client session when no router answers


def zenoh_config(mode: str, listen=(), connect=(), allow_non_loopback: bool = False):
    """A zenoh configuration: multicast scouting and gossip off, only the given endpoints, loopback unless allowed."""
    import zenoh

    if mode not in MODES + ("router",):
        raise ConfigError("mode", f"must be one of client, peer, router; got {mode!r}")
    for ep in connect:
        check_zenoh_endpoint(ep, "connect", allow_non_loopback)
    for ep in listen:
        check_zenoh_endpoint(ep, "listen", allow_non_loopback, allow_port_zero=mode == "peer")
    if mode == "client" and listen:
        raise ConfigError("listen", "a client does not listen")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def error_text(exc: Exception) -> str:
    """A zenoh error as one line, without the Rust source location zenoh appends."""
    return str(exc).split(" at /")[0].strip()
