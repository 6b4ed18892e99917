"""`companion monitor`: a live terminal view of the zenoh telemetry of one or many vehicles.

The command only wires the parts together: a `companion.ground.listener.Listener` feeds a
`companion.ground.board.Board`, which `companion.ground.screen.render` draws (the dashboard); ``--jsonl``
streams the samples instead, ``--record FILE`` keeps them (`companion.ground.recording`) for
``companion report FILE``.
"""

from __future__ import annotations

import math
import shutil
import signal
import sys
import threading
import time
from collections import deque

from companion.argtypes import positive_seconds
from companion.ground.board import STALE_AFTER, Board
from companion.ground.listener import Listener
from companion.ground.recording import Recorder, sample_line
from companion.ground.screen import Style, render
from slungload.io.endpoints import check_zenoh_endpoint
from slungload.io.telemetry import (
    DEFAULT_ENDPOINT, MODES, RETRY_S, check_vehicle_id, key_expr,
)

REDRAW_TTY = 0.2  # [s] (5 Hz)
REDRAW_PLAIN = 1.0  # [s] when stdout is not a terminal
MAX_PENDING_LINES = 200_000  # --jsonl/--record lines waiting for the writer; beyond this they are dropped


def add_parser(sub) -> None:
    m = sub.add_parser("monitor", help="live view of the zenoh telemetry of one or many vehicles (docs/telemetry.md)")
    m.add_argument("--vehicle", default="*", help="vehicle id to show, or * for all (default)")
    m.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint, repeatable (default {DEFAULT_ENDPOINT}, or telemetry.connect of --config)")
    m.add_argument("--mode", choices=MODES, help="zenoh session mode (default client)")
    m.add_argument("--config", help="take the endpoints and mode from this scenario's [telemetry]")
    m.add_argument("--jsonl", action="store_true", help="stream the samples as JSON lines to stdout (no dashboard)")
    m.add_argument("--record", metavar="FILE", help="record every sample to FILE (JSON lines; companion report FILE)")
    m.add_argument("--duration", type=positive_seconds, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    m.add_argument("--stale", type=positive_seconds, default=STALE_AFTER, metavar="S",
                   help=f"show a source as stale after S silent seconds (default {STALE_AFTER:g})")
    m.add_argument("--allow-non-loopback", action="store_true",
                   help="accept endpoints that are not on this machine (off by default)")
    m.set_defaults(func=run)


def _settings(args):
    connect, mode, allow = None, None, args.allow_non_loopback
    if args.config:
        from slungload.io.config import load

        cfg = load(args.config).config.telemetry.build()
        connect, mode, allow = cfg.connect, cfg.mode, allow or cfg.allow_non_loopback
    if args.connect:
        connect = tuple(check_zenoh_endpoint(ep, "--connect", allow) for ep in args.connect)
    connect = connect or (DEFAULT_ENDPOINT,)
    mode = args.mode or mode or "client"
    if args.vehicle != "*":
        check_vehicle_id(args.vehicle, "--vehicle")
    return connect, mode, allow


class _Lines:
    """Sample lines for --jsonl/--record, queued by zenoh's thread and written by the main one."""

    def __init__(self):
        self.pending: deque = deque()
        self.dropped = 0

    def __call__(self, sample: dict) -> None:
        if len(self.pending) >= MAX_PENDING_LINES:
            self.dropped += 1
            return
        self.pending.append(sample_line(sample))

    def take(self) -> list[str]:
        q = self.pending
        return [q.popleft() for _ in range(len(q))]


def run(args) -> int:
    connect, mode, allow = _settings(args)
    where = f"{', '.join(connect)} ({mode})"
    board = Board(args.vehicle, args.stale)
    lines = _Lines() if (args.jsonl or args.record) else None
    keys = key_expr(args.vehicle, "*")
    record = Recorder(args.record, keys, connect) if args.record else None
    out = sys.stdout
    tty = out.isatty()
    style = Style(color=tty, unicode=(out.encoding or "").lower().replace("-", "") in ("utf8", "utf16"))
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    print(f"companion monitor: listening on {keys} via {where}", file=sys.stderr, flush=True)
    listener = Listener(board, connect, mode, args.vehicle, allow, on_sample=lines)
    start = time.monotonic()
    deadline = start + args.duration if args.duration else math.inf
    redraw = REDRAW_TTY if tty else REDRAW_PLAIN
    next_draw = start
    reported_error = False
    try:
        if tty and not args.jsonl:
            out.write("\x1b[?25l")  # hide the cursor while redrawing
        while not stop.is_set():
            now = time.monotonic()
            if lines is not None:
                batch = lines.take()
                if batch:
                    text = "\n".join(batch) + "\n"
                    if record is not None:
                        record.write(text)
                    if args.jsonl:
                        out.write(text)
                        out.flush()
            if listener.error and not reported_error and now - start > 2 * RETRY_S:
                print(f"companion monitor: cannot reach zenoh at {where}: {listener.error}; still trying",
                      file=sys.stderr, flush=True)
                reported_error = True
            if not args.jsonl and now >= next_draw:
                board.sample_history()
                width = shutil.get_terminal_size((120, 40)).columns
                frame = render(board, now, where, listener.connected, style, width)
                if tty:
                    out.write("\x1b[H\x1b[2J" + frame + "\n")
                else:
                    out.write(frame + "\n\n")
                out.flush()
                next_draw = now + redraw
            if now >= deadline:
                break
            stop.wait(min(0.05 if lines is not None else redraw, max(0.0, deadline - now)))
    except BrokenPipeError:
        # The reader went away (e.g. `| head`): stop quietly; point stdout at nothing so the final flush works.
        import os

        sys.stdout = open(os.devnull, "w")
    except KeyboardInterrupt:
        pass
    finally:
        listener.close()
        if lines is not None:
            batch = lines.take()
            if batch and record is not None:
                record.write("\n".join(batch) + "\n")
            if batch and args.jsonl:
                try:
                    sys.stdout.write("\n".join(batch) + "\n")
                    sys.stdout.flush()
                except BrokenPipeError:
                    pass
        if record is not None:
            record.close()
        if tty and not args.jsonl:
            out.write("\x1b[?25h")
            out.flush()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    dropped = f", {lines.dropped} not written (writer fell behind)" if lines is not None and lines.dropped else ""
    print(f"companion monitor: {board.samples} samples from {len(board.vehicles)} vehicle(s), "
          f"{board.malformed} malformed{dropped}" + ("" if listener.ever_connected else f"; never connected to {where}"),
          file=sys.stderr)
    return 0
