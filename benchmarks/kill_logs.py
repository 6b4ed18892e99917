"""How much of a flight's logs a SIGKILL of the companion loses (issue 12: at most 1 s, in every flight).

    .venv/bin/python benchmarks/kill_logs.py [--flights 20] [--seed 12] [--window 1 10] [--config demo]

Each flight: `sitl --clock lockstep --log DIR/sitl` and `companion run --lockstep --log DIR` as child
processes on loopback; once the companion flies (log.csv has a row), it is SIGKILLed after a time drawn
uniformly from `--window` [s of wall clock] (seeded); the SITL is then stopped (SIGTERM: its logs are
complete).  Then, for the companion's log.csv and session.tlog:

* lost on the wall clock: the wall time of the companion's last setpoint (the SITL's tlog stamps what it
  receives) minus that of the setpoint sent with the last row, or of the last tlog record (its own stamp);
* lost in flight time (autopilot seconds): the last setpoint the SITL received minus that of the last row
  (the log's t + the t0 the SITL's tlog shows: the first setpoint after the mode request) or the last
  setpoint in the companion's tlog.  Lockstep runs faster than real time: this is the larger figure.

`companion report` must read every killed run directory (its exit code and warnings are checked).  Prints
one line per flight and the maxima; exit 1 if a figure exceeds 1 s or a report failed.  For
docs/reliability.md; `tests/test_durable.py` runs a bounded version (3 flights).
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.paths import shipped_config  # noqa: E402
from slungload.io.dialect import mavlink, mavutil  # noqa: E402
from slungload.io.ports import free_udp_port  # noqa: E402
from slungload.io.processes import running, sitl_command, stop  # noqa: E402
from slungload.io.tlog import tlog_end  # noqa: E402

LIMIT_S = 1.0
SETPOINTS = ["SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET"]
ENV = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")


def _setpoint_time(m) -> float:
    """A setpoint's autopilot time [s] (the companion stamps it with the step's)."""
    return m.time_usec * 1e-6 if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" else m.time_boot_ms * 1e-3


def _setpoints(path: Path, wanted=SETPOINTS):
    """(autopilot time, wall stamp, message) of the setpoints and mode requests in a complete .tlog, in order."""
    log = mavutil.mavmmaplog(str(path))
    try:
        while (m := log.recv_match(type=[*wanted, "COMMAND_LONG"])) is not None:
            yield (None if m.get_type() == "COMMAND_LONG" else _setpoint_time(m)), m._timestamp, m
    finally:
        log.close()


def _complete_copy(path: Path, tmp: Path) -> Path:
    """The complete records of a .tlog cut short by a kill, as a file of their own (for mavmmaplog)."""
    end = tlog_end(path)
    out = tmp / f"{path.stem}-complete.tlog"
    with open(path, "rb") as src:
        out.write_bytes(src.read(path.stat().st_size - end.cut_bytes))
    return out


def last_row_t(log_csv: Path) -> float | None:
    """The t of the last complete row of a log.csv (None without one)."""
    with open(log_csv, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - 65536))
        lines = fh.read().split(b"\n")
    complete = lines[:-1]  # after the last newline: a row cut short, or nothing
    if len(complete) < 2 and size <= 65536:
        return None  # the header alone
    return float(complete[-1].split(b",", 1)[0])


def measure(run_dir: Path, kill_after: float) -> dict:
    """The losses of one killed run (run_dir: the companion's; run_dir/sitl: the SITL's)."""
    last_ap = last_wall = None
    engaged = False
    stamps = []  # (autopilot time, wall) of the setpoints since the mode request
    for t_ap, wall, m in _setpoints(run_dir / "sitl" / "link0.tlog"):
        if t_ap is None:
            if m.command == mavlink.MAV_CMD_DO_SET_MODE and m.confirmation == 0:
                engaged, stamps = True, []  # the last request (retries have confirmation > 0) engaged the loop
            continue
        if engaged:
            stamps.append((t_ap, wall))
        last_ap, last_wall = t_ap, wall
    t0 = stamps[0][0]
    row_t = last_row_t(run_dir / "log.csv")
    row_ap = t0 + row_t if row_t is not None else t0
    # The setpoint sent with the last row: the one at its autopilot time (ms resolution on the wire).
    row_wall = min(stamps, key=lambda s: abs(s[0] - row_ap))[1]
    end = tlog_end(run_dir / "session.tlog")
    with tempfile.TemporaryDirectory() as tmp:
        mine = [t for t, _, _ in _setpoints(_complete_copy(run_dir / "session.tlog", Path(tmp))) if t is not None]
    return {"kill_after_engage_s": kill_after, "flight_s": last_ap - t0, "rows": row_t,
            "log_lost_wall_s": last_wall - row_wall, "log_lost_flight_s": last_ap - row_ap,
            "tlog_lost_wall_s": last_wall - end.last_s, "tlog_lost_flight_s": last_ap - (mine[-1] if mine else t0),
            "tlog_cut_bytes": end.cut_bytes}


def report_reads(run_dir: Path) -> str | None:
    """None if `companion report` reads the killed run cleanly (exit 0, no traceback), else what it said."""
    r = subprocess.run([sys.executable, "-m", "companion.cli", "report", "--no-animation", str(run_dir)], cwd=ROOT,
                       env=ENV, capture_output=True, text=True, timeout=300)
    if r.returncode != 0 or "Traceback" in r.stderr or "log ends at t =" not in r.stderr:
        return f"exit {r.returncode}: {r.stderr[-1000:]}"
    return None


def wait_rows(proc, log_csv: Path, timeout: float) -> None:
    """Until log.csv holds a row: the control loop flies (its first rows reach the file within a flush)."""
    deadline = time.monotonic() + timeout
    while not (log_csv.exists() and log_csv.read_bytes().count(b"\n") >= 2):
        if proc.poll() is not None:
            raise RuntimeError(f"the companion exited ({proc.returncode}) before flying")
        if time.monotonic() > deadline:
            raise RuntimeError(f"no row in {log_csv} within {timeout} s")
        time.sleep(0.01)


def fly_and_kill(config: str, run_dir: Path, kill_after: float) -> None:
    """One flight killed `kill_after` s (wall clock) after it engaged."""
    if not Path(config).is_file():
        config = str(shipped_config(config))
    port = free_udp_port()
    sitl = sitl_command(config, f"udpin:127.0.0.1:{port}", clock="lockstep", log_dir=run_dir / "sitl",
                        extra=["--no-telemetry"])
    comp_cmd = [sys.executable, "-m", "companion.cli", "run", "--connect", f"udpout:127.0.0.1:{port}", "--config",
                config, "--log", str(run_dir), "--lockstep", "--duration", "1000", "--no-telemetry", "--quiet"]
    with running(sitl, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
        comp = subprocess.Popen(comp_cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_rows(comp, run_dir / "log.csv", 120)
            time.sleep(kill_after)
            comp.send_signal(signal.SIGKILL)
            comp.wait(30)
        finally:
            stop(comp)


def run(flights: int, seed: int, window: tuple[float, float], config: str, out: Path) -> list[dict]:
    rng = random.Random(seed)
    results = []
    for i in range(flights):
        kill_after = rng.uniform(*window)
        run_dir = out / f"flight{i:02d}"
        fly_and_kill(config, run_dir, kill_after)
        r = measure(run_dir, kill_after)
        r["report"] = report_reads(run_dir)
        results.append(r)
        print(f"flight {i:2d}: killed {kill_after:5.2f} s after engaging ({r['flight_s']:6.2f} s of flight); "
              f"lost log.csv {r['log_lost_wall_s']:.3f} s wall / {r['log_lost_flight_s']:.3f} s flight, "
              f"session.tlog {r['tlog_lost_wall_s']:.3f} s / {r['tlog_lost_flight_s']:.3f} s "
              f"(last record cut: {r['tlog_cut_bytes']} bytes); report {'ok' if r['report'] is None else 'FAILED'}",
              flush=True)
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--window", type=float, nargs=2, default=(1.0, 10.0), metavar=("FROM", "TO"),
                    help="the kill comes this long after engaging [s, wall clock], uniformly drawn")
    ap.add_argument("--config", default="demo")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directories here (default: a temporary one)")
    args = ap.parse_args()
    print(f"# benchmarks/kill_logs.py --flights {args.flights} --seed {args.seed} --window {args.window[0]:g} "
          f"{args.window[1]:g} --config {args.config}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp)
        results = run(args.flights, args.seed, tuple(args.window), args.config, out)
    worst = {k: max(r[k] for r in results) for k in ("log_lost_wall_s", "log_lost_flight_s", "tlog_lost_wall_s",
                                                     "tlog_lost_flight_s")}
    failed = sum(r["report"] is not None for r in results)
    print(f"max over {len(results)} flights: log.csv lost {worst['log_lost_wall_s']:.3f} s wall clock, "
          f"{worst['log_lost_flight_s']:.3f} s flight time; session.tlog {worst['tlog_lost_wall_s']:.3f} s, "
          f"{worst['tlog_lost_flight_s']:.3f} s; `companion report` failed on {failed}")
    return 0 if max(worst.values()) <= LIMIT_S and not failed else 1


if __name__ == "__main__":
    sys.exit(main())
