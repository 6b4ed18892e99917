"""`Listener`: a zenoh session that feeds a `companion.ground.board.Board`, keeps trying to connect while no
router answers, and asks the publishers for what it missed (their latest status and recent events)."""

from __future__ import annotations

import logging
import threading

from companion.ground.board import Board
from slungload.io.telemetry import DEFAULT_ENDPOINT, RETRY_S, error_text, key_expr, zenoh_config

log = logging.getLogger(__name__)

QUERY_TIMEOUT_S = 5.0  # a publisher answers from memory; this only bounds a query nobody finishes


class Listener:
    """A zenoh session subscribed to ``slungload/<vehicle>/*`` that feeds a `Board`.

    The session is opened in a background thread, retried every
    `slungload.io.telemetry.RETRY_S` while no router answers, so a monitor can
    start before the router and the companion.  Each time it connects (at
    start and after a router came back), and when it first hears a publisher
    run, it queries ``slungload/<vehicle>/*``: every publisher answers with its
    latest status and recent events (docs/telemetry.md, "Late joiners"), which
    the board takes like samples, each once.  `on_sample(sample)` is called
    (from zenoh's threads) for every accepted sample.
    """

    def __init__(self, board: Board, connect=(DEFAULT_ENDPOINT,), mode: str = "client", vehicle: str = "*",
                 allow_non_loopback: bool = False, on_sample=None):
        self.board = board
        self.connect = tuple(connect)
        self.mode = mode
        self.vehicle = vehicle
        self.key_expr = key_expr(vehicle, "*")
        self.on_sample = on_sample
        self.connected = False
        self.ever_connected = False
        self.error: str | None = None
        self.queries = 0  # queries sent
        self.answered = 0  # queries finished (every publisher answered, or the timeout)
        self._config = zenoh_config(mode, (), self.connect, allow_non_loopback)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._subscribed = threading.Event()
        self._callback_failed = False
        self._heard: set[tuple[str, str, str]] = set()  # (vehicle, source, run) already asked about
        self._ask: set[str] = set()  # vehicles to query, for the thread
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="telemetry-listener", daemon=True)
        self._thread.start()

    def wait_subscribed(self, timeout: float) -> bool:
        return self._subscribed.wait(timeout)

    def _take(self, key: str, payload: bytes, live: bool) -> None:
        try:
            d = self.board.ingest(key, payload)
            if d is None:
                return
            run = (d["vehicle"], d["source"], d["run"])
            if run not in self._heard:
                with self._lock:
                    self._heard.add(run)
                    if live:  # a run heard live for the first time: ask it what came before (its opening events)
                        self._ask.add(d["vehicle"])
                        self._wake.set()
            if self.on_sample is not None:
                self.on_sample(d)
        except Exception:  # a bug here must not silence the monitor: say so once, keep receiving
            if not self._callback_failed:
                self._callback_failed = True
                log.exception("monitor: failed to handle a sample")

    def _on_sample(self, sample) -> None:
        self._take(str(sample.key_expr), sample.payload.to_bytes(), live=True)

    def _on_reply(self, reply) -> None:
        ok = reply.ok
        if ok is not None:
            self._take(str(ok.key_expr), ok.payload.to_bytes(), live=False)

    def _on_answered(self) -> None:
        with self._lock:  # queries may finish in several of zenoh's threads at once
            self.answered += 1

    def _query(self, session, vehicle: str) -> None:
        import zenoh

        self.queries += 1
        session.get(key_expr(vehicle, "*"), zenoh.handlers.Callback(self._on_reply, self._on_answered),
                    target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=QUERY_TIMEOUT_S)

    def _run(self) -> None:
        import zenoh

        while not self._stop.is_set():
            try:
                session = zenoh.open(self._config)
            except zenoh.ZError as exc:
                self.error = error_text(exc)
                self._stop.wait(RETRY_S)
                continue
            try:
                sub = session.declare_subscriber(self.key_expr, self._on_sample)
                self.error = None
                self._subscribed.set()
                while not self._stop.is_set():
                    info = session.info
                    was, self.connected = self.connected, bool(info.routers_zid() or info.peers_zid())
                    self.ever_connected |= self.connected
                    with self._lock:
                        ask, self._ask = self._ask, set()
                        self._wake.clear()
                    if self.connected and not was:  # (re)connected: whatever publishes now, ask them all
                        ask = {self.vehicle}
                    if self.connected:
                        for vehicle in sorted(ask):
                            self._query(session, vehicle)
                    self._wake.wait(0.5)
                sub.undeclare()
            finally:
                self.connected = False
                session.close()
            return

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
