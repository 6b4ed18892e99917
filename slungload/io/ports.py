"""Free loopback ports for child processes and tests: bind port 0 on 127.0.0.1 and read back what the OS gave.

The port is free when this returns, not reserved: another process may take it before the caller binds it.
Good enough for a child started at once on loopback; never use it for a port that must be held.
"""

from __future__ import annotations

import socket


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (MAVLink endpoints)."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (zenoh endpoints, MAVLink over TCP)."""
    return _free_port(socket.SOCK_STREAM)
