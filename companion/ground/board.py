"""What a telemetry receiver knows: `Board`, the model a monitor draws and a recorder counts.

`Board.ingest` checks every payload against the schema (`slungload.io.telemetry.decode`; malformed ones
are skipped and counted) and files it under its vehicle and its publisher's run: one `Stream` per
(source, run), so two programs publishing under one vehicle id are never mixed.  Per source one run is
shown (`VehicleView.current`): a new run that starts after the shown one went silent (stale) is a
restart; runs of one source that publish at the same time are a conflict (`VehicleView.conflicts`), shown
as such, not as restarts.  Within a stream the newest sample (by sequence number) of a topic wins, so a
query's answer that crosses a live sample never brings an older status back; events are kept once each
(by run and sequence number) with who said them, and an autopilot message that the companion relays is
folded into the SITL's own copy of it.  Rates, ages and lost-sample counts (sequence gaps) are per stream.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque

from slungload.io.telemetry import SOURCES, PayloadError, decode

STALE_AFTER = 1.0  # a source that sent nothing for this long is shown as stale [s]
RATE_WINDOW = 2.0  # rates are counted over this window [s]
HISTORY = 60  # sparkline points, one per redraw
EVENTS_KEPT = 64  # events a vehicle keeps (the dashboard shows the last few)
FOLD_S = 2.0  # [s] apart (wall clock) at most: a relayed autopilot message and the SITL's own copy of it
SEEN_EVENTS = 256  # event sequence numbers remembered per stream (a query answers with the last 32)


class TopicView:
    """What a monitor knows of one topic of one stream."""

    __slots__ = ("count", "lo", "hi", "first_rx", "last_rx", "rx", "last")

    def __init__(self):
        self.count = 0  # distinct samples accepted
        self.lo = self.hi = None  # the lowest and highest sequence number accepted
        self.first_rx = math.nan
        self.last_rx = math.nan  # monotonic receive time
        self.rx: deque = deque()  # receive times within RATE_WINDOW
        self.last: dict | None = None  # the sample with the highest sequence number

    @property
    def lost(self) -> int:
        """Samples missing between the first and the last one heard (a gap that a late sample fills is not lost)."""
        return self.hi - self.lo + 1 - self.count if self.count else 0

    def add(self, d: dict, now: float) -> None:
        seq = d["seq"]
        self.count += 1
        if self.count == 1:
            self.first_rx = now
            self.lo = self.hi = seq
            self.last = d
        else:
            self.lo = min(self.lo, seq)
            if seq > self.hi:
                self.hi, self.last = seq, d
        self.last_rx = now
        self.rx.append(now)

    def rate(self, now: float) -> float:
        while self.rx and self.rx[0] < now - RATE_WINDOW:
            self.rx.popleft()
        span = min(RATE_WINDOW, now - self.first_rx)
        return len(self.rx) / span if span > 0.2 else math.nan


class Stream:
    """One run of one publishing program on one vehicle: its topics, and when it was first and last heard."""

    __slots__ = ("source", "run", "topics", "first_rx", "last_rx", "seen_events")

    def __init__(self, source: str, run: str, now: float):
        self.source, self.run = source, run
        self.topics: dict[str, TopicView] = {}
        self.first_rx = self.last_rx = now
        self.seen_events: set[int] = set()

    def latest(self, topic: str) -> dict | None:
        v = self.topics.get(topic)
        return v.last if v else None

    def live(self, now: float, stale_after: float) -> bool:
        return now - self.last_rx <= stale_after

    def accept(self, d: dict) -> bool:
        """Whether `d` is news: events once each; on the other topics only a sample newer than the newest."""
        tv = self.topics.get(d["topic"])
        seq = d["seq"]
        if d["topic"] == "events":
            if seq in self.seen_events or (tv is not None and seq < tv.hi - SEEN_EVENTS):
                return False
            self.seen_events.add(seq)
            if len(self.seen_events) > 2 * SEEN_EVENTS:
                self.seen_events = {s for s in self.seen_events if s >= tv.hi - SEEN_EVENTS}
            return True
        return tv is None or seq > tv.hi


class EventView:
    """One event as shown: the sample, and the relays of the same message folded into it (``(source, run)``)."""

    __slots__ = ("sample", "via")

    def __init__(self, sample: dict):
        self.sample = sample
        self.via: list[tuple[str, str]] = []

    @property
    def origin(self) -> str:
        return self.sample["origin"] or self.sample["source"]


class VehicleView:
    """What a monitor knows of one vehicle: its publishers' streams, the run shown per source, restarts, events."""

    def __init__(self, vehicle: str):
        self.vehicle = vehicle
        self.streams: dict[tuple[str, str], Stream] = {}  # (source, run) -> stream
        self.current: dict[str, str] = {}  # source -> the run shown
        self.restarts: dict[str, int] = dict.fromkeys(SOURCES, 0)
        self.events: list[EventView] = []  # by wall time, at most EVENTS_KEPT
        self.history: dict[str, deque] = {}

    def stream(self, source: str) -> Stream | None:
        """The shown run of `source`."""
        run = self.current.get(source)
        return None if run is None else self.streams[(source, run)]

    def latest(self, topic: str) -> dict | None:
        """The newest sample of `topic` among the shown runs."""
        found = [s.latest(topic) for s in map(self.stream, SOURCES) if s is not None]
        found = [d for d in found if d is not None]
        return max(found, key=lambda d: d["wall"]) if found else None

    def source_state(self, source: str, now: float, stale_after: float) -> str:
        s = self.stream(source)
        if s is None:
            return "absent"
        return "live" if s.live(now, stale_after) else "stale"

    def conflicts(self, now: float, stale_after: float) -> dict[str, list[Stream]]:
        """Per source, its live runs that published at the same time as another (the shown one first); a source
        with one live run, or whose runs followed each other (a restart), is not in it."""
        out = {}
        for src in SOURCES:
            live = sorted((s for s in self.streams.values() if s.source == src and s.live(now, stale_after)),
                          key=lambda s: s.first_rx)
            involved = {r for i, b in enumerate(live) for a in live[:i] if a.last_rx > b.first_rx
                        for r in (a.run, b.run)}
            if involved:
                shown = self.current.get(src)
                out[src] = sorted((s for s in live if s.run in involved), key=lambda s: (s.run != shown, s.first_rx))
        return out

    def _follow(self, src: str, run: str, now: float, stale_after: float) -> None:
        """Which run of `src` is shown, now that `run` was heard: it takes over when the shown one went silent."""
        shown = self.current.get(src)
        if shown == run:
            return
        if shown is not None:
            cur = self.streams[(src, shown)]
            if cur.live(now, stale_after):
                return  # a second live run: kept apart, a conflict if it goes on publishing
            if self.streams[(src, run)].first_rx >= cur.last_rx:
                self.restarts[src] += 1  # it began after the shown run fell silent
        self.current[src] = run
        self._forget(src, now, stale_after)

    def _forget(self, src: str, now: float, stale_after: float) -> None:
        """Drop the silent runs of `src` that are not shown (what a long monitor keeps stays bounded)."""
        shown = self.current.get(src)
        for key in [k for k, s in self.streams.items()
                    if k[0] == src and k[1] != shown and not s.live(now, stale_after)]:
            del self.streams[key]

    def _add_event(self, d: dict) -> None:
        ev = EventView(d)
        if ev.origin == "autopilot":  # relayed by the companion: the SITL may have said it too
            twin = self._twin(d, lambda e: e.origin == "sitl" and (d["source"], d["run"]) not in e.via)
            if twin is not None:
                twin.via.append((d["source"], d["run"]))
                return
        elif ev.origin == "sitl":
            twin = self._twin(d, lambda e: e.origin == "autopilot" and not e.via)
            if twin is not None:
                self.events.remove(twin)
                ev.via.append((twin.sample["source"], twin.sample["run"]))
        bisect.insort(self.events, ev, key=lambda e: e.sample["wall"])
        del self.events[:-EVENTS_KEPT]

    def _twin(self, d: dict, pred) -> EventView | None:
        near = [e for e in self.events if e.sample["text"] == d["text"] and abs(e.sample["wall"] - d["wall"]) <= FOLD_S
                and pred(e)]
        return min(near, key=lambda e: abs(e.sample["wall"] - d["wall"])) if near else None


class Board:
    """The receiving side's model of every vehicle heard from; thread-safe (zenoh calls `ingest` from its threads)."""

    def __init__(self, vehicle: str = "*", stale_after: float = STALE_AFTER):
        self.vehicle = vehicle
        self.stale_after = stale_after
        self.vehicles: dict[str, VehicleView] = {}
        self.samples = 0  # accepted
        self.malformed = 0
        self.last_malformed: str | None = None
        self.lock = threading.Lock()

    def ingest(self, key: str, payload: bytes, now: float | None = None) -> dict | None:
        """Check and record one sample; return it, or None if it was malformed (counted) or is not news (a
        repeat, or older than what its stream already showed: a query's answer crossing live samples)."""
        now = time.monotonic() if now is None else now
        try:
            d = decode(key, payload)
        except PayloadError as exc:
            with self.lock:
                self.malformed += 1
                self.last_malformed = f"{key}: {exc}"
            return None
        with self.lock:
            v = self.vehicles.get(d["vehicle"])
            if v is None:
                v = self.vehicles[d["vehicle"]] = VehicleView(d["vehicle"])
            src, run, topic = d["source"], d["run"], d["topic"]
            st = v.streams.get((src, run))
            if st is None:
                v._forget(src, now, self.stale_after)
                st = v.streams[(src, run)] = Stream(src, run, now)
            st.last_rx = now  # even a repeat: only a live publisher answers a query
            v._follow(src, run, now, self.stale_after)
            if not st.accept(d):
                return None
            tv = st.topics.get(topic)
            if tv is None:
                tv = st.topics[topic] = TopicView()
            tv.add(d, now)
            if topic == "events":
                v._add_event(d)
            self.samples += 1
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
    east = st.get("east") or (None,) * 8
    return {"e_F": ctl.get("e_F"), "e_z": ctl.get("e_z"), "alpha": st.get("alpha", tr.get("alpha")),
            "theta": st.get("theta", tr.get("theta")), "u1": ctl.get("u1"), "tau": ctl.get("tau"),
            # a 3D flight's (None in a planar one: no sparkline)
            "yaw": st.get("yaw"), "e_Fe": ctl.get("e_Fe"), "e_h": ctl.get("e_h"), "alpha_n": st.get("alpha_n"),
            "alpha_e": st.get("alpha_e"), "theta_e": east[4]}
