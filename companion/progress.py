"""The progress of a flight or an offline simulation, on stderr, for `companion run`, `demo` and `simulate`.

On a terminal one status line redrawn in place (``\\r``, at most every `tty_every_s`): time flown of the
total, the autopilot's mode, e_F and e_z, the loop rate and the real-time factor (both over the time since
the previous line).  Anything else written to stderr meanwhile (the flight's events) erases the line first
and the next update draws it again below.  When stderr is not a terminal (a log file, a test), plain lines:
one every `plain_every_s` of wall time or every `plain_fraction` of the total, whichever comes first.

`Progress` is cheap to call on every pump of the flight loop: `due` is one clock read and two comparisons,
and a caller reads what it shows only when a line is due (`FlightProgress`).
"""

from __future__ import annotations

import math
import sys
import time

STYLES = ("auto", "tty", "plain", "off")
ERASE = "\r\x1b[K"  # carriage return, then erase to the end of the line


def add_argument(parser) -> None:
    """``--progress auto|tty|plain|off`` (and ``--quiet`` for ``off``) on a command."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--progress", choices=STYLES, default="auto",
                   help="progress on stderr: a live line on a terminal (tty), periodic lines (plain), none (off); "
                        "auto: tty when stderr is a terminal, else plain")
    g.add_argument("--quiet", dest="progress", action="store_const", const="off", help="no progress (--progress off)")


def resolve_style(style: str, stream) -> str:
    if style not in STYLES:
        raise ValueError(f"progress style {style!r} is not one of {', '.join(STYLES)}")
    if style != "auto":
        return style
    isatty = getattr(stream, "isatty", None)
    return "tty" if isatty is not None and isatty() else "plain"


def flight_warnings(summary: dict) -> list[str]:
    """The warnings the flight watchdog gave during a flight (summary.json's ``watchdog``), to repeat at its end:
    missed periods beyond ``watchdog.missed_warn_fraction``, a degraded window, ...; the live ones scroll away."""
    return list((summary.get("watchdog") or {}).get("warnings") or ())


class _ErasingStream:
    """Stands in for sys.stderr while a live line is shown: every other write erases the line first."""

    def __init__(self, progress: Progress, stream):
        self._progress = progress
        self._stream = stream

    def write(self, text: str) -> int:
        self._progress.erase()
        return self._stream.write(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


class Progress:
    """A status line of something that runs for `total_s` of its own time (flight or simulated seconds)."""

    def __init__(self, label: str, total_s: float, style: str = "auto", stream=None, clock=time.monotonic,
                 tty_every_s: float = 0.2, plain_every_s: float = 5.0, plain_fraction: float = 0.1):
        self.stream = sys.stderr if stream is None else stream
        self.style = resolve_style(style, self.stream)
        self.label = label
        self.total_s = total_s
        self.clock = clock
        self.every_s = tty_every_s if self.style == "tty" else plain_every_s
        self.mark_s = plain_fraction * total_s if self.style == "plain" and total_s > 0 else math.inf
        self.shown = False  # the live line is on the terminal now
        self.last: dict | None = None  # the latest update's values
        self._start: tuple | None = None  # (wall, t, steps) at the first update
        self._line_at: tuple | None = None  # the same when the previous line was drawn (or the start)
        self._drawn: dict | None = None  # the update the previous line showed
        self._next_mark = self.mark_s
        self._stderr = None
        if self.style == "tty" and self.stream is sys.stderr:
            self._stderr = sys.stderr = _ErasingStream(self, self.stream)

    def due(self, t: float) -> bool:
        """Whether `update(t, ...)` now would draw a line."""
        if self.style == "off":
            return False
        if self._line_at is None or (self.style == "tty" and not self.shown):
            return True
        return self.clock() - self._line_at[0] >= self.every_s or t >= self._next_mark

    def update(self, t: float, *, steps: int | None = None, mode: str | None = None, e_F: float | None = None,
               e_z: float | None = None) -> None:
        """The state at `t` (s of the run's own time); drawn if a line is due.  The first update starts the
        wall clock the rates are measured on (plain style draws nothing for it)."""
        if self.style == "off":
            return
        due = self.due(t)
        self.record(t, steps=steps, mode=mode, e_F=e_F, e_z=e_z)
        if self._start is None:
            self._start = self._line_at = (self.clock(), t, steps)
            if self.style == "plain":
                return
        if due:
            self._draw(self._line_at, final=False)

    def record(self, t: float, *, steps: int | None = None, mode: str | None = None, e_F: float | None = None,
               e_z: float | None = None) -> None:
        """The state at `t`, drawn by the next line (`update` when due, or `close`)."""
        self.last = {"t": t, "steps": steps, "mode": mode, "e_F": e_F, "e_z": e_z}

    def close(self) -> None:
        """The last state as a line of its own, with the rates over the whole run (on a terminal it replaces
        the live line, ended; plain style skips it when the last line showed the same time); stderr restored."""
        if self._stderr is not None and sys.stderr is self._stderr:
            sys.stderr = self.stream
        self._stderr = None
        if self.style != "off" and self.last is not None and self._start is not None and \
                (self.style == "tty" or self._drawn is None or self.last["t"] != self._drawn["t"]):
            self._draw(self._start, final=True)
        self.last = None

    def erase(self) -> None:
        """Take the live line off the terminal (before other output)."""
        if self.shown:
            self.stream.write(ERASE)
            self.shown = False

    def line(self, since: tuple) -> str:
        """The status of the latest update, with the rates since `since` (wall, t, steps)."""
        v = self.last
        parts = [f"{self.label}: t {v['t']:7.2f} / {self.total_s:g} s ({100 * v['t'] / self.total_s:3.0f} %)"
                 if self.total_s > 0 else f"{self.label}: t {v['t']:7.2f} s"]
        if v["mode"]:
            parts.append(str(v["mode"]))
        for name in ("e_F", "e_z"):
            if v[name] is not None and math.isfinite(v[name]):
                parts.append(f"{name} {1e3 * v[name]:+8.3f} mm")
        wall0, t0, steps0 = since
        dt = self.clock() - wall0
        if dt > 0 and v["t"] > t0:  # rates only once something ran since
            if v["steps"] is not None and steps0 is not None:
                parts.append(f"loop {(v['steps'] - steps0) / dt:6.0f} Hz")
            parts.append(f"{(v['t'] - t0) / dt:6.1f}x real time")
        return "  ".join(parts)

    def _draw(self, since: tuple, final: bool) -> None:
        text = self.line(since)
        v = self.last
        self._line_at = (self.clock(), v["t"], v["steps"])
        self._drawn = v
        while self._next_mark <= v["t"]:
            self._next_mark += self.mark_s
        if self.style == "tty":
            self.stream.write("\r" + text + "\x1b[K" + ("\n" if final else ""))
            self.shown = not final
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


class FlightProgress:
    """`RunOptions.progress` for `companion run` and `demo`: called with the `Flight` on every pump of the
    flight loop; reads the loop's time, steps and last errors, and the mode, only when a line is due (and
    once more for the last line, at `close`)."""

    def __init__(self, label: str, style: str = "auto", stream=None, clock=time.monotonic):
        self.label, self.style, self.stream, self.clock = label, style, stream, clock
        self.progress: Progress | None = None
        self._flight = None

    def __call__(self, flight) -> None:
        loop = flight.loop
        if loop is None or loop.t0 is None:
            return
        if self.progress is None:
            self.progress = Progress(self.label, flight.duration, self.style, self.stream, self.clock)
            self._flight = flight
        if self.progress.last is None or self.progress.due(loop.t):
            self.progress.update(loop.t, **self._values(flight))

    @staticmethod
    def _values(flight) -> dict:
        e_F = e_z = None
        if len(flight.log):
            row, columns = flight.log.last(), flight.log.columns
            e_F, e_z = float(row[columns.index("e_F")]), float(row[columns.index("e_z")])
        return {"steps": flight.loop.stats.steps, "mode": flight.session.mode, "e_F": e_F, "e_z": e_z}

    def close(self) -> None:
        """The last line, with the state the flight ended in."""
        if self.progress is not None:
            self.progress.record(self._flight.loop.t, **self._values(self._flight))
            self.progress.close()
