"""`companion bench demo3d`: issue 11's targets for the 3D world, measured on the SITL's truth.

Each case flies configs/demo3d.toml (the 3D cascade through rates setpoints, the PX4-like link of px4.toml,
no cable sensor, wind on the body from t = 20 s), or `--config` (demo3d_usb: the same through a USB-serial adapter), in lockstep against `sitl --log`, with the case's overrides
on both sides, and judges it with `companion.studies.truth3d` on the truth: the payload's horizontal error
e_H (both axes together), the cable-angle estimate's error and the yaw error, over the whole flight and
before and after the wind starts; and, where the config's link is a USB adapter's, the same over a direct
UART (1 + 0-1 ms each way).  Targets: e_H rms <= 5 mm, angle estimate <= 0.005 rad, yaw within
0.02 rad without a cable sensor; e_H rms <= 3 mm with one.  Lockstep makes every number reproducible.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from companion.config import load as load_scenario
from companion.studies.bench_link import Case, fly_case
from companion.studies.truth3d import truth_metrics3d

E_H_MAX = 5e-3  # [m] without a cable sensor
E_H_MAX_SENSOR = 3e-3  # [m] with one
ALPHA_MAX = 5e-3  # [rad]
YAW_MAX = 0.02  # [rad]


def metrics(run: Path, summary: dict, scn) -> dict:
    """The truth metrics over the flight, and e_H before and after the disturbances start."""
    whole = truth_metrics3d(run, summary, scn)
    start = scn.disturbance_start
    flown = summary["flight_s"]
    if start < flown:
        before = truth_metrics3d(run, {**summary, "flight_s": start}, scn)
        whole["e_H_rms_before_m"] = before["e_H_rms_m"]
        # The part after: from the whole and the part before, by their sample counts on the truth's grid.
        n_all, n_before = flown, start
        rest = (whole["e_H_rms_m"] ** 2 * n_all - before["e_H_rms_m"] ** 2 * n_before) / (n_all - n_before)
        whole["e_H_rms_after_m"] = float(np.sqrt(max(rest, 0.0)))
    return whole


def cases(config: str = "demo3d") -> list[Case]:
    # demo3d.toml feeds the swing estimator's body force forward; the second case flies without it.  With a
    # cable sensor the IMU estimator fuses it (and still finds the body force); swing = "sensor" takes the sensor
    # alone, so there is no force estimate to feed and the observer takes up the whole wind.
    sensor = {"sitl.payload_sensor.enabled": True}
    # px4.toml's link is a USB-serial adapter (10 + 0-5 ms each way); a companion on the flight controller's
    # UART sees about 1 + 0-1 ms.  The wind's steps cannot be predicted, so this delay is what e_H is made of.
    uart = {f"sitl.link.{way}_{what}_s": 0.001 for way in ("up", "down") for what in ("delay", "jitter")}
    link = load_scenario(config).config.sitl.link
    slow = max(link.up_delay_s + link.up_jitter_s, link.down_delay_s + link.down_jitter_s) > 0.002
    return [
        Case(f"no cable sensor, body force fed forward ({config}.toml)", {}, e_F_max=E_H_MAX),
        Case("no cable sensor, no body force fed forward", {"controller.cascade.body_force": "none"},
             e_F_max=E_H_MAX),
        Case("cable sensor fused by the IMU estimator, body force fed forward", sensor, e_F_max=E_H_MAX_SENSOR),
        Case("cable sensor alone (swing = sensor: no body force to feed)",
             {**sensor, "estimator.swing": "sensor", "controller.cascade.body_force": "none"},
             e_F_max=E_H_MAX_SENSOR),
    ] + ([
        Case(f"{config}.toml over a direct UART (1 + 0-1 ms each way)", uart, e_F_max=E_H_MAX),
        Case("cable sensor fused, over a direct UART", {**sensor, **uart}, e_F_max=E_H_MAX_SENSOR),
    ] if slow else [])


def verdict(case: Case, m: dict) -> str:
    if m["outcome"] != "COMPLETED":
        return m["outcome"]
    misses = []
    if m["e_H_rms_m"] > case.e_F_max:
        misses.append(f"e_H > {1e3 * case.e_F_max:g} mm")
    if "sitl.payload_sensor.enabled" not in case.overrides and m["alpha_est_rms_rad"] > ALPHA_MAX:
        misses.append(f"angle estimate > {ALPHA_MAX:g} rad")
    if m["yaw_error_max_rad"] > YAW_MAX:
        misses.append(f"yaw > {YAW_MAX:g} rad")
    return ", ".join(misses) or "ok"


def bench_demo3d(args) -> int:
    config = args.config or "demo3d"
    lines = [f"# companion bench demo3d --config {config} --duration {args.duration:g}",
             "| case | outcome | e_H rms [mm] | before / after the wind [mm] | e_H max [mm] | angle estimate rms "
             "[rad] | max yaw error [rad] | target |", "|---|---|---|---|---|---|---|---|"]
    for line in lines:
        print(line, flush=True)
    ok_all = True
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(cases(config)):
            m = fly_case(config, case, None, args.duration, Path(tmp) / f"run{i}", metrics=metrics)
            why = verdict(case, m)
            ok_all &= why == "ok"
            if m["outcome"] == "COMPLETED":
                split = (f"{1e3 * m['e_H_rms_before_m']:.2f} / {1e3 * m['e_H_rms_after_m']:.2f}"
                         if "e_H_rms_before_m" in m else "-")
                row = (f"{1e3 * m['e_H_rms_m']:.2f} | {split} | {1e3 * m['e_H_max_m']:.2f} | "
                       f"{m['alpha_est_rms_rad']:.4f} | {m['yaw_error_max_rad']:.4f}")
            else:
                row = f"- | - | - | - | - ({m['why'][:120]})"
            line = f"| {case.name} | {m['outcome']} | {row} | {why} |"
            print(line, flush=True)
            lines.append(line)
    if args.out:
        Path(args.out).write_text("```\n" + lines[0] + "\n```\n\n" + "\n".join(lines[1:]) + "\n")
    return 0 if ok_all else 1
