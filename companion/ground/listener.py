"""`Listener`: a zenoh session that feeds a `companion.ground.board.Board`, and keeps trying to connect
while no router answers."""

from __future__ import annotations

import logging
import threading

from companion.ground.board import Board
from slungload.io.telemetry import DEFAULT_ENDPOINT, RETRY_S, error_text, key_expr, zenoh_config

log = logging.getLogger(__name__)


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
        self.key_expr = key_expr(vehicle, "*")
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
                self.error = error_text(exc)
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
