"""`--log DIR`: the true state per lockstep period (CSV, full precision), events, and counters at exit.

Each row holds the state at world time ``t`` and the inputs applied from
``t`` over the next period (u1, the mean tau, the disturbances), as the
offline simulator's log does, plus ``t_boot``, the autopilot clock at ``t``.
The MAVLink sessions go to ``DIR/link<i>.tlog`` (slungload.io.link).  Both are streamed to disk by a
background writer (slungload.io.durable): a killed SITL loses at most the last flush interval.
"""

from __future__ import annotations

import numpy as np

from slungload.io.durable import DurableWriter, row_format

TRUTH_COLUMNS = ("t", "x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad", "u1", "tau", "dist_fx",
                 "dist_fz", "dist_tau", "t_boot")
CAPACITY = 8192  # rows queued at most


class TruthLog:
    """Rows handed to a background writer, with 17 significant digits (exact round trip)."""

    def __init__(self, path):
        self._out = DurableWriter(path, row_format(len(TRUTH_COLUMNS), "%.17g"),
                                  header=(",".join(TRUTH_COLUMNS) + "\n").encode(), capacity=CAPACITY)
        self._buf = np.zeros(len(TRUTH_COLUMNS))
        self.rows = 0

    def add(self, t, s, applied, dist, t_boot) -> None:
        row = self._buf
        row[0] = t
        row[1:9] = s
        row[9], row[10] = applied
        row[11], row[12], row[13] = dist
        row[14] = t_boot
        self._out.put(row.tolist())
        self.rows += 1

    def stats(self) -> dict:
        """Rows written, dropped, lost: `DurableWriter.stats`."""
        return self._out.stats()

    def close(self) -> None:
        self._out.close()
