"""Run metrics shared by the offline simulator and flown runs (summary.json)."""

from __future__ import annotations

import math

import numpy as np

# Columns of log.csv, one row per controller step.  The state is the plant's at
# t; u1, tau and dist_* act on the plant over the step that starts at t.
LOG_COLUMNS = (
    "t", "x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad", "u1", "tau",
    "dist_fx", "dist_fz", "dist_tau", "F", "F_d", "z_d", "e_F", "e_z", "s", "sigma",
)
COL = {name: i for i, name in enumerate(LOG_COLUMNS)}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else math.nan


def total_variation_per_second(x: np.ndarray, t: np.ndarray) -> float:
    """sum |x[k+1] - x[k]| divided by the time span [unit/s]."""
    if x.size < 2 or t[-1] <= t[0]:
        return math.nan
    return float(np.sum(np.abs(np.diff(x))) / (t[-1] - t[0]))


def summarize(log: np.ndarray, disturbance_start: float) -> dict:
    """Tracking, swing, effort and smoothness metrics of a log (rows as LOG_COLUMNS)."""
    t = log[:, COL["t"]]
    before = t < disturbance_start
    after = ~before
    e_F = log[:, COL["e_F"]]
    e_z = log[:, COL["e_z"]]
    u1 = log[:, COL["u1"]]
    tau = log[:, COL["tau"]]
    out = {
        "samples": int(t.size),
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "disturbance_start_s": disturbance_start if math.isfinite(disturbance_start) else None,
        "e_F_rms_before_m": _rms(e_F[before]),
        "e_F_max_before_m": _max_abs(e_F[before]),
        "e_F_rms_after_m": _rms(e_F[after]),
        "e_F_max_after_m": _max_abs(e_F[after]),
        "e_z_rms_before_m": _rms(e_z[before]),
        "e_z_max_before_m": _max_abs(e_z[before]),
        "e_z_rms_after_m": _rms(e_z[after]),
        "e_z_max_after_m": _max_abs(e_z[after]),
        "e_F_rms_m": _rms(e_F),
        "e_z_rms_m": _rms(e_z),
        "alpha_max_abs_rad": _max_abs(log[:, COL["alpha"]]),
        "theta_max_abs_rad": _max_abs(log[:, COL["theta"]]),
        "u1_min_N": float(np.min(u1)) if u1.size else math.nan,
        "u1_max_N": float(np.max(u1)) if u1.size else math.nan,
        "tau_max_abs_Nm": _max_abs(tau),
        "u1_total_variation_N_per_s": total_variation_per_second(u1, t),
        "tau_total_variation_Nm_per_s": total_variation_per_second(tau, t),
    }
    # JSON has no nan: report missing values as null.
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def summarize3d(log: np.ndarray, columns, disturbance_start: float) -> dict:
    """`summarize` of a 3D flight's log (companion.flightlog.FLIGHT3D_COLUMNS): its planar metrics are the
    North channel's; the horizontal error e_H = |(e_F, e_Fe)| (both axes together), the East channel, the yaw
    error and the full tilt and swing are added."""
    c = {name: i for i, name in enumerate(columns)}
    out = summarize(log[:, :len(LOG_COLUMNS)], disturbance_start)
    t = log[:, c["t"]]
    before = t < disturbance_start
    e_n, e_e = log[:, c["e_F"]], log[:, c["e_Fe"]]
    e_h = np.hypot(e_n, e_e)
    yaw_err = np.angle(np.exp(1j * (log[:, c["yaw"]] - log[:, c["yaw_d"]])))
    tilt = np.hypot(log[:, c["theta"]], log[:, c["theta_e"]])
    swing = np.hypot(log[:, c["alpha_n_est"]], log[:, c["alpha_e_est"]])
    extra = {
        "e_H_rms_m": _rms(e_h), "e_H_rms_before_m": _rms(e_h[before]), "e_H_rms_after_m": _rms(e_h[~before]),
        "e_H_max_m": _max_abs(e_h),
        "e_Fe_rms_m": _rms(e_e), "e_Fe_rms_before_m": _rms(e_e[before]), "e_Fe_rms_after_m": _rms(e_e[~before]),
        "yaw_error_max_abs_rad": _max_abs(yaw_err), "tilt_max_rad": _max_abs(tilt), "swing_max_rad": _max_abs(swing),
    }
    out.update({k: (None if not math.isfinite(v) else v) for k, v in extra.items()})
    return out


def print_key_metrics(s: dict) -> None:
    """The key metrics of a summary, as the demo, simulate and run print them."""
    def mm(k):
        v = s.get(k)
        return "   n/a" if v is None else f"{1e3 * v:8.3f}"

    if "e_H_rms_m" in s:
        print(f"  e_H rms  before {mm('e_H_rms_before_m')} mm   after {mm('e_H_rms_after_m')} mm   (horizontal, "
              "both axes)")
        yaw = s.get("yaw_error_max_abs_rad")
        print(f"  e_Fe rms before {mm('e_Fe_rms_before_m')} mm   after {mm('e_Fe_rms_after_m')} mm   max |yaw error| "
              + ("n/a" if yaw is None else f"{yaw:.4f} rad"))
    print(f"  e_F rms  before {mm('e_F_rms_before_m')} mm   after {mm('e_F_rms_after_m')} mm")
    print(f"  e_z rms  before {mm('e_z_rms_before_m')} mm   after {mm('e_z_rms_after_m')} mm")
    if s.get("alpha_max_abs_rad") is not None:
        print(f"  max |alpha| {s['alpha_max_abs_rad']:.4f} rad   max |theta| {s['theta_max_abs_rad']:.4f} rad")
        tau = "n/a (attitude setpoints)" if s.get("tau_max_abs_Nm") is None else f"{s['tau_max_abs_Nm']:.4f} N m"
        print(f"  u1 in [{s['u1_min_N']:.2f}, {s['u1_max_N']:.2f}] N, total variation "
              f"{s['u1_total_variation_N_per_s']:.1f} N/s;  max |tau| {tau}")
    if s.get("real_time_factor"):
        backend = f" ({s['backend']})" if s.get("backend") else ""
        print(f"  wall {s['wall_time_s']:.3f} s, {s['real_time_factor']:.0f}x real time{backend}")
