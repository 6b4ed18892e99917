"""A long lockstep flight and the resident memory of both processes (issue 12: growth under 5 % in 1 h).

    .venv/bin/python benchmarks/soak.py --hours 1 [--config px4] [--every 10]

One flight of `--hours` of flight time (autopilot time: lockstep runs at whatever speed the machine
allows), configs/`--config`.toml: `sitl --clock lockstep --log` and `companion run --lockstep --log` as
child processes on loopback, logs streamed to disk as in any flight.  Every `--every` s of wall clock the
resident set (VmRSS, /proc) of each process is sampled with the SITL's clock (its status is not read
during the flight: the autopilot time of a sample is the companion's last log.csv row, whose t is flight
time).  After the warm-up (the first `--warmup` of the samples: caches, the reference table, the queues
filling to their bound), growth = (median of the last tenth of the samples - median of the first tenth)
/ the first, per process; the Theil-Sen slope of RSS against flight time says whether it grows linearly.
Prints the samples and the figures; exit 1 if a process grew 5 % or more, or the flight did not complete.
For docs/reliability.md.  `retained` is the bounded version tests/test_reliability.py runs: the companion
in the test's process, its Python memory (tracemalloc) after N and 2N control steps of a lockstep flight.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.kill_logs import ENV, last_row_t, wait_rows  # noqa: E402
from companion.paths import shipped_config  # noqa: E402
from slungload.io.ports import free_udp_port  # noqa: E402
from slungload.io.processes import running, sitl_command, stop  # noqa: E402

LIMIT = 0.05


def rss_bytes(pid: int) -> int | None:
    """The resident set of process `pid` [bytes]; None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def growth(samples: list[tuple[float, int]], warmup: float) -> dict:
    """Growth figures of (flight time [s], rss [bytes]) samples after the first `warmup` fraction of them."""
    from scipy.stats import theilslopes

    kept = samples[int(len(samples) * warmup):]
    tenth = max(1, len(kept) // 10)
    first = statistics.median(r for _, r in kept[:tenth])
    last = statistics.median(r for _, r in kept[-tenth:])
    t = [s[0] for s in kept]
    slope = theilslopes([s[1] for s in kept], t)[0] if len(kept) >= 3 and t[-1] > t[0] else 0.0
    return {"first_mb": first / 1e6, "last_mb": last / 1e6, "growth": (last - first) / first,
            "slope_per_hour": slope * 3600.0 / first, "slope_bytes_per_s": slope, "samples": len(kept)}


def retained(config: str, run_dir: Path, warmup_steps: int, n_steps: int, top: bool = False) -> dict:
    """The Python memory the companion holds as a lockstep flight goes on: configs/`config`.toml flown with
    the companion in this process (the SITL a child), tracemalloc started after `warmup_steps` control steps
    (caches, tables, the bounded windows and queues filled), read after `n_steps` and 2 `n_steps` more, the
    log writers' queues written out first (what they hold is at most a flush interval of the flight, not
    growth).  {"steps": (at each reading), "bytes": (traced then), "per_step": growth between the last two /
    steps, with `top` "top": the 5 biggest growths between them by traceback (slower)}."""
    import dataclasses
    import gc
    import os
    import tracemalloc

    from companion.config import load as load_scenario
    from companion.mission import RunOptions, fly

    os.environ["MAVLINK20"] = "1"
    cfg = str(shipped_config(config))
    scn = load_scenario(cfg)
    rate = scn.build_controller().rate_hz
    port = free_udp_port()
    marks = []

    def reading(flight) -> None:
        loop = flight.loop
        due = warmup_steps + len(marks) * n_steps
        if loop is None or len(marks) == 3 or loop.stats.steps < due:
            return
        flight.log.out.flush()
        flight.tlog.flush()
        gc.collect()
        if not marks:
            tracemalloc.start(8 if top else 1)
        marks.append((loop.stats.steps, tracemalloc.get_traced_memory()[0], tracemalloc.take_snapshot() if top else None))

    sitl = sitl_command(cfg, f"udpin:127.0.0.1:{port}", clock="lockstep", log_dir=run_dir / "sitl",
                        extra=["--no-telemetry"])
    options = RunOptions(connect=f"udpout:127.0.0.1:{port}", scenario=scn, lockstep=True, log_dir=run_dir,
                         duration=(warmup_steps + 2 * n_steps) / rate + 1.0, progress=reading,
                         telemetry=dataclasses.replace(scn.settings["telemetry"], enabled=False))
    try:
        with running(sitl, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
            flown = fly(options)
    finally:
        tracemalloc.stop()
    if len(marks) < 3:
        return {"outcome": flown.outcome.name, "reason": flown.reason, "steps": [m[0] for m in marks]}
    (_, _, _), (s1, b1, snap1), (s2, b2, snap2) = marks
    out = {"outcome": flown.outcome.name, "reason": flown.reason, "steps": [m[0] for m in marks],
           "bytes": [m[1] for m in marks], "per_step": (b2 - b1) / (s2 - s1)}
    if top:
        out["top"] = [f"{d.size_diff:+d} B: " + " < ".join(f"{f.filename.rsplit('/', 1)[-1]}:{f.lineno}"
                                                          for f in d.traceback)
                      for d in snap2.compare_to(snap1, "traceback")[:5]]
    return out


def soak(seconds: float, config: str, every: float, run_dir: Path, warmup: float = 0.1, echo=print) -> dict:
    """One flight of `seconds` of flight time, sampled every `every` s of wall clock; the figures."""
    cfg = str(shipped_config(config))
    port = free_udp_port()
    sitl = sitl_command(cfg, f"udpin:127.0.0.1:{port}", clock="lockstep", log_dir=run_dir / "sitl",
                        extra=["--no-telemetry"])
    comp_cmd = [sys.executable, "-m", "companion.cli", "run", "--connect", f"udpout:127.0.0.1:{port}", "--config",
                cfg, "--log", str(run_dir), "--lockstep", "--duration", f"{seconds:g}", "--no-telemetry", "--quiet"]
    samples = {"sitl": [], "companion": []}
    start = time.monotonic()
    with running(sitl, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) as sp:
        comp = subprocess.Popen(comp_cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        try:
            wait_rows(comp, run_dir / "log.csv", 300)
            while comp.poll() is None:
                time.sleep(every)
                t = last_row_t(run_dir / "log.csv")
                pair = rss_bytes(sp.pid), rss_bytes(comp.pid)
                if t is None or None in pair:
                    continue
                if t >= seconds - 1.0:
                    break  # the flight is over: what follows (the summary, the report) is not the flight's
                samples["sitl"].append((t, pair[0]))
                samples["companion"].append((t, pair[1]))
                echo(f"  wall {time.monotonic() - start:7.0f} s  flight {t:8.1f} s  rss sitl {pair[0] / 1e6:7.1f} MB  "
                     f"companion {pair[1] / 1e6:7.1f} MB")
            comp.wait()
            err = comp.stderr.read()
        finally:
            stop(comp)
    out = {"code": comp.returncode, "stderr": err[-2000:], "wall_s": time.monotonic() - start,
           "flight_s": last_row_t(run_dir / "log.csv"), "samples": samples}
    for name, s in samples.items():
        out[name] = growth(s, warmup) if len(s) >= 2 else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0, help="flight time [h]")
    ap.add_argument("--config", default="px4")
    ap.add_argument("--every", type=float, default=10.0, help="sampling period [s, wall clock]")
    ap.add_argument("--warmup", type=float, default=0.1, help="fraction of the samples left out at the start")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directory here (default: a temporary one)")
    args = ap.parse_args()
    print(f"# benchmarks/soak.py --hours {args.hours:g} --config {args.config} --every {args.every:g}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        r = soak(args.hours * 3600.0, args.config, args.every, Path(args.keep) if args.keep else Path(tmp),
                 args.warmup, echo=lambda s: print(s, flush=True))
    print(f"companion exit {r['code']}; {r['flight_s']} s of flight in {r['wall_s']:.0f} s of wall clock")
    bad = r["code"] != 0
    for name in ("sitl", "companion"):
        g = r[name]
        if g is None:
            print(f"{name}: no samples")
            bad = True
            continue
        print(f"{name}: {g['first_mb']:.1f} MB after warm-up, {g['last_mb']:.1f} MB at the end: growth "
              f"{g['growth'] * 100:+.2f} % (Theil-Sen slope {g['slope_per_hour'] * 100:+.2f} %/h, {g['samples']} "
              f"samples)")
        bad |= g["growth"] >= LIMIT
        print(f"{name}: slope {g['slope_bytes_per_s'] * 3600 / 1e6:+.2f} MB an hour of flight")
    if r["code"] != 0:
        print(r["stderr"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
