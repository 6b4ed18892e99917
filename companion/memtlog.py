"""A .tlog kept in memory during a flight and written once it ends (no file I/O in the control loop).

Same interface as `slungload.io.link.TlogWriter` (write, flush, close), so a
`Link` takes it in place of the file writer.
"""

from __future__ import annotations

import struct
from pathlib import Path


class MemoryTlog:
    def __init__(self):
        self._parts: list[bytes] = []
        self._pack = struct.Struct(">Q").pack

    def write(self, frame: bytes, usec: int | None = None) -> None:
        if usec is None:
            import time

            usec = int(time.time() * 1e6)
        self._parts.append(self._pack(usec))
        self._parts.append(bytes(frame))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def save(self, path: str | Path) -> int:
        data = b"".join(self._parts)
        Path(path).write_bytes(data)
        return len(data)
