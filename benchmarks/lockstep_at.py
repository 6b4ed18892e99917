"""The lockstep demo's time per step at given commits: where the per-step cost came from.

    .venv/bin/python benchmarks/lockstep_at.py COMMIT [COMMIT ...] [--seconds 30] [--repeat 2]

For each commit, a temporary git worktree of it (removed afterwards) flies configs/demo.toml in lockstep at
500 Hz, busy-polling, the SITL on CPU 0 and `companion run` on CPU 1 (the demo's placement on two free
CPUs), telemetry off, after one untimed flight that fills numba's cache; it prints the flight's wall time
per step (summary.json's wall_time_s over its steps).  Both processes are the commit's own code; the
interpreter and packages are this one's.  The command line is the one every commit since 2026-12-12 takes.
Timings are for docs/performance.md, never for tests.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from slungload.io.ports import free_udp_port  # noqa: E402
from slungload.io.processes import stop  # noqa: E402


def fly(tree: Path, seconds: float, out: Path) -> float:
    """One flight in `tree`: wall time per step [us]."""
    port = free_udp_port()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--config", "configs/demo.toml", "--mavlink",
                             f"udpin:127.0.0.1:{port}", "--clock", "lockstep", "--no-telemetry", "--pin-cpu", "0",
                             "--busy-poll"], cwd=tree, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        shutil.rmtree(out, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "companion.cli", "run", "--connect", f"udpout:127.0.0.1:{port}",
                        "--config", "configs/demo.toml", "--log", str(out), "--duration", str(seconds), "--lockstep",
                        "--no-telemetry", "--pin-cpu", "1", "--busy-poll"], cwd=tree, env=env, check=True,
                       capture_output=True, timeout=120 + 10 * seconds)
    finally:
        stop(sitl)
    s = json.loads((out / "summary.json").read_text())
    return 1e6 * s["wall_time_s"] / s["loop"]["steps"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("commits", nargs="+")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for commit in args.commits:
            tree = Path(tmp, "tree")
            subprocess.run(["git", "worktree", "add", "--detach", "-f", str(tree), commit], cwd=ROOT, check=True,
                           capture_output=True)
            try:
                when = subprocess.run(["git", "log", "-1", "--format=%h %ad", "--date=format:%Y-%m-%d %H:%M"],
                                      cwd=tree, check=True, capture_output=True, text=True).stdout.strip()
                fly(tree, 2.0, Path(tmp, "warm"))  # numba compiles into the worktree's cache
                per_step = [fly(tree, args.seconds, Path(tmp, "run")) for _ in range(args.repeat)]
                print(f"{when}  us per step: {', '.join(f'{v:.1f}' for v in per_step)}", flush=True)
            finally:
                subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)


if __name__ == "__main__":
    main()
