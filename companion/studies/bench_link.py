"""`companion bench link`: the controllers through a real autopilot's link and loops, measured on the truth.

Each case flies `--config` (default configs/px4.toml: the demo scenario through a PX4-like link, 250 Hz
state, delay and jitter, noise, thrust curve, motor lag, the cascade through rates setpoints with the
predictor) in lockstep against `sitl --log`, with the case's overrides on both sides, and judges the
flight on the SITL's truth (truth.csv), not on what the companion believed:

* e_F: the payload's true horizontal position ``x - l sin(alpha)`` against the reference the companion
  flew, ``F_d(t_boot - t0)`` (t0: the autopilot time of the companion's t = 0, from its summary);
* thrust: the companion's commanded u1 (log.csv), its total variation [N/s] and range [x hover]: "never
  bang-bang".

The cases are issue 10's targets: 10 ms one-way delay + 5 ms jitter (e_F rms <= 5 mm); 30 ms (flies); the
autopilot's inner-loop bandwidth 50 % off either way (e_F rms <= 1 cm); thrust total variation <= 25 N/s
and within [0.5, 2] x hover; and the actuator adapter at 5 ms; for the cascade and for paper and lqr
through the same link.  Lockstep makes every number reproducible: the same command gives the same table.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from companion.config import load as load_scenario
from companion.mission import Outcome, RunOptions, fly
from companion.paths import ROOT
from slungload.io.ports import free_udp_port
from slungload.io.processes import running, sitl_command
from slungload.references import REF_F

E_F_RMS_MAX = 5e-3  # at 10 ms + 5 ms jitter [m]
E_F_RMS_OFF_BANDWIDTH = 1e-2  # with the inner loops 50 % off [m]
TV_MAX = 25.0  # thrust total variation [N/s]
THRUST_RANGE = (0.5, 2.0)  # x hover


@dataclass(frozen=True)
class Case:
    name: str
    overrides: dict = field(default_factory=dict)  # config keys, on both sides
    setpoint: str | None = None  # None: the config's
    e_F_max: float | None = None  # the target, None: "flies"
    config: str | None = None  # None: the bench's --config


def bandwidth(sitl, factor: float) -> dict:
    """Overrides that scale the personality's inner loops' bandwidth by `factor`: its attitude gain and the
    rate loop's authority (as `slungload.autopilot_loops.scaled` does offline)."""
    if sitl.personality == "px4":
        return {"sitl.px4.mc_pitch_p": sitl.px4.mc_pitch_p * factor, "sitl.px4.authority": sitl.px4.authority * factor}
    a = sitl.ardupilot
    return {"sitl.ardupilot.atc_ang_pit_p": a.atc_ang_pit_p * factor, "sitl.ardupilot.authority": a.authority * factor}


def cases(sitl) -> list[Case]:
    link = {"sitl.link.up_delay_s": 0.010, "sitl.link.up_jitter_s": 0.005, "sitl.link.down_delay_s": 0.010,
            "sitl.link.down_jitter_s": 0.005}
    return [
        Case("10 ms + 5 ms jitter", link, e_F_max=E_F_RMS_MAX),
        Case("30 ms", {"sitl.link.up_delay_s": 0.030, "sitl.link.up_jitter_s": 0.0, "sitl.link.down_delay_s": 0.030,
                       "sitl.link.down_jitter_s": 0.0}),
        Case("inner loops x0.5", {**link, **bandwidth(sitl, 0.5)}, e_F_max=E_F_RMS_OFF_BANDWIDTH),
        Case("inner loops x1.5", {**link, **bandwidth(sitl, 1.5)}, e_F_max=E_F_RMS_OFF_BANDWIDTH),
    ]


def truth_metrics(run: Path, summary: dict, scn) -> dict:
    """e_F on the SITL's truth, and the commanded thrust's variation and range."""
    truth = np.genfromtxt(run / "sitl" / "truth.csv", delimiter=",", names=True)
    log = np.genfromtxt(run / "log.csv", delimiter=",", names=True)
    t0 = summary["t0_autopilot_s"]
    tr = truth["t_boot"] - t0
    keep = (tr >= 0) & (tr <= summary["flight_s"])
    l = scn.plant.l
    F = truth["x"][keep] - l * np.sin(truth["alpha"][keep])
    F_d = np.array([scn.reference.sample(t)[REF_F] for t in tr[keep]])
    e = F - F_d
    u1, t = log["u1"], log["t"]
    hover = scn.plant.hover_thrust
    return {"e_F_rms_m": float(np.sqrt(np.mean(e * e))), "e_F_max_m": float(np.max(np.abs(e))),
            "tv_N_per_s": float(np.sum(np.abs(np.diff(u1))) / (t[-1] - t[0])),
            "u1_lo": float(u1.min() / hover), "u1_hi": float(u1.max() / hover)}


def fly_case(config: str, case: Case, controller: str | None, duration: float, out: Path,
             metrics=truth_metrics) -> dict:
    """One lockstep flight of `case`; its truth metrics (`metrics(run, summary, scenario)`), or the outcome that
    ended it."""
    config = case.config or config
    over = dict(case.overrides)
    scn = load_scenario(config, controller, overrides=over)
    port = free_udp_port()
    sets = [a for k, v in over.items() for a in ("--set", f"{k}={str(v).lower() if isinstance(v, bool) else v}")]
    cmd = sitl_command(config, f"udpin:127.0.0.1:{port}", clock="lockstep", log_dir=out / "sitl",
                       extra=["--no-telemetry", *sets])
    options = RunOptions(connect=f"udpout:127.0.0.1:{port}", scenario=scn, duration=duration, log_dir=out,
                         lockstep=True, setpoint=case.setpoint, telemetry=replace(scn.settings["telemetry"],
                                                                                  enabled=False))
    said = io.StringIO()
    with running(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), \
            contextlib.redirect_stderr(said):
        result = fly(options)
    if result.outcome is not Outcome.COMPLETED:
        said_lines = said.getvalue().splitlines()
        why = [ln for ln in said_lines if "error:" in ln or "Crash" in ln] or said_lines[-1:]
        return {"outcome": result.outcome.name, "why": why[0].replace("companion: ", "")}
    return {"outcome": "COMPLETED", **metrics(out, result.metrics, scn)}


def verdict(case: Case, m: dict) -> tuple[bool, str]:
    if m["outcome"] != "COMPLETED":
        return False, m["outcome"]
    misses = []
    if case.e_F_max is not None and m["e_F_rms_m"] > case.e_F_max:
        misses.append(f"e_F > {1e3 * case.e_F_max:g} mm")
    if m["tv_N_per_s"] > TV_MAX:
        misses.append(f"TV > {TV_MAX:g} N/s")
    if not (THRUST_RANGE[0] <= m["u1_lo"] and m["u1_hi"] <= THRUST_RANGE[1]):
        misses.append("thrust out of [0.5, 2] x hover")
    return not misses, ", ".join(misses) or "ok"


def bench_link(args) -> int:
    config = args.config or "px4"
    base = load_scenario(config)
    controllers = [None, *args.controllers]  # None: the config's own (the cascade)
    runs = [(c, case) for c in controllers for case in cases(base.config.sitl)]
    # The torque-level law the paper reproduction flies, on the demo's own vehicle (500 Hz, no noise), through
    # 5 ms each way: what crashed every time before the predictor.
    runs.append((None, Case("actuator, 5 ms", {"sitl.link.up_delay_s": 0.005, "sitl.link.down_delay_s": 0.005,
                                               "mavlink.predictor.enabled": True}, setpoint="actuator",
                            config="demo")))
    lines = []

    def say(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    say(f"# companion bench link --config {config} --duration {args.duration:g}"
        + (f" --controllers {' '.join(args.controllers)}" if args.controllers else ""))
    say("| controller | setpoint | case | outcome | e_F rms [mm] | e_F max [mm] | thrust TV [N/s] | "
        "thrust [x hover] | target |")
    say("|---|---|---|---|---|---|---|---|---|")
    ok_all = True
    with tempfile.TemporaryDirectory() as tmp:
        for i, (ctrl, case) in enumerate(runs):
            m = fly_case(config, case, ctrl, args.duration, Path(tmp) / f"run{i}")
            ok, why = verdict(case, m)
            # The targets are the config's controller's (and the actuator case's); paper and lqr are measured
            # against the same numbers, not judged.
            if ctrl is None:
                ok_all &= ok
            scn = load_scenario(case.config or config, ctrl)
            name, sp = scn.controller.type, case.setpoint or scn.settings["mavlink"].setpoint
            if m["outcome"] == "COMPLETED":
                row = (f"{1e3 * m['e_F_rms_m']:.2f} | {1e3 * m['e_F_max_m']:.2f} | {m['tv_N_per_s']:.2f} | "
                       f"[{m['u1_lo']:.2f}, {m['u1_hi']:.2f}]")
            else:
                row = f"- | - | - | - ({m['why'][:120]})"
            say(f"| {name} | {sp} | {case.name} | {m['outcome']} | {row} | {why} |")
    if args.out:
        # The table as printed, for `companion results` to put in docs/results.md.
        Path(args.out).write_text("```\n" + lines[0] + "\n```\n\n" + "\n".join(lines[1:]) + "\n")
    return 0 if ok_all else 1
