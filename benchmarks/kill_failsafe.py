"""When the autopilot's setpoint-loss rule acts after a SIGKILL of the companion (issue 12: at the timeout
+- 10 ms, in every flight).

    .venv/bin/python benchmarks/kill_failsafe.py [--flights 100] [--seed 12] [--window 0.5 5]

Flights alternate between configs/px4.toml (PX4: COM_OF_LOSS_T 1 s, then its COM_OBL_RC_ACT action) and
configs/ardupilot.toml (ArduPilot: GUID_TIMEOUT 3 s, then level and climb rate 0).  Each: the SITL in
lockstep with `--log` and `companion run --lockstep` as child processes on loopback; once the companion flies
(log.csv has a row) it is SIGKILLed after a time drawn uniformly from `--window` [s of wall clock], seeded.

In lockstep the setpoints are the SITL's clock, so a dead companion stops it: the autopilot's time would
never reach the timeout.  A second link (this program) then ticks it the way the tests time the failsafes:
one setpoint the SITL must refuse (SET_ACTUATOR_CONTROL_TARGET of NaN: rejected by PX4, not flown by
ArduPilot) per step, which advances the clock without feeding the stream, as a real autopilot's clock runs
on with nothing arriving.  Measured on the autopilot's clock, from the SITL's status.json (`failsafe`: when
the rule acted, and the last setpoint it accepted, both in autopilot time): acted - (last setpoint +
timeout).  The SITL checks once per lockstep period (4 ms here), so 0 < error <= one period.  Prints one line
per flight and the extremes; exit 1 if any flight is outside +- 10 ms or saw no failsafe.  For
docs/reliability.md; tests/test_reliability.py runs a bounded version (one flight per personality).
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.kill_logs import ENV, wait_rows  # noqa: E402
from companion.paths import shipped_config  # noqa: E402
from sitl.harness import Client  # noqa: E402
from slungload.io.dialect import mavlink  # noqa: E402
from slungload.io.ports import free_udp_port  # noqa: E402
from slungload.io.processes import running, sitl_command, stop  # noqa: E402

LIMIT_S = 0.010
CONFIGS = ("px4", "ardupilot")
AFTER_S = 0.5  # autopilot time ticked past the timeout


def tick(client: Client, span_s: float, timeout: float = 120.0) -> float:
    """Step the lockstep SITL with refused setpoints until its clock has moved `span_s` [s]; its time then."""
    while client.pump():
        client.inbox.clear()  # the streams of the flight, not read until now (and what the socket dropped)
    nan = float("nan")
    t_ms = -1
    until_ms = None  # from the first step's time: what arrives after the drain is current
    deadline = time.monotonic() + timeout
    while until_ms is None or t_ms < until_ms:
        client.send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [nan] * 8))
        while True:  # the step's SYSTEM_TIME (a keep-alive repeats the last one: the time must move)
            if time.monotonic() > deadline:
                raise RuntimeError(f"the SITL did not step {span_s} s (at {t_ms / 1000} s)")
            client.pump(0.05)
            times = [m.time_boot_ms for m in client.inbox if m.get_type() == "SYSTEM_TIME"]
            client.inbox.clear()
            if times and max(times) > t_ms:
                t_ms = max(times)
                until_ms = t_ms + span_s * 1000 if until_ms is None else until_ms
                break
    return t_ms / 1000


def fly_and_kill(name: str, run_dir: Path, kill_after: float) -> dict:
    """One flight of configs/`name`.toml, the companion killed `kill_after` s (wall clock) into it."""
    config = str(shipped_config(name))
    port = free_udp_port()
    with Client("udpin:127.0.0.1:0") as ticker:
        sitl = sitl_command(config, f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{ticker.port}", clock="lockstep",
                            log_dir=run_dir / "sitl", extra=["--no-telemetry"])
        comp_cmd = [sys.executable, "-m", "companion.cli", "run", "--connect", f"udpout:127.0.0.1:{port}",
                    "--config", config, "--log", str(run_dir), "--lockstep", "--duration", "1000", "--no-telemetry",
                    "--quiet"]
        with running(sitl, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
            comp = subprocess.Popen(comp_cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
            try:
                wait_rows(comp, run_dir / "log.csv", 120)
                time.sleep(kill_after)
                comp.send_signal(signal.SIGKILL)
                comp.wait(30)
            finally:
                stop(comp)
            # Whatever the companion sent before it died has arrived; the clock stands at its last setpoint.
            time.sleep(0.2)
            tick(ticker, (3.0 if name == "ardupilot" else 1.0) + AFTER_S)
    status = json.loads((run_dir / "sitl" / "status.json").read_text())
    rec = status.get("failsafe")
    out = {"config": name, "kill_after_s": kill_after, "flight_s": status["t_boot"], "failsafe": rec}
    if rec is not None:
        out["error_s"] = rec["at"] - (rec["since"] + rec["timeout"])
    return out


def run(flights: int, seed: int, window: tuple[float, float], out: Path) -> list[dict]:
    rng = random.Random(seed)
    results = []
    for i in range(flights):
        name = CONFIGS[i % len(CONFIGS)]
        kill_after = rng.uniform(*window)
        r = fly_and_kill(name, out / f"flight{i:03d}", kill_after)
        results.append(r)
        rec = r["failsafe"]
        what = "no failsafe" if rec is None else \
            f"{rec['what']} at {rec['at']:.3f} s, last setpoint {rec['since']:.3f} s + {rec['timeout']:g} s: " \
            f"error {r['error_s'] * 1000:+.1f} ms"
        print(f"flight {i:3d} {name:9s}: killed {kill_after:4.2f} s into the flight; {what}", flush=True)
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=100)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--window", type=float, nargs=2, default=(0.5, 5.0), metavar=("FROM", "TO"),
                    help="the kill comes this long after the first row of log.csv [s, wall clock], uniformly drawn")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directories here (default: a temporary one)")
    args = ap.parse_args()
    print(f"# benchmarks/kill_failsafe.py --flights {args.flights} --seed {args.seed} --window {args.window[0]:g} "
          f"{args.window[1]:g}")
    with tempfile.TemporaryDirectory() as tmp:
        results = run(args.flights, args.seed, tuple(args.window), Path(args.keep) if args.keep else Path(tmp))
    errors = [r["error_s"] for r in results if r["failsafe"] is not None]
    missing = len(results) - len(errors)
    for name in CONFIGS:
        e = [r["error_s"] for r in results if r["config"] == name and r["failsafe"] is not None]
        if e:
            print(f"{name}: {len(e)} flights, error {min(e) * 1000:+.1f} .. {max(e) * 1000:+.1f} ms")
    print(f"all {len(results)}: within +-{LIMIT_S * 1000:g} ms: {sum(abs(e) <= LIMIT_S for e in errors)}; "
          f"no failsafe: {missing}")
    return 0 if not missing and all(abs(e) <= LIMIT_S for e in errors) else 1


if __name__ == "__main__":
    sys.exit(main())
