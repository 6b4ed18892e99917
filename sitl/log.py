"""`--log DIR`: the true state (CSV, full precision), events, and counters at exit.

Planar world: a row per lockstep period (`TRUTH_COLUMNS`) holds the state at
world time ``t`` and the inputs applied from ``t`` over the next period (u1,
the mean tau, the disturbances), as the offline simulator's log does, plus
``t_boot``, the autopilot clock at ``t``.

3D world (`TRUTH3D_COLUMNS`, issue 11's columns first): a row every
``[sitl] truth_every`` plant steps (0: one per lockstep period) with the
19-vector of slungload.plant3d at ``t``, then over the next row's interval
the thrust [N] (its last value) and the mean body torques FRD [N m] (the
motors' plus the disturbances'), the external force on the vehicle and the
force on the payload (f_L and its drag), NED [N]; then ``t_boot``, the
cable tension at ``t`` [N] and alpha_n = asin(c_n), alpha_e = asin(c_e)
[rad].

17 significant digits (an exact round trip).  The MAVLink sessions go to
``DIR/link<i>.tlog`` (slungload.io.link).  Both are streamed to disk by a background writer
(slungload.io.durable): a killed SITL loses at most the last flush interval.
"""

from __future__ import annotations

from slungload.io.durable import DurableWriter, row_format
from slungload.plant3d import STATE_NAMES

TRUTH_COLUMNS = ("t", "x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad", "u1", "tau", "dist_fx",
                 "dist_fz", "dist_tau", "t_boot")
TRUTH3D_COLUMNS = ("t", *STATE_NAMES, "thrust", "tau_x", "tau_y", "tau_z", "fext_n", "fext_e", "fext_d", "fL_n",
                   "fL_e", "fL_d", "t_boot", "tension", "alpha_n", "alpha_e")
_BODY_ROW = TRUTH3D_COLUMNS.index("t_boot") - 1  # a traced row's entries before t_boot (`Body3D._row`)
CAPACITY = 8192  # rows queued at most


class TruthLog:
    """Rows handed to a background writer, with 17 significant digits (exact round trip).

    `attach(vehicle)` picks the world's columns and opens the file; `record` adds what the last tick made.
    """

    def __init__(self, path):
        self.path = path
        self.columns: tuple = ()
        self._out: DurableWriter | None = None
        self.rows = 0

    def attach(self, vehicle) -> None:
        """Log `vehicle`'s world: planar one row a tick; 3D the rows its body traces (`sitl.body.Body3D`)."""
        self.columns = TRUTH3D_COLUMNS if vehicle.body.is_3d else TRUTH_COLUMNS
        if vehicle.body.is_3d:
            vehicle.body.trace_every = vehicle.truth_every
        self._out = DurableWriter(self.path, row_format(len(self.columns), "%.17g"),
                                  header=(",".join(self.columns) + "\n").encode(), capacity=CAPACITY)

    def record(self, vehicle, t, s) -> None:
        """After a tick that moved the world from world time `t` and planar state `s` (the state before it)."""
        if not vehicle.body.is_3d:
            self.add((t, *s, *vehicle.applied, *vehicle.dist, vehicle.t_boot - vehicle.dt))
            return
        dt = vehicle.truth_every / vehicle.world.plant_rate_hz
        t_boot = vehicle.t_boot - vehicle.dt
        for j, r in enumerate(vehicle.body.trace):
            self.add((t + j * dt, *r[:_BODY_ROW], t_boot + j * dt, *r[_BODY_ROW:]))
        vehicle.body.trace.clear()

    def add(self, values) -> None:
        self._out.put(values)
        self.rows += 1

    def stats(self) -> dict:
        """Rows written, dropped, lost: `DurableWriter.stats` (nothing before `attach`)."""
        return self._out.stats() if self._out is not None else {}

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
