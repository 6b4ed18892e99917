"""The flight log of a companion run: rows appended in the control loop, streamed to log.csv as it flies.

The loop copies the row into one preallocated row (no file I/O, no logging
calls, no allocation), adds it to the summary's streamed metrics
(`companion.metrics.StreamedSummary`: sums and extrema, bounded) and queues it
for a background writer (`companion.runlog.log_writer`): the file holds every
row but those of the last flush interval, so a SIGKILL loses at most that;
`close` writes the rest and fsyncs.  No row is kept in memory but the last: a
flight of any length takes the same memory, and what needs the whole flight
(`companion report`, its figures, the truth metrics) reads log.csv.  Columns are the
offline simulator's (companion.metrics.LOG_COLUMNS) plus the receive-to-send
latency, the loop period, the age of each state source at the step (autopilot time: the step's event
minus the sample's timestamp), how far the predictor carried the state (0 without one), and an
attitude-level controller's pitch setpoint and rate feedforward [rad, rad/s] (its `tau` is NaN: the
torque is the autopilot's; both NaN for a torque-level one); then issue 11's 3D columns, in the plane:
the payload's horizontal reference `F_n_d`, `F_e_d` (NED [m]; east 0), the cable angle acted on as the
asin of the cable vector's north and east components `alpha_n_est`, `alpha_e_est` ([rad], positive with
the payload north or east of the vehicle: -alpha and 0) and, with the swing estimated from the IMU, its
1-sigma `alpha_sigma` [rad] (NaN with a cable sensor).

A 3D flight (`[world] model = "3d"`) logs `FLIGHT3D_COLUMNS`: the planar columns hold the North channel
(x = p_n, z = -p_d, theta = theta_n the thrust's tilt toward North, alpha = alpha_pn = atan2(-c_n, c_d), F the
North flat output, theta_sp and q_sp its tilt setpoint and rate feedforward; docs/mavlink.md, "State"), then the
East channel the same way (`p_e`, `v_e`, `theta_e`, `thetad_e`, `alpha_pe`, `alphad_pe`, `F_e`, `e_Fe`, its tilt
setpoint `theta_e_sp`), the heading `yaw` and its reference `yaw_d` [rad], the attitude setpoint as Euler angles
`roll_sp`, `pitch_sp`, `yaw_sp` [rad], the body rates sent or fed forward `p_cmd`, `q_cmd`, `r_cmd` [rad/s], the
East angle's 1-sigma `alpha_e_sigma` [rad], and the swing estimator's payload mass `m_c_est` [kg] and body
force `f_n_est`, `f_e_est` [N] (NaN where not estimated).
"""

from __future__ import annotations

import numpy as np

from companion.metrics import LOG_COLUMNS, StreamedSummary
from companion.runlog import log_writer

FLIGHT_COLUMNS = LOG_COLUMNS + ("latency_s", "loop_period_s", "age_position_s", "age_attitude_s",
                                "age_payload_s", "horizon_s", "theta_sp", "q_sp", "F_n_d", "F_e_d", "alpha_n_est",
                                "alpha_e_est", "alpha_sigma")
FLIGHT3D_COLUMNS = FLIGHT_COLUMNS + ("p_e", "v_e", "theta_e", "thetad_e", "alpha_pe", "alphad_pe", "F_e", "e_Fe",
                                     "theta_e_sp", "yaw", "yaw_d", "roll_sp", "pitch_sp", "yaw_sp", "p_cmd", "q_cmd",
                                     "r_cmd", "alpha_e_sigma", "m_c_est", "f_n_est", "f_e_est")


class FlightLog:
    """The rows, given `path`, in that CSV (a new file) as they come, and given `summary` into its metrics;
    only the last row in memory; `close` ends the file."""

    def __init__(self, columns=FLIGHT_COLUMNS, path=None, summary: StreamedSummary | None = None):
        self.columns = tuple(columns)
        self._last = np.full(len(self.columns), np.nan)
        self._rows = 0
        self.summary = summary
        self.out = log_writer(path, self.columns) if path is not None else None

    def append(self, values) -> None:
        """One row, in column order (a tuple of floats)."""
        last = self._last
        last[:] = values
        self._rows += 1
        if self.summary is not None:
            self.summary.add(last)
        if self.out is not None:
            self.out.put(values)

    def close(self) -> None:
        """The file: the rest written, fsync, closed (idempotent)."""
        if self.out is not None:
            self.out.close()

    def __len__(self) -> int:
        return self._rows

    def last(self) -> np.ndarray:
        """The latest row (overwritten by the next append; the log must not be empty)."""
        return self._last
