"""What a telemetry receiver knows: `Board`, the model a monitor draws and a recorder counts.

`Board.ingest` checks every payload against the schema (`slungload.io.telemetry.decode`; malformed ones
are skipped and counted), keeps the latest sample per vehicle and topic, per-topic rates, ages and
lost-sample counts (from sequence gaps), and notices restarts (a new run id) and silence (stale).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from slungload.io.telemetry import SOURCES, PayloadError, decode

STALE_AFTER = 1.0  # a source that sent nothing for this long is shown as stale [s]
RATE_WINDOW = 2.0  # rates are counted over this window [s]
HISTORY = 60  # sparkline points, one per redraw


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
