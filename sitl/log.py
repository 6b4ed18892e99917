"""`--log DIR`: the true state per lockstep period (CSV, full precision), events, and counters at exit.

Each row holds the state at world time ``t`` and the inputs applied from
``t`` over the next period (u1, the mean tau, the disturbances), as the
offline simulator's log does, plus ``t_boot``, the autopilot clock at ``t``.
The MAVLink sessions go to ``DIR/link<i>.tlog`` (slungload.io.link).
"""

from __future__ import annotations

import numpy as np

TRUTH_COLUMNS = ("t", "x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad", "u1", "tau", "dist_fx",
                 "dist_fz", "dist_tau", "t_boot")
CHUNK = 4096


class TruthLog:
    """Rows buffered in a numpy array and written in chunks with 17 significant digits (exact round trip)."""

    def __init__(self, path):
        self._fh = open(path, "w")
        self._fh.write(",".join(TRUTH_COLUMNS) + "\n")
        self._buf = np.zeros((CHUNK, len(TRUTH_COLUMNS)))
        self._n = 0
        self.rows = 0

    def add(self, t, s, applied, dist, t_boot) -> None:
        row = self._buf[self._n]
        row[0] = t
        row[1:9] = s
        row[9], row[10] = applied
        row[11], row[12], row[13] = dist
        row[14] = t_boot
        self._n += 1
        self.rows += 1
        if self._n == CHUNK:
            self.flush()

    def flush(self) -> None:
        if self._n:
            np.savetxt(self._fh, self._buf[:self._n], fmt="%.17g", delimiter=",")
            self._n = 0
        self._fh.flush()

    def close(self) -> None:
        self.flush()
        self._fh.close()
