"""`companion router`: a zenoh router in this process, for machines without zenohd.

The companion, the SITL and `companion monitor` connect to it (default
``tcp/127.0.0.1:7447``).  It listens only where told (loopback unless
``--allow-non-loopback``), with multicast scouting and gossip off, and runs
until Ctrl-C, SIGTERM or ``--duration``.  In production a zenohd per machine
does this job (docs/telemetry.md).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time

from slungload.errors import CompanionError
from slungload.io.endpoints import check_zenoh_endpoint
from slungload.io.telemetry import DEFAULT_ENDPOINT, error_text, zenoh_config
from companion.argtypes import positive_seconds


def add_parser(sub) -> None:
    r = sub.add_parser("router", help=f"host a zenoh router for the telemetry (default {DEFAULT_ENDPOINT})")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_ENDPOINT})")
    r.add_argument("--allow-non-loopback", action="store_true",
                   help="accept endpoints that are not on this machine (off by default)")
    r.add_argument("--duration", type=positive_seconds, metavar="S", help="stop after S seconds (default: until Ctrl-C/SIGTERM)")
    r.set_defaults(func=run)


def run(args) -> int:
    import zenoh

    listen = tuple(check_zenoh_endpoint(ep, "--listen", args.allow_non_loopback) for ep in (args.listen or [DEFAULT_ENDPOINT]))
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        try:
            session = zenoh.open(zenoh_config("router", listen=listen, allow_non_loopback=args.allow_non_loopback))
        except zenoh.ZError as exc:
            raise CompanionError(f"cannot start a zenoh router on {', '.join(listen)}: "
                                 f"{error_text(exc)}") from None
        try:
            print(f"companion router: listening on {', '.join(listen)} (zid {session.zid()}); Ctrl-C to stop",
                  file=sys.stderr, flush=True)
            deadline = time.monotonic() + args.duration if args.duration else math.inf
            while not stop.is_set() and time.monotonic() < deadline:
                stop.wait(min(1.0, max(0.0, deadline - time.monotonic())))
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("companion router: stopped", file=sys.stderr, flush=True)
    return 0
