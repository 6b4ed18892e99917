"""Writing .tlog files, pymavlink's log format: per frame an 8-byte big-endian microsecond wall-clock
timestamp, then the raw frame; `mavutil.mavlink_connection(path)` replays one.

`TlogWriter(path)` appends to a file as frames come (the SITL's per-link logs); `TlogWriter()` keeps them
in memory and `save(path)` writes them once (the companion's flight: no file I/O in the control loop).
A `Link` takes either.
"""

from __future__ import annotations

import io
import struct
import time
from pathlib import Path

_STAMP = struct.Struct(">Q").pack


def wall_usec() -> int:
    """Now, as a .tlog timestamp: microseconds of the Unix wall clock."""
    return int(time.time() * 1.0e6)


class TlogWriter:
    """Append .tlog records to the file `path`, or to memory when `path` is None (then `save` writes them)."""

    def __init__(self, path: str | Path | None = None):
        self.path = path
        self._fh = io.BytesIO() if path is None else open(path, "ab")

    def write(self, frame: bytes, usec: int | None = None) -> None:
        """One frame, stamped `usec` (default: now)."""
        self._fh.write(_STAMP(wall_usec() if usec is None else usec))
        self._fh.write(frame)

    def write_all(self, frames, usec: int | None = None) -> None:
        """Several frames with one stamp (default: now)."""
        stamp = _STAMP(wall_usec() if usec is None else usec)
        for frame in frames:
            self._fh.write(stamp)
            self._fh.write(frame)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        """Close the file; an in-memory log keeps its records for `save`."""
        if self.path is not None:
            self._fh.close()

    def save(self, path: str | Path) -> int:
        """Write an in-memory log to `path`; return its size in bytes."""
        if self.path is not None:
            raise ValueError(f"this .tlog is written to {self.path} as it goes; only an in-memory one is saved")
        data = self._fh.getvalue()
        Path(path).write_bytes(data)
        return len(data)
