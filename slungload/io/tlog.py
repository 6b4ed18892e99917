"""Writing .tlog files, pymavlink's log format: per frame an 8-byte big-endian microsecond wall-clock
timestamp, then the raw frame; `mavutil.mavlink_connection(path)` replays one.

`TlogWriter(path)` streams the frames to the file as they come, through a background writer
(`slungload.io.durable`): the caller (the control loop, the SITL's step) only queues them, and a SIGKILL
loses at most the last flush interval.  A `Link` takes one; several links may share it only from one thread.

`tlog_end(path)` says where a .tlog ends (a killed writer's last record may be incomplete).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from pathlib import Path

from slungload.io.dialect import mavlink
from slungload.io.durable import DurableWriter

_STAMP = struct.Struct(">Q").pack
_UNSTAMP = struct.Struct(">Q").unpack_from
CAPACITY = 1 << 15  # frames queued at most (a few MB): seconds of a 500 Hz link at the writer's pace


def wall_usec() -> int:
    """Now, as a .tlog timestamp: microseconds of the Unix wall clock."""
    return int(time.time() * 1.0e6)


def _record(item) -> bytes:
    usec, frame = item
    return _STAMP(usec) + frame


class TlogWriter:
    """Stream .tlog records to the file `path`: a new file, or appended to an existing one with `append`."""

    def __init__(self, path: str | Path, append: bool = False):
        self.path = Path(path)
        self._out = DurableWriter(path, _record, mode="ab" if append else "wb", capacity=CAPACITY)

    def write(self, frame: bytes, usec: int | None = None) -> None:
        """One frame, stamped `usec` (default: now)."""
        self._out.put((wall_usec() if usec is None else usec, frame))

    def write_all(self, frames, usec: int | None = None) -> None:
        """Several frames with one stamp (default: now)."""
        stamp = wall_usec() if usec is None else usec
        put = self._out.put
        for frame in frames:
            put((stamp, frame))

    def flush(self) -> None:
        """Write what is queued now (`DurableWriter.flush`)."""
        self._out.flush()

    def close(self) -> None:
        """Write what is queued, fsync, close."""
        self._out.close()

    def stats(self) -> dict:
        """Frames written, dropped (queue full), lost (write failed): `DurableWriter.stats`."""
        return self._out.stats()

    def problem(self) -> str | None:
        """`DurableWriter.problem`: what the log is missing, or None."""
        return self._out.problem()


@dataclass(frozen=True)
class TlogEnd:
    """Where a .tlog ends: its complete records, their first and last wall-clock stamps [s], and the bytes
    after the last complete record (0 for a log written to its end)."""

    messages: int
    first_s: float | None
    last_s: float | None
    cut_bytes: int


def tlog_end(path: str | Path) -> TlogEnd:
    """Read the end of the .tlog at `path` (OSError if it cannot be read).

    It walks the records by the lengths in their MAVLink headers, as pymavlink's `mavmmaplog` indexes a log;
    that one cannot be used here: it raises on an incomplete record of a type not seen before (its
    `add_message` gets None), and `mavlogfile` decodes every message (seconds per minute of flight).
    """
    data = Path(path).read_bytes()
    size, ofs, n, last = len(data), 0, 0, 0
    while ofs + 8 + 2 <= size:  # a stamp, a marker and a length
        marker, payload = data[ofs + 8], data[ofs + 9]
        if marker == mavlink.PROTOCOL_MARKER_V2:
            if ofs + 8 + 3 > size:
                break
            length = 10 + payload + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
                                         if data[ofs + 10] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif marker == mavlink.PROTOCOL_MARKER_V1:
            length = 6 + payload + 2
        else:
            break  # not a record: what follows is no log
        if ofs + 8 + length > size:
            break
        last = ofs
        ofs += 8 + length
        n += 1
    if not n:
        return TlogEnd(0, None, None, size)
    return TlogEnd(n, _UNSTAMP(data, 0)[0] * 1e-6, _UNSTAMP(data, last)[0] * 1e-6, size - ofs)
