"""Logs that survive a kill: a file written by a background thread from a bounded queue.

    out = DurableWriter("run/log.csv", encode=row_format(28, "%.10g"), header=b"t,x,...\\n")
    out.put(row)          # from the control loop: O(1), never blocks, never raises
    ...
    out.close()           # the rest written, fsync, closed; out.stats() for summary.json

The producer only appends the item (a row tuple, a (usec, frame) pair) to a `collections.deque`, whose
append and popleft are thread-safe; the writer thread wakes every `interval_s` (and as soon as half the queue
is taken), pops what is queued, encodes it and hands it to the kernel with `os.write` in chunks of at most
`WRITE_CHUNK` bytes.  What reached the kernel survives a SIGKILL of the process (it is in the page cache), so
a kill loses at most the last `interval_s` plus one write; `close` calls `fsync`, so a finished log also
survives a power loss.  Formatting happens in the writer thread, in chunks: each `os.write` releases the GIL,
so the control loop never waits long for it.

When the queue holds `capacity` items (the disk stalls, the writer thread starves), `put` drops the item and
counts it in `dropped`: memory stays bounded and the loop is never blocked; the counts go to summary.json
(the companion) and status.json (the SITL).  A write that fails (a full disk) stops the writing: its error
is kept in `error`, that batch and every later item are counted in `lost`.

Why not `logging.handlers.QueueHandler` / `QueueListener`: they carry `LogRecord`s (one built and, in
`QueueHandler.prepare`, formatted per row in the caller's thread: the control loop), and a full queue raises
into `Handler.handleError`, which prints, rather than being counted.  A `queue.Queue` would take a lock and
notify a condition per item; the deque needs neither.
"""

from __future__ import annotations

import collections
import os
import threading
from pathlib import Path

FLUSH_INTERVAL_S = 0.1  # wall clock between two drains: about the most a kill loses (the promise is 1 s)
WRITE_CHUNK = 4096  # bytes per os.write, which releases the GIL: formatting 4 kB of rows holds it about 0.1-0.2 ms


def row_format(columns: int, spec: str):
    """An `encode` for CSV rows of `columns` numbers, each formatted with `spec` (as numpy's savetxt does)."""
    fmt = ",".join([spec] * columns) + "\n"

    def encode(row) -> bytes:
        return (fmt % tuple(row)).encode()

    return encode


class DurableWriter:
    """Items put by one producer thread, encoded to bytes and written to `path` by a thread of its own.

    `mode` is "wb" (a new file) or "ab" (appended to); `header` is written first (synchronously, before any
    item); `capacity` bounds the items queued.
    """

    def __init__(self, path: str | Path, encode, *, header: bytes = b"", mode: str = "wb", capacity: int = 8192,
                 interval_s: float = FLUSH_INTERVAL_S):
        if mode not in ("wb", "ab"):
            raise ValueError(f"mode must be 'wb' or 'ab', got {mode!r}")
        self.path = Path(path)
        self.capacity = capacity
        self.interval_s = interval_s
        self._encode = encode
        self._queue: collections.deque = collections.deque()
        self._wake_at = max(1, capacity // 2)
        self._wake = threading.Event()
        self._closing = False
        self._lock = threading.Lock()  # one drain at a time: the thread's, or close()'s last one
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if mode == "ab" else os.O_TRUNC)
        self._fd = os.open(self.path, flags, 0o666)  # less the umask, as open() does
        self.written = 0  # items that reached the kernel
        self.dropped = 0  # items refused because the queue was full (or the writer closed)
        self.lost = 0  # items a failed write could not store
        self.max_pending = 0  # the most items queued at a drain
        self.error: str | None = None
        if header:
            try:
                self._write(header)
            except OSError:
                os.close(self._fd)
                raise
        self._thread = threading.Thread(target=self._run, name=f"durable:{self.path.name}", daemon=True)
        self._thread.start()

    # --- the producer's side -------------------------------------------------------------------------------------

    def put(self, item) -> bool:
        """Queue one item; False (counted in `dropped`) when the queue is full or the writer is closed."""
        q = self._queue
        if len(q) >= self.capacity or self._closing:
            self.dropped += 1
            return False
        q.append(item)
        if len(q) >= self._wake_at and not self._wake.is_set():
            self._wake.set()
        return True

    def flush(self) -> None:
        """Write what is queued now, from the caller's thread (no fsync); the writer thread's next drain waits."""
        self._drain()

    def close(self) -> None:
        """Write what is queued, fsync and close the file; later `put`s are dropped.  Idempotent."""
        if self._closing:
            return
        self._closing = True
        self._wake.set()
        self._thread.join()
        self._drain()  # anything put while the thread was finishing
        if self.error is None:
            try:
                os.fsync(self._fd)
            except OSError as exc:
                self.error = f"fsync: {exc.strerror or exc}"
        os.close(self._fd)

    def stats(self) -> dict:
        """The counts for a run's summary: written, dropped (queue full), lost (write failed), error."""
        return {"path": self.path.name, "written": self.written, "dropped": self.dropped, "lost": self.lost,
                "max_pending": self.max_pending, "capacity": self.capacity, "error": self.error}

    def problem(self) -> str | None:
        """What this log is missing, in a line for the user (None when nothing is)."""
        if not (self.dropped or self.lost or self.error):
            return None
        return f"{self.path.name}: {self.dropped} dropped (queue full), {self.lost} lost" + \
            (f" ({self.error})" if self.error else "")

    # --- the writer thread -------------------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._closing:
            self._wake.wait(self.interval_s)
            self._wake.clear()
            self._drain()

    def _drain(self) -> None:
        with self._lock:
            q, encode = self._queue, self._encode
            self.max_pending = max(self.max_pending, len(q))
            buf, n = bytearray(), 0
            while q:
                buf += encode(q.popleft())
                n += 1
                if len(buf) >= WRITE_CHUNK:
                    self._store(buf, n)
                    buf, n = bytearray(), 0
            if n:
                self._store(buf, n)

    def _store(self, buf: bytearray, n: int) -> None:
        if self.error is not None:
            self.lost += n
            return
        try:
            self._write(buf)
        except OSError as exc:
            self.error = f"write: {exc.strerror or exc}"
            self.lost += n
            return
        self.written += n

    def _write(self, data) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]
