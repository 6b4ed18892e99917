"""`companion monitor`: a live terminal view of the zenoh telemetry of one or many vehicles.

Three parts, usable separately:

* `Board`, the receiving model: checks every payload against the schema
  (`slungload.io.telemetry.decode`; malformed ones are skipped and counted),
  keeps the latest sample per vehicle and topic, per-topic rates, ages and
  lost-sample counts (from sequence gaps), and notices restarts (a new run id)
  and silence (stale);
* `Listener`, a zenoh session that feeds a Board and keeps trying to connect
  while no router answers;
* `render`, the dashboard text (plain ANSI, or plain text when stdout is not
  a terminal), and `run`, the command: dashboard, ``--jsonl`` to stream the
  samples, ``--record FILE`` to keep them for ``companion report FILE``.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime

from companion.argtypes import positive_seconds
from slungload.errors import CompanionError
from slungload.io.telemetry import (
    DEFAULT_ENDPOINT, KEY_PREFIX, MODES, RETRY_S, SOURCES, PayloadError, check_endpoint, check_vehicle_id,
    config_from_document, decode, zenoh_config,
)

log = logging.getLogger(__name__)

STALE_AFTER = 1.0  # a source that sent nothing for this long is shown as stale [s]
RATE_WINDOW = 2.0  # rates are counted over this window [s]
HISTORY = 60  # sparkline points, one per redraw
REDRAW_TTY = 0.2  # [s] (5 Hz)
REDRAW_PLAIN = 1.0  # [s] when stdout is not a terminal
MAX_PENDING_LINES = 200_000  # --jsonl/--record lines waiting for the writer; beyond this they are dropped
RECORDING = "slungload.io.telemetry"  # the "recording" field of a recording's first line
TOPIC_ORDER = ("state", "reference", "control", "timing", "status", "events", "truth")
SPARK = "▁▂▃▄▅▆▇█"
SPARK_ASCII = "_.-~=+*#"


class TopicView:
    """What a monitor knows of one topic of one vehicle."""

    __slots__ = ("count", "lost", "first_rx", "last_rx", "rx", "last")

    def __init__(self):
        self.count = 0  # samples accepted
        self.lost = 0  # samples missing from the sequence numbers
        self.first_rx = math.nan
        self.last_rx = math.nan  # monotonic receive time
        self.rx: deque = deque()  # receive times within RATE_WINDOW
        self.last: dict | None = None

    def rate(self, now: float) -> float:
        while self.rx and self.rx[0] < now - RATE_WINDOW:
            self.rx.popleft()
        span = min(RATE_WINDOW, now - self.first_rx)
        return len(self.rx) / span if span > 0.2 else math.nan


class VehicleView:
    """What a monitor knows of one vehicle: its topics, its publishers' runs and restarts, recent events."""

    def __init__(self, vehicle: str):
        self.vehicle = vehicle
        self.topics: dict[str, TopicView] = {}
        self.runs: dict[str, str] = {}  # source -> run id
        self.restarts: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.last_rx: dict[str, float] = {}  # source -> monotonic receive time
        self.seq: dict[tuple[str, str], int] = {}  # (topic, source) -> last seq
        self.events: deque = deque(maxlen=4)
        self.history: dict[str, deque] = {}

    def topic(self, name: str) -> TopicView:
        v = self.topics.get(name)
        if v is None:
            v = self.topics[name] = TopicView()
        return v

    def latest(self, topic: str) -> dict | None:
        v = self.topics.get(topic)
        return v.last if v else None

    def source_state(self, source: str, now: float, stale_after: float) -> str:
        rx = self.last_rx.get(source)
        if rx is None:
            return "absent"
        return "live" if now - rx <= stale_after else "stale"


class Board:
    """The receiving side's model of every vehicle heard from; thread-safe (zenoh calls `ingest` from its thread)."""

    def __init__(self, vehicle: str = "*", stale_after: float = STALE_AFTER):
        self.vehicle = vehicle
        self.stale_after = stale_after
        self.vehicles: dict[str, VehicleView] = {}
        self.samples = 0
        self.malformed = 0
        self.last_malformed: str | None = None
        self.lock = threading.Lock()

    def ingest(self, key: str, payload: bytes, now: float | None = None) -> dict | None:
        """Check and record one sample; return it, or None if it was malformed (counted, skipped)."""
        now = time.monotonic() if now is None else now
        try:
            d = decode(key, payload)
        except PayloadError as exc:
            with self.lock:
                self.malformed += 1
                self.last_malformed = f"{key}: {exc}"
            return None
        with self.lock:
            self.samples += 1
            v = self.vehicles.get(d["vehicle"])
            if v is None:
                v = self.vehicles[d["vehicle"]] = VehicleView(d["vehicle"])
            src, topic = d["source"], d["topic"]
            if v.runs.get(src) != d["run"]:
                if src in v.runs:
                    v.restarts[src] = v.restarts.get(src, 0) + 1
                v.runs[src] = d["run"]
                for k in [k for k in v.seq if k[1] == src]:
                    del v.seq[k]
            tv = v.topic(topic)
            prev = v.seq.get((topic, src))
            if prev is not None and d["seq"] > prev + 1:
                tv.lost += d["seq"] - prev - 1
            if prev is None or d["seq"] > prev:
                v.seq[(topic, src)] = d["seq"]
            tv.count += 1
            if tv.count == 1:
                tv.first_rx = now
            tv.last_rx = now
            tv.rx.append(now)
            tv.last = d
            v.last_rx[src] = now
            if topic == "events":
                v.events.append(d)
        return d

    def sample_history(self) -> None:
        """Append each vehicle's current values to its sparkline history (called once per redraw)."""
        with self.lock:
            for v in self.vehicles.values():
                for name, value in _tracked(v).items():
                    h = v.history.get(name)
                    if h is None:
                        h = v.history[name] = deque(maxlen=HISTORY)
                    h.append(value)


def _tracked(v: VehicleView) -> dict:
    st, ctl, tr = v.latest("state") or {}, v.latest("control") or {}, v.latest("truth") or {}
    return {"e_F": ctl.get("e_F"), "e_z": ctl.get("e_z"), "alpha": st.get("alpha", tr.get("alpha")),
            "theta": st.get("theta", tr.get("theta")), "u1": ctl.get("u1"), "tau": ctl.get("tau")}


# ------------------------------------------------------------------------------------------------------- receiving

class Listener:
    """A zenoh session subscribed to ``slungload/<vehicle>/*`` that feeds a `Board`.

    The session is opened in a background thread, retried every
    `slungload.io.telemetry.RETRY_S` while no router answers, so a monitor can
    start before the router and the companion.  `on_sample(sample)` is called
    (from zenoh's thread) for every accepted sample.
    """

    def __init__(self, board: Board, connect=(DEFAULT_ENDPOINT,), mode: str = "client", vehicle: str = "*",
                 allow_non_loopback: bool = False, on_sample=None):
        self.board = board
        self.connect = tuple(connect)
        self.mode = mode
        self.key_expr = f"{KEY_PREFIX}/{vehicle}/*"
        self.on_sample = on_sample
        self.connected = False
        self.ever_connected = False
        self.error: str | None = None
        self._config = zenoh_config(mode, (), self.connect, allow_non_loopback)
        self._stop = threading.Event()
        self._subscribed = threading.Event()
        self._callback_failed = False
        self._thread = threading.Thread(target=self._run, name="telemetry-listener", daemon=True)
        self._thread.start()

    def wait_subscribed(self, timeout: float) -> bool:
        return self._subscribed.wait(timeout)

    def _on_sample(self, sample) -> None:
        try:
            d = self.board.ingest(str(sample.key_expr), sample.payload.to_bytes())
            if d is not None and self.on_sample is not None:
                self.on_sample(d)
        except Exception:  # a bug here must not silence the monitor: say so once, keep receiving
            if not self._callback_failed:
                self._callback_failed = True
                log.exception("monitor: failed to handle a sample")

    def _run(self) -> None:
        import zenoh

        while not self._stop.is_set():
            try:
                session = zenoh.open(self._config)
            except zenoh.ZError as exc:
                self.error = str(exc).split(" at /")[0].strip()
                self._stop.wait(RETRY_S)
                continue
            try:
                sub = session.declare_subscriber(self.key_expr, self._on_sample)
                self.error = None
                self._subscribed.set()
                while not self._stop.is_set():
                    info = session.info
                    self.connected = bool(info.routers_zid() or info.peers_zid())
                    self.ever_connected |= self.connected
                    self._stop.wait(0.5)
                sub.undeclare()
            finally:
                self.connected = False
                session.close()
            return

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout)


# ------------------------------------------------------------------------------------------------------- rendering

def sparkline(values, unicode: bool = True) -> str:
    chars = SPARK if unicode else SPARK_ASCII
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = min(finite), max(finite)
    out = []
    for v in values:
        if v is None or not math.isfinite(v):
            out.append(" ")
        elif hi - lo <= 1e-12 * max(1.0, abs(hi)):
            out.append(chars[len(chars) // 2])
        else:
            out.append(chars[min(len(chars) - 1, int((v - lo) / (hi - lo) * len(chars)))])
    return "".join(out)


def bar(value, lo: float, hi: float, width: int = 20, unicode: bool = True) -> str:
    """``[####------]`` for value in [lo, hi]; a range around 0 is drawn from a centre mark."""
    if value is None or not math.isfinite(value) or hi <= lo:
        return "[" + " " * width + "]"
    full, empty = ("█", "·") if unicode else ("#", "-")
    pos = lambda x: int(round((min(max(x, lo), hi) - lo) / (hi - lo) * width))  # noqa: E731
    cells = [empty] * width
    if lo < 0 < hi:
        a, b = sorted((pos(0.0), pos(value)))
        for i in range(a, b):
            cells[i] = full
        c = min(width - 1, pos(0.0))
        cells[c] = "|" if cells[c] == empty else cells[c]
    else:
        for i in range(pos(value)):
            cells[i] = full
    return "[" + "".join(cells) + "]"


def _fmt(v, spec: str, scale: float = 1.0, none: str = "-") -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return none
    return format(v * scale, spec)


class Style:
    def __init__(self, color: bool, unicode: bool):
        self.color, self.unicode = color, unicode

    def paint(self, text: str, code: str) -> str:
        return f"\x1b[{code}m{text}\x1b[0m" if self.color else text

    def state(self, state: str) -> str:
        return self.paint(state.upper(), {"live": "32;1", "stale": "33;1", "absent": "2"}[state])


def render_vehicle(v: VehicleView, now: float, stale_after: float, style: Style) -> list[str]:
    u = style.unicode
    lines = []
    head = [style.paint(v.vehicle, "1")]
    for src in SOURCES:
        state = v.source_state(src, now, stale_after)
        if state == "absent":
            continue
        age = now - v.last_rx[src]
        part = f"{src} {style.state(state)}"
        if state == "stale":
            part += f" (silent {age:.1f} s)"
        part += f" run {v.runs.get(src, '?')}"
        if v.restarts.get(src):
            part += f" restarts {v.restarts[src]}"
        head.append(part)
    st = v.latest("state") or {}
    head.append(f"t {_fmt(st.get('t'), '.3f')} s")
    lines.append("  ".join(head))
    status = v.latest("status")
    if status is not None:
        armed = {True: "yes", False: "no"}.get(status.get("armed"), "-")
        extra = [f"{k} {status[k]}" for k in status if k not in _STATUS_KNOWN]
        lines.append(f"  link {status.get('link') or '-'}   session {status.get('session') or '-'}   "
                     f"mode {status.get('mode') or '-'}   armed {armed}" + ("   " + "   ".join(extra) if extra else ""))
    lines.append(style.paint("  topic        rate/s     age s      recv    lost", "2"))
    for name in TOPIC_ORDER:
        tv = v.topics.get(name)
        if tv is None:
            continue
        age = now - tv.last_rx
        age_txt = f"{age:9.3f}"
        if age > stale_after and name not in ("events", "status"):
            age_txt = style.paint(age_txt, "33")
        lines.append(f"  {name:10s} {_fmt(tv.rate(now), '8.1f'):>8s} {age_txt} {tv.count:9d} {tv.lost:7d}")
    tm = v.latest("timing")
    if tm is not None:
        lines.append(f"  loop  period {_fmt(tm['period'], '.2f', 1e3)} ms (max {_fmt(tm['period_max'], '.2f', 1e3)})"
                     f"   latency {_fmt(tm['latency'], '.3f', 1e3)} ms (max {_fmt(tm['latency_max'], '.3f', 1e3)})"
                     f"   overruns {tm['overruns'] if tm['overruns'] is not None else '-'}"
                     f"   telemetry dropped {tm['dropped']}")
    ctl = v.latest("control") or {}
    tr = v.latest("truth") or {}
    hist = v.history

    def row(label, value, unit, spec, scale=1.0, truth_key=None, extra=""):
        txt = f"  {label:6s} {_fmt(value, spec, scale):>11s} {unit:5s}"
        if truth_key and tr.get(truth_key) is not None:
            txt += f" truth {_fmt(tr[truth_key], spec, scale)}"
        txt += extra
        spark = sparkline(hist.get(label, ()), u)
        return txt + ("  " + spark if spark else "")

    if ctl:
        lines.append(row("e_F", ctl.get("e_F"), "mm", "+.3f", 1e3))
        lines.append(row("e_z", ctl.get("e_z"), "mm", "+.3f", 1e3))
    if st or tr:
        lines.append(row("alpha", st.get("alpha", tr.get("alpha")), "rad", "+.4f",
                         truth_key="alpha" if st else None))
        lines.append(row("theta", st.get("theta", tr.get("theta")), "rad", "+.4f",
                         truth_key="theta" if st else None))
    if ctl:
        u1s = [x for x in hist.get("u1", ()) if x is not None] + [ctl.get("u1") or 0.0]
        taus = [abs(x) for x in hist.get("tau", ()) if x is not None] + [abs(ctl.get("tau") or 0.0)]
        u1_hi = max(1e-9, 1.25 * max(u1s))
        tau_hi = max(1e-9, 1.25 * max(taus))
        sat_u1 = style.paint(" SAT", "31;1") if ctl.get("sat_u1") else ""
        sat_tau = style.paint(" SAT", "31;1") if ctl.get("sat_tau") else ""
        lines.append(row("u1", ctl.get("u1"), "N", ".3f",
                         extra=" " + bar(ctl.get("u1"), 0.0, u1_hi, 16, u) + f" 0..{u1_hi:.3g}" + sat_u1))
        lines.append(row("tau", ctl.get("tau"), "N m", "+.4f",
                         extra=" " + bar(ctl.get("tau"), -tau_hi, tau_hi, 16, u) + f" {'±' if u else '+/-'}{tau_hi:.3g}" + sat_tau))
    if st and tr:
        dx = None if st.get("x") is None or tr.get("x") is None else st["x"] - tr["x"]
        dz = None if st.get("z") is None or tr.get("z") is None else st["z"] - tr["z"]
        lines.append(f"  estimate - truth   x {_fmt(dx, '+.2f', 1e3)} mm   z {_fmt(dz, '+.2f', 1e3)} mm")
    for ev in v.events:
        when = datetime.fromtimestamp(ev["wall"]).strftime("%H:%M:%S")
        sev = ev["severity"]
        code = {"warning": "33", "error": "31", "critical": "31;1"}.get(sev)
        lines.append(f"  {when} {style.paint(f'[{sev}]', code) if code else f'[{sev}]'} {ev['source']}: {ev['text']}")
    return lines


_STATUS_KNOWN = {"v", "vehicle", "topic", "source", "run", "seq", "t", "wall", "link", "session", "mode", "armed"}


def render(board: Board, now: float, where: str, connected: bool, style: Style, width: int = 120) -> str:
    """The dashboard as text (`now` on the monotonic clock)."""
    with board.lock:
        conn = style.paint("connected", "32") if connected else style.paint("not connected", "33;1")
        head = (f"slungload monitor  {where} {conn}  {datetime.now().strftime('%H:%M:%S')}  "
                f"vehicles {len(board.vehicles)}  samples {board.samples}  malformed {board.malformed}")
        lines = [style.paint(head, "1"), ("─" if style.unicode else "-") * min(width, 100)]
        if board.last_malformed:
            lines.append(f"last malformed: {board.last_malformed}")
        if not board.vehicles:
            lines.append(f"waiting for telemetry on {KEY_PREFIX}/{board.vehicle}/* ...")
        for name in sorted(board.vehicles):
            lines.extend(render_vehicle(board.vehicles[name], now, board.stale_after, style))
            lines.append("")
    # Cut to the terminal width (escape codes count nothing on screen, so only plain lines are cut exactly).
    return "\n".join(line if style.color or len(line) <= width else line[:width] for line in lines)


# ------------------------------------------------------------------------------------------------------- the command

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
        from slungload.io.config import read_document

        cfg = config_from_document(read_document(args.config))
        connect, mode, allow = cfg.connect, cfg.mode, allow or cfg.allow_non_loopback
    if args.connect:
        connect = tuple(check_endpoint(ep, "--connect", allow) for ep in args.connect)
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
        self.pending.append(json.dumps({**sample, "rx": time.time()}, separators=(",", ":")))

    def take(self) -> list[str]:
        q = self.pending
        return [q.popleft() for _ in range(len(q))]


def run(args) -> int:
    connect, mode, allow = _settings(args)
    where = f"{', '.join(connect)} ({mode})"
    board = Board(args.vehicle, args.stale)
    lines = _Lines() if (args.jsonl or args.record) else None
    record = None
    if args.record:
        try:
            record = open(args.record, "w")
        except OSError as exc:
            raise CompanionError(f"cannot record to {args.record}: {exc.strerror}") from None
        record.write(json.dumps({"recording": RECORDING, "v": 1, "key_expr": f"{KEY_PREFIX}/{args.vehicle}/*",
                                 "connect": list(connect), "started": time.time()}) + "\n")
    out = sys.stdout
    tty = out.isatty()
    style = Style(color=tty, unicode=(out.encoding or "").lower().replace("-", "") in ("utf8", "utf16"))
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    print(f"companion monitor: listening on {KEY_PREFIX}/{args.vehicle}/* via {where}", file=sys.stderr, flush=True)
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
