"""Endpoint strings and the loopback policy, defined once for MAVLink links and zenoh sessions.

The policy: nothing listens on, binds to or connects to an address off this machine unless the user
explicitly allows it (`allow_remote` for MAVLink, `allow_non_loopback` for zenoh); loopback is
127.0.0.0/8, ::1 and ``localhost``.

Two grammars:

* MAVLink (pymavlink's syntax, `parse_mavlink_endpoint`): ``udpout:HOST:PORT`` sends to HOST:PORT and
  receives the replies; ``udpin:HOST:PORT`` listens and replies to every peer it has heard from;
  ``tcpin:HOST:PORT`` listens for one TCP client, ``tcp:HOST:PORT`` connects; or a serial device path.
  HOST is an IPv4 address or localhost; UDP broadcast and the other pymavlink transports are refused.
* zenoh (`check_zenoh_endpoint`): ``tcp/HOST:PORT``, HOST an IPv4 or bracketed IPv6 address or a name.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

from slungload.errors import CompanionError, ConfigError

MAVLINK_NETWORK_KINDS = ("udpout", "udpin", "tcpin", "tcp")
# pymavlink transports this project does not open (broadcast and multicast would leave the machine).
MAVLINK_REFUSED_KINDS = ("udpbcast", "mcast", "udp", "tcp+", "ws", "wss", "wsserver", "uds", "unix")  # loopback-ok: a refusal (or its doc), not a use

_ZENOH_ENDPOINT = re.compile(r"^tcp/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})$")


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and for loopback addresses; any other host name may resolve anywhere."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ------------------------------------------------------------------------------------------------------ MAVLink

class EndpointError(CompanionError):
    """A MAVLink endpoint string that is malformed or not allowed (a bad argument)."""

    exit_code = 2


@dataclass(frozen=True)
class MavlinkEndpoint:
    """A parsed MAVLink endpoint: ``kind`` is udpout, udpin, tcpin, tcp or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    text: str = ""

    @property
    def listens(self) -> bool:
        return self.kind in ("udpin", "tcpin")


def _is_ipv4(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        return False


def parse_mavlink_endpoint(text: str, allow_remote: bool = False) -> MavlinkEndpoint:
    """Validate a MAVLink endpoint string; raise EndpointError naming what is wrong."""
    if not isinstance(text, str) or not text:
        raise EndpointError("empty MAVLink endpoint")
    kind, sep, rest = text.partition(":")
    if kind in MAVLINK_REFUSED_KINDS:
        raise EndpointError(f"endpoint {text!r}: {kind}: is not supported "
                            "(use udpout:, udpin:, tcpin:, tcp: or a serial device path)")
    if kind in MAVLINK_NETWORK_KINDS and sep:
        host, sep2, port_s = rest.rpartition(":")
        if not sep2 or not host:
            raise EndpointError(f"endpoint {text!r}: expected {kind}:HOST:PORT")
        try:
            port = int(port_s)
        except ValueError:
            raise EndpointError(f"endpoint {text!r}: port {port_s!r} is not a number") from None
        if not 0 <= port <= 65535 or (port == 0 and kind in ("udpout", "tcp")):
            raise EndpointError(f"endpoint {text!r}: port {port} out of range")
        if host not in ("localhost", "0.0.0.0") and not _is_ipv4(host):
            raise EndpointError(f"endpoint {text!r}: host {host!r} must be an IPv4 address or localhost")
        if not allow_remote and not is_loopback(host):
            raise EndpointError(f"endpoint {text!r}: {host} is not a loopback address; "
                                "only loopback is allowed unless remote endpoints are explicitly enabled")
        return MavlinkEndpoint(kind=kind, host=host, port=port, text=text)
    if text.startswith("/") or text.startswith("."):
        return MavlinkEndpoint(kind="serial", device=text, text=text)
    raise EndpointError(f"endpoint {text!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT, "
                        "tcp:HOST:PORT or a serial device path")


# ------------------------------------------------------------------------------------------------------ zenoh

def check_zenoh_endpoint(endpoint: str, key: str, allow_non_loopback: bool = False,
                         allow_port_zero: bool = False) -> str:
    """Accept ``tcp/HOST:PORT`` where HOST is loopback unless explicitly allowed; ConfigError names `key`."""
    m = _ZENOH_ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ConfigError(key, f"expected an endpoint tcp/HOST:PORT (e.g. tcp/127.0.0.1:7447), got {endpoint!r}")
    port = int(m["port"])
    if port > 65535 or (port == 0 and not allow_port_zero):
        raise ConfigError(key, f"port must be in 1..65535, got {port} in {endpoint}")
    if not allow_non_loopback and not is_loopback(m["host"].strip("[]")):
        raise ConfigError(key, f"{endpoint} is not a loopback address; telemetry stays on this machine unless "
                               f"you pass --allow-non-loopback (or set telemetry.allow_non_loopback = true)")
    return endpoint
