"""Handing telemetry samples to zenoh without making the caller wait: `Decimator` (a topic's rate) and
`Sender` (a session owned by a background thread, fed through a bounded queue).

The caller's hand-off is a few list operations and a deque append, and never waits on the network, a
missing router or a slow subscriber; encoding and publishing happen in the thread.
"""

from __future__ import annotations

import atexit
import logging
import math
import secrets
import threading
import time
from collections import deque

from slungload.io.telemetry.config import DEFAULT_RATES, TelemetryConfig, check_vehicle_id
from slungload.io.telemetry.schema import (
    ENCODING, ENCODING_SCHEMA, EVENT_HISTORY, QUERYABLE_TOPICS, RELIABLE_TOPICS, SCHEMA, SOURCES, encode, key_expr,
)
from slungload.io.telemetry.session import RETRY_S, error_text, zenoh_config

log = logging.getLogger(__name__)

CLOSE_LINGER_S = 0.1  # [s] the last samples are in zenoh's queue when the publishers are undeclared
FOLLOW_S = 0.05  # [s] how often a followed status reading is looked at (a mode change shows within a redraw)
# A status field a caller announced (e.g. the mode it just requested) stands this long against a reading that
# disagrees without changing (the autopilot's heartbeat comes once a second), then the reading wins.
FOLLOW_SETTLE_S = 2.0


class Decimator:
    """Let samples through at about `rate_hz`, judged on the sample time (a rate at or above the step rate passes every step).

    Slots are a fixed schedule (the average rate is exact); a step is due when
    it falls within half a step (or half a period, if shorter) before its
    slot, so a loop at the topic's rate with jitter up to a sixth of its
    period publishes every step, and a faster loop is cut to the rate.
    """

    __slots__ = ("period", "next_due", "last_t")

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.next_due = -math.inf
        self.last_t = -math.inf

    def due(self, t: float) -> bool:
        if self.period == math.inf:
            return False
        if t < self.last_t:  # the clock went back (a new run): start over
            self.next_due = -math.inf
        step = t - self.last_t
        self.last_t = t
        if t < self.next_due - 0.5 * min(self.period, step):
            return False
        # Keep the schedule (average rate exact) unless we fell a whole period behind it.
        self.next_due = self.next_due + self.period if t - self.next_due < self.period else t + self.period
        return True


class Sender:
    """A zenoh session for one publishing program, owned by a background thread and fed by a bounded queue.

    `submit_step` appends ``(t, wall, ((topic, raw), ...))`` to the queue (when
    the queue is full the step is dropped and counted); it makes no system
    call unless ``flush_interval`` is 0, when it also wakes the thread.  The
    thread looks at the queue every ``flush_interval`` s, turns each `raw`
    into the topic's fields with ``bodies[topic]``, encodes and ``put()``s.
    Opening the session, a missing router (reported once, retried every
    `RETRY_S`) and slow subscribers (zenoh's congestion control drops) are all
    the thread's business.  The latest status is repeated at the status rate,
    and the session answers queries on the status and events keys with the
    latest status and the last `EVENT_HISTORY` events (events that could not
    be published while zenoh was unreachable among them), so that a monitor
    that joins late, or whose routes to a new publisher are not set up yet,
    still gets them.  `follow_status` makes status fields follow a reading
    (the companion's: the autopilot's heartbeat).
    """

    def __init__(self, config: TelemetryConfig, vehicle_id: str | None, source: str, bodies: dict):
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}")
        self.config = config
        self.vehicle_id = check_vehicle_id(vehicle_id if vehicle_id is not None else config.vehicle_id, "vehicle_id")
        self.source = source
        self.run = secrets.token_hex(4)
        self.dropped = 0  # samples not published: queue full, or zenoh unreachable
        self.published = 0
        self.connected = False
        self.error: str | None = None  # the last connection or publishing error, for `stats()`
        self._bodies = {"status": dict, "events": dict, **bodies}
        self._seq = dict.fromkeys(self._bodies, 0)
        self._queue: deque = deque()
        self._cap = config.queue
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._bad_sample_reported = False
        # None: the caller wakes the thread at every step; else the thread looks every `_poll` s by itself.
        self._poll = config.flush_interval or None
        self._status: dict | None = None
        self._status_t = None
        # What queries are answered with (encoded payloads); the lock is shared with zenoh's query thread.
        self._recent_events: deque = deque(maxlen=EVENT_HISTORY)
        self._status_payload: bytes | None = None
        self._answers_lock = threading.Lock()
        self._follow = None  # (read, last reading, since when the status disagrees with it)
        rate = config.rates.get("status", DEFAULT_RATES["status"])
        self._status_period = 1.0 / rate if rate > 0 else None
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{source}-{self.vehicle_id}", daemon=True)
        self._thread.start()
        atexit.register(self.close, 1.0)  # a program that forgets close() still sends its last samples

    # --- the caller's side (any thread): cheap, never blocks
    def submit(self, topic: str, t, wall: float, raw) -> None:
        if topic in RELIABLE_TOPICS and not self._closed:
            # Rare and wanted: never dropped for a full queue (the cap bounds the streams, not these).
            self._queue.append((t, wall, ((topic, raw),)))
            self._wake.set()
            return
        self.submit_step(t, wall, ((topic, raw),))

    def submit_step(self, t, wall: float, samples) -> None:
        """Hand over the samples of one step, ``((topic, raw), ...)`` all at time `t`: one queue entry."""
        if self._closed:
            return
        q = self._queue
        if len(q) >= self._cap:
            self.dropped += len(samples)
            return
        q.append((t, wall, samples))
        # The thread drains until the queue is empty before it waits again, so only the entry that finds the
        # queue empty needs to wake it (a wake-up costs the caller a futex call, the rest is a deque append).
        if len(q) == 1 and (self._poll is None or samples[0][0] in RELIABLE_TOPICS):
            self._wake.set()

    def follow_status(self, read) -> None:
        """Make status fields follow `read()` (a dict of status fields; None values are ignored).

        The sender thread calls `read` every `FOLLOW_S` s and publishes at once
        what changed since its previous reading; a field that disagrees with
        the reading without the reading changing (a value a caller announced
        ahead of it) is corrected after `FOLLOW_SETTLE_S`.  `read` must be safe
        to call from another thread.
        """
        self._follow = [read, None, None]

    def stats(self) -> dict:
        return {"vehicle": self.vehicle_id, "source": self.source, "run": self.run, "connected": self.connected,
                "published": self.published, "dropped": self.dropped, "queued": len(self._queue),
                "error": self.error}

    def close(self, timeout: float = 2.0) -> None:
        """Publish what is queued (within `timeout`), close the session and stop the thread; idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("telemetry (%s %s): the sender did not stop within %.1f s; abandoning it",
                        self.source, self.vehicle_id, timeout)

    # --- the thread
    def _open_session(self):
        import zenoh

        cfg = self.config
        return zenoh.open(zenoh_config(cfg.mode, cfg.listen, cfg.connect, cfg.allow_non_loopback))

    def _where(self) -> str:
        eps = list(self.config.connect) + [f"listen {e}" for e in self.config.listen]
        return f"{', '.join(eps)} ({self.config.mode})"

    def _merge_status(self, t, raw) -> dict:
        self._status = {**(self._status or {f.name: None for f in SCHEMA["status"]}), **raw}
        self._status_t = t
        return self._status

    def _discard_queue(self) -> None:
        """While zenoh is unreachable: streams are dropped; the status is kept for the heartbeat and the events
        for queries (a monitor gets them once the session is up)."""
        q = self._queue
        while q:
            t, wall, samples = q.popleft()
            for topic, raw in samples:
                if topic == "status":
                    self._merge_status(t, raw)
                else:
                    if topic == "events":
                        self._encode(topic, t, wall, raw)
                    self.dropped += 1

    def _connect(self):
        import zenoh

        reported = False
        while not self._stop.is_set():
            try:
                session = self._open_session()
            except zenoh.ZError as exc:
                self.error = error_text(exc)
                if not reported:
                    log.warning("telemetry (%s %s): cannot reach zenoh at %s: %s; retrying every %g s, samples are "
                                "dropped meanwhile", self.source, self.vehicle_id, self._where(), self.error, RETRY_S)
                    reported = True
                self._discard_queue()
                self._stop.wait(RETRY_S)
                continue
            self.error = None
            if reported:
                log.warning("telemetry (%s %s): connected to zenoh at %s", self.source, self.vehicle_id, self._where())
            elif self.config.mode == "peer" and not (session.info.routers_zid() or session.info.peers_zid()):
                # A peer opens without anyone to talk to and keeps trying to connect: say so once.
                log.warning("telemetry (%s %s): no zenoh router or peer at %s yet; publishing anyway, it will connect "
                            "when one appears", self.source, self.vehicle_id, self._where())
            return session
        return None

    def _run(self) -> None:
        import zenoh

        try:
            session = self._connect()
            if session is None:
                return
            try:
                self.connected = True
                self._encoding = encoding = zenoh.Encoding(ENCODING).with_schema(ENCODING_SCHEMA)
                # Declared before the first put: a monitor that hears a sample can query what came before it.
                queryables = [session.declare_queryable(key_expr(self.vehicle_id, topic),
                                                        lambda query, topic=topic: self._answer(query, topic))
                              for topic in QUERYABLE_TOPICS]
                # Streams may drop under congestion; the rare status and events must arrive.
                pubs = {topic: session.declare_publisher(
                    key_expr(self.vehicle_id, topic), encoding=encoding,
                    congestion_control=zenoh.CongestionControl.BLOCK if topic in RELIABLE_TOPICS
                    else zenoh.CongestionControl.DROP)
                    for topic in self._bodies}
                self._serve(pubs)
                for pub in pubs.values():
                    pub.undeclare()
                time.sleep(CLOSE_LINGER_S)
                for qa in queryables:
                    qa.undeclare()
            finally:
                self.connected = False
                session.close()
        except Exception as exc:  # telemetry must never take the program down: report, stop publishing
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("telemetry (%s %s): stopped publishing: %s", self.source, self.vehicle_id, self.error)
            self._closed = True

    def _answer(self, query, topic: str) -> None:
        """A query that reached the `topic` key (zenoh's thread): the latest status, or the recent events."""
        with self._answers_lock:
            payloads = {"status": [self._status_payload] if self._status_payload else [],
                        "events": list(self._recent_events)}.get(topic, [])
        key = key_expr(self.vehicle_id, topic)
        for payload in payloads:
            query.reply(key, payload, encoding=self._encoding)

    def _serve(self, pubs) -> None:
        # A status set while zenoh was unreachable is published at once on connecting.
        next_beat = time.monotonic() if self._status is not None else time.monotonic() + (self._status_period or math.inf)
        next_follow = time.monotonic()
        while True:
            timeout = min(self._poll or 1.0, max(0.0, next_beat - time.monotonic()))
            self._wake.wait(min(timeout, FOLLOW_S) if self._follow else timeout)
            self._wake.clear()
            stopping = self._stop.is_set()
            self._drain(pubs)
            now = time.monotonic()
            if self._follow and not stopping and now >= next_follow:
                self._follow_status(pubs)
                next_follow = now + FOLLOW_S
            if self._status is not None and now >= next_beat:
                self._publish(pubs, "status", self._status_t, time.time(), self._status)
            if now >= next_beat:
                next_beat = now + (self._status_period or math.inf)
            if stopping:
                return

    def _follow_status(self, pubs) -> None:
        """Publish the status fields the followed reading changed; a field that only disagrees with it (announced
        ahead of the reading) after FOLLOW_SETTLE_S."""
        follow = self._follow  # [read, the previous reading, since when the status disagrees without a change]
        try:
            reading = {k: v for k, v in follow[0]().items() if v is not None}
        except Exception as exc:  # a reader that fails is a bug to report, not a reason to stop publishing
            log.error("telemetry (%s %s): stopped following the status: %s: %s", self.source, self.vehicle_id,
                      type(exc).__name__, exc)
            self._follow = None
            return
        previous, follow[1] = follow[1], reading
        status = self._status or {}
        differ = {k: v for k, v in reading.items() if status.get(k) != v}
        fields = {k: v for k, v in differ.items() if previous is None or previous.get(k) != v}
        if not differ:
            follow[2] = None
            return
        if not fields:
            now = time.monotonic()
            if follow[2] is None:
                follow[2] = now
            if now - follow[2] < FOLLOW_SETTLE_S:
                return
            fields = differ
        follow[2] = None
        self._publish(pubs, "status", self._status_t, time.time(), self._merge_status(self._status_t, fields))

    def _drain(self, pubs) -> None:
        q = self._queue
        while q:
            t, wall, samples = q.popleft()
            for topic, raw in samples:
                if topic == "status":
                    raw = self._merge_status(t, raw)
                try:
                    payload = self._encode(topic, t, wall, raw)
                except (TypeError, ValueError, AttributeError, IndexError) as exc:
                    # A sample the caller got wrong (e.g. a state of the wrong length) is skipped, not fatal.
                    self.dropped += 1
                    if not self._bad_sample_reported:
                        self._bad_sample_reported = True
                        log.error("telemetry (%s %s): skipped a %s sample that cannot be encoded: %s (reported once)",
                                  self.source, self.vehicle_id, topic, exc)
                    continue
                self._put(pubs, topic, payload)
                # Give the GIL back between samples so a caller waiting for it (the control loop) waits at most
                # one sample's encoding, not a whole backlog's.
                time.sleep(0)

    def _encode(self, topic: str, t, wall: float, raw) -> bytes:
        """The payload of one sample, numbered; the status and events are kept for queries."""
        payload = encode(self.vehicle_id, topic, self.source, self.run, self._seq[topic], t, wall,
                         self._bodies[topic](raw))
        self._seq[topic] += 1
        if topic == "events":
            with self._answers_lock:
                self._recent_events.append(payload)
        elif topic == "status":
            with self._answers_lock:
                self._status_payload = payload
        return payload

    def _publish(self, pubs, topic: str, t, wall: float, body: dict) -> None:
        self._put(pubs, topic, self._encode(topic, t, wall, body))

    def _put(self, pubs, topic: str, payload: bytes) -> None:
        pubs[topic].put(payload)
        self.published += 1
