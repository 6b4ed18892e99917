"""A 3D flight judged on the SITL's truth (`sitl --log DIR`: truth.csv), not on what the companion believed.

* e_H: the payload's true horizontal position ``p + l c`` (North, East) against the reference the companion
  flew, ``(F_n_d, F_e_d)(t_boot - t0)`` (t0: the autopilot time of the companion's t = 0, from its summary),
  both axes together;
* the cable-angle estimate: log.csv's ``alpha_n_est``, ``alpha_e_est`` (what the payload source gave, the swing
  estimate without a sensor) against the truth's ``asin c_n``, ``asin c_e`` at the sample's time (the step's
  time minus the payload source's age);
* the yaw: the truth's heading against the reference's.

The truth is interpolated linearly to the times asked (its rows are one lockstep period or `truth_every` plant
steps apart).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slungload.io.csvformat import format_rows
from slungload.references import REF3_FE, REF3_FN, REF3_YAW


def _read(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def truth_metrics3d(run: Path, summary: dict, scn) -> dict:
    """The payload's horizontal error, the cable-angle estimate's error and the yaw error on the truth [m, rad]."""
    truth = _read(Path(run) / "sitl" / "truth.csv")
    log = _read(Path(run) / "log.csv")
    t0, flown = summary["t0_autopilot_s"], summary["flight_s"]
    tr = truth["t_boot"] - t0
    keep = (tr >= 0.0) & (tr <= flown)
    l = scn.plant.l
    ref = scn.reference3d.table(tr[keep])
    e_n = truth["p_n"][keep] + l * truth["c_n"][keep] - ref[:, REF3_FN]
    e_e = truth["p_e"][keep] + l * truth["c_e"][keep] - ref[:, REF3_FE]
    qw, qx, qy, qz = (truth[k][keep] for k in ("qw", "qx", "qy", "qz"))
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    yaw_err = np.angle(np.exp(1j * (yaw - ref[:, REF3_YAW])))
    # The estimate at its own sample time, against the truth then.
    rows = log["t"] <= flown
    t_est = log["t"][rows] + t0 - log["age_payload_s"][rows]
    true_n = np.interp(t_est, truth["t_boot"], truth["alpha_n"])
    true_e = np.interp(t_est, truth["t_boot"], truth["alpha_e"])
    da_n, da_e = log["alpha_n_est"][rows] - true_n, log["alpha_e_est"][rows] - true_e
    e_h = np.hypot(e_n, e_e)
    return {"e_H_rms_m": _rms(e_h), "e_H_max_m": float(np.max(e_h)) if e_h.size else float("nan"),
            "e_Fn_rms_m": _rms(e_n), "e_Fe_rms_m": _rms(e_e),
            "alpha_est_rms_rad": _rms(np.hypot(da_n, da_e)), "alpha_n_est_rms_rad": _rms(da_n),
            "alpha_e_est_rms_rad": _rms(da_e),
            "yaw_error_max_rad": float(np.max(np.abs(yaw_err))) if yaw_err.size else float("nan")}


TRUTH_COLUMNS = ("F_n_true", "F_e_true", "alpha_n_true", "alpha_e_true")


def truth_at_log(run: Path, summary: dict, scn) -> np.ndarray:
    """TRUTH_COLUMNS at each row of log.csv: the payload's true horizontal position ``p + l c`` (North, East [m])
    at the row's time, and the true ``asin c_n``, ``asin c_e`` [rad] at its payload sample's time (as the
    estimate is judged in `truth_metrics3d`), interpolated in truth.csv; `scn` the scenario flown (its plant's l)."""
    truth = _read(Path(run) / "sitl" / "truth.csv")
    log = _read(Path(run) / "log.csv")
    tb, l = truth["t_boot"], scn.plant.l
    t_row = log["t"] + summary["t0_autopilot_s"]
    t_est = t_row - np.nan_to_num(log["age_payload_s"])
    out = np.empty((log["t"].size, len(TRUTH_COLUMNS)))
    out[:, 0] = np.interp(t_row, tb, truth["p_n"] + l * truth["c_n"])
    out[:, 1] = np.interp(t_row, tb, truth["p_e"] + l * truth["c_e"])
    out[:, 2] = np.interp(t_est, tb, truth["alpha_n"])
    out[:, 3] = np.interp(t_est, tb, truth["alpha_e"])
    return out


def add_truth_to_log(run: Path, summary: dict, scn) -> bool:
    """Append TRUTH_COLUMNS to run/log.csv (a new file put in its place), where the SITL's truth is beside it
    (`companion demo` flies both sides); False if there is no truth or the log has them already."""
    log_path, truth_path = Path(run) / "log.csv", Path(run) / "sitl" / "truth.csv"
    if not truth_path.exists() or not log_path.exists():
        return False
    lines = log_path.read_bytes().splitlines()
    if not lines or TRUTH_COLUMNS[0].encode() in lines[0].split(b","):
        return False
    extra = format_rows(truth_at_log(run, summary, scn)).splitlines()
    if len(extra) != len(lines) - 1:
        raise ValueError(f"{log_path}: {len(lines) - 1} rows, {len(extra)} truth rows")
    tmp = log_path.with_suffix(".csv.tmp")
    with open(tmp, "wb") as fh:
        fh.write(lines[0] + b"," + ",".join(TRUTH_COLUMNS).encode() + b"\n")
        for row, more in zip(lines[1:], extra):
            fh.write(row + b"," + more + b"\n")
    os.replace(tmp, log_path)
    return True


def print_truth_metrics3d(m: dict) -> None:
    print(f"  payload horizontal error e_H rms {1e3 * m['e_H_rms_m']:8.3f} mm   max {1e3 * m['e_H_max_m']:8.3f} mm "
          f"(North {1e3 * m['e_Fn_rms_m']:.3f}, East {1e3 * m['e_Fe_rms_m']:.3f} mm rms)")
    print(f"  cable-angle estimate error rms {m['alpha_est_rms_rad']:.4f} rad (North {m['alpha_n_est_rms_rad']:.4f}, "
          f"East {m['alpha_e_est_rms_rad']:.4f})   max |yaw error| {m['yaw_error_max_rad']:.4f} rad")
