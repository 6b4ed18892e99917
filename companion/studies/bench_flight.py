"""`companion bench lockstep|realtime|demo`: the MAVLink path, measured with real processes on loopback.

* ``lockstep``: the 100 s paper scenario at 500 Hz (configs/demo.toml) flown in this process (the mission's
  `fly`, as `companion run --lockstep` does) against `sitl --clock lockstep`: wall time of the flight, steps
  per second, real-time factor.
* ``realtime``: 60 s at 250 Hz in real time: receive-to-send latency p50/p90/p99/max and overruns.
* ``demo``: the `companion demo` command end to end, as a user runs it (interpreter start-up, loading the
  numba cache, SITL start, the 100 s flight, report with figures and animation).

Each repeat is one run; the table gives p50 and p90 over the repeats.  This machine stalls at random for
tens of milliseconds and shares its 2 cores: the spread is part of the result.
"""

from __future__ import annotations

import contextlib
import io
import json
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.config import load as load_scenario
from companion.mission import Outcome, RunOptions, fly
from companion.paths import ROOT, shipped_config
from slungload.io import affinity
from slungload.io.ports import free_tcp_port, free_udp_port
from slungload.io.processes import LockstepPlacement, lockstep_placement, running, sitl_command


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q))


def _config_at(rate_hz: float, tmp: Path) -> Path:
    """The shipped demo with the controller and lockstep rates changed (a file that extends it)."""
    path = tmp / f"demo-{rate_hz:g}.toml"
    path.write_text(f'extends = "demo"\nname = "demo"\n[controller]\nrate_hz = {float(rate_hz)!r}\n'
                    f'[sitl]\nlockstep_rate_hz = {float(rate_hz)!r}\n')
    return path


def _fly(config: Path, out: Path, clock: str, duration: float, placement: LockstepPlacement | None = None,
         zenoh: str | None = None) -> dict:
    """One flight's summary; telemetry to the router at `zenoh` (both sides), or none; lockstep threads per
    `placement`.  The companion's messages are kept for the error."""
    scn = load_scenario(str(config))
    port = free_udp_port()
    tele = ["--zenoh-connect", zenoh] if zenoh else ["--no-telemetry"]
    sitl = sitl_command(config, f"udpin:127.0.0.1:{port}", clock=clock,
                        extra=tele + (placement.sitl_args() if placement else []))
    telemetry = scn.settings["telemetry"]
    telemetry = replace(telemetry, connect=(zenoh,)) if zenoh else replace(telemetry, enabled=False)
    options = RunOptions(connect=f"udpout:127.0.0.1:{port}", scenario=scn, duration=duration, log_dir=out,
                         lockstep=clock == "lockstep", pin_cpu=placement.control_cpu if placement else None,
                         busy_poll=placement.busy_poll if placement else False, telemetry=telemetry)
    said = io.StringIO()
    with running(sitl, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), \
            contextlib.redirect_stderr(said):
        result = fly(options)
    if result.outcome is not Outcome.COMPLETED:
        raise RuntimeError(f"the flight failed ({result.outcome.name}, exit {result.exit_code}): "
                           f"{said.getvalue()[-2000:]}")
    return result.metrics


def _header(name: str, args) -> None:
    print(f"# companion bench {name} --repeat {args.repeat}")
    print(f"machine: {platform.machine()} python {platform.python_version()}, {len(_cpus())} cores")


def _cpus():
    return affinity.usable_cpus() or {0}


def bench_lockstep(args) -> int:
    _header("lockstep", args)
    best = lockstep_placement()  # what `companion demo` uses
    placements = []
    if best.busy_poll:
        placements.append(("busy-polling, one CPU each (the demo's placement)", best))
    if best.control_cpu is not None:
        placements.append(("blocking, both main threads on one CPU",
                           LockstepPlacement(best.control_cpu, best.control_cpu, False)))
    placements.append(("blocking, not pinned", None))
    with tempfile.TemporaryDirectory() as tmp:
        for k, (label, placement) in enumerate(placements):
            walls, rates = [], []
            for i in range(args.repeat):
                s = _fly(shipped_config("demo"), Path(tmp) / f"run{k}-{i}", "lockstep", 100.0, placement)
                walls.append(s["wall_time_s"])
                rates.append(s["loop"]["steps"] / s["wall_time_s"])
            print(f"lockstep 100 s at 500 Hz ({label}), telemetry off: wall p50 {_pct(walls, 50):.1f} s, "
                  f"p90 {_pct(walls, 90):.1f} s; real-time factor p50 {100 / _pct(walls, 50):.1f}x; "
                  f"steps/s p50 {_pct(rates, 50):.0f}")
    return 0


@contextlib.contextmanager
def _router():
    """`companion router` on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with running([sys.executable, "-m", "companion.cli", "router", "--listen", endpoint], cwd=ROOT,
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
        time.sleep(1.5)
        yield endpoint


def bench_realtime(args) -> int:
    _header("realtime", args)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _config_at(250.0, Path(tmp))
        with _router() as endpoint:
            for i in range(2 * args.repeat):
                tele = endpoint if i % 2 else None
                s = _fly(cfg, Path(tmp) / f"run{i}", "realtime", 60.0, zenoh=tele)
                lp = s["loop"]
                print(f"real time 60 s at 250 Hz, telemetry {'on (router, both sides)' if tele else 'off'}: "
                      f"{lp['steps']} steps, receive-to-send latency "
                      f"p50 {1e3 * lp['latency_p50_s']:.3f} ms, p90 {1e3 * lp['latency_p90_s']:.3f} ms, "
                      f"p99 {1e3 * lp['latency_p99_s']:.3f} ms, max {1e3 * lp['latency_max_s']:.1f} ms; overruns "
                      f"{lp['overruns']} ({100 * lp['overrun_fraction']:.3f} %), missed periods {lp['missed_periods']}")
    return 0


def bench_demo(args) -> int:
    _header("demo", args)
    totals, flights = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            out = Path(tmp) / f"demo{i}"
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "companion.cli", "demo", "--out", str(out)], cwd=ROOT,
                               capture_output=True, text=True, timeout=600)
            totals.append(time.perf_counter() - t0)
            if r.returncode != 0:
                raise RuntimeError(f"companion demo failed ({r.returncode}): {r.stderr[-2000:]}")
            flights.append(json.loads((out / "summary.json").read_text())["wall_time_s"])
    print(f"companion demo (SITL start, 100 s flight at 500 Hz in lockstep with telemetry, report): total p50 "
          f"{_pct(totals, 50):.1f} s, p90 {_pct(totals, 90):.1f} s; of which the flight p50 {_pct(flights, 50):.1f} s")
    return 0
