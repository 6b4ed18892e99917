"""`companion demo`: the whole product on one machine, in one command.

Starts the SITL as a child process on loopback, flies the paper's scenario
(configs/demo.toml: the improved controller at 500 Hz, the vehicle starting
on the reference) through the whole MAVLink path, in lockstep by default (fast
and deterministic) or in real time, writes the flight directory and its
report (figures and animation), and prints the key metrics next to the
offline simulator's.  Its children are stopped on every exit path.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from slungload.errors import CompanionError

from companion.argtypes import positive_seconds
from companion.paths import shipped_config

SITL_START_TIMEOUT_S = 20.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """Terminate a child by its pid, then kill it if it does not go."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


def lockstep_cpus() -> tuple[int | None, set]:
    """(the CPU for the SITL's and the companion's main threads in lockstep, the CPUs for everything else).

    The two main threads hand every step to each other: on one CPU a hand-over is a context switch, across
    CPUs a wake-up of the other one, which on this project's virtual machines costs more than the step
    itself (docs/performance.md).  Everything else (the zenoh router, the telemetry threads) goes to the other
    CPUs so it does not preempt them.  (None, all) where affinity is not available or there is one CPU.
    """
    try:
        cpus = os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return None, set()
    if len(cpus) < 2:
        return None, cpus
    main = max(cpus)
    return main, cpus - {main}


def start_sitl(config: Path, port: int, realtime: bool, log_dir: Path, cpu: int | None,
               telemetry: bool = True, others: set | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sitl.cli", "--config", str(config), "--mavlink", f"udpin:127.0.0.1:{port}",
           "--clock", "realtime" if realtime else "lockstep", "--log", str(log_dir)]
    if not telemetry:
        cmd.append("--no-telemetry")
    if cpu is not None:
        cmd += ["--pin-cpu", str(cpu)]
    err = open(log_dir.parent / "sitl.stderr.txt", "w")
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)


def host_router():
    """A zenoh router on the default telemetry endpoint, in this process; None if one already listens there."""
    import zenoh

    from slungload.telemetry import DEFAULT_ENDPOINT, zenoh_config

    try:
        session = zenoh.open(zenoh_config("router", listen=(DEFAULT_ENDPOINT,)))
    except zenoh.ZError:
        print(f"companion demo: {DEFAULT_ENDPOINT} is taken (a router already runs?): publishing to it",
              file=sys.stderr)
        return None
    print(f"companion demo: zenoh router on {DEFAULT_ENDPOINT}; watch with `companion monitor`", file=sys.stderr)
    return session


def run(args) -> int:
    from companion import report, runner, simulate
    from companion.cli import load_scenario, print_key_metrics

    config = Path(args.config) if args.config else shipped_config("demo")
    scn = load_scenario(str(config))  # fail on a bad config before starting anything
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sitl").mkdir(exist_ok=True)
    port = free_udp_port()
    t0 = time.perf_counter()
    # Compile (or load) the shared numeric kernels here first: two processes writing numba's cache for the
    # same functions at once can corrupt it.
    simulate.run(scn, duration=0.01)
    cpu, others = (None, set()) if args.realtime else lockstep_cpus()
    if cpu is not None:
        os.sched_setaffinity(0, others)  # this process and the threads it starts: the control thread moves to `cpu`
    router = None if args.no_telemetry else host_router()
    sitl = None
    try:
        sitl = start_sitl(config, port, args.realtime, out / "sitl", cpu, telemetry=not args.no_telemetry,
                          others=others)
        flight = argparse.Namespace(connect=f"udpout:127.0.0.1:{port}", baud=115200, config=str(config), setpoint=None,
                                    autopilot="auto", arm=False, duration=args.duration, log=str(out),
                                    lockstep=not args.realtime, pin_cpu=cpu, no_telemetry=args.no_telemetry)
        code = runner.run(flight)
    finally:
        if sitl is not None:
            stop(sitl)
        if router is not None:
            router.close()
    if code != 0:
        print(f"companion demo: the flight failed (exit {code}); see {out}/summary.json and "
              f"{out}/sitl.stderr.txt", file=sys.stderr)
        return code
    t_flight = time.perf_counter() - t0
    report.render(out)
    import json

    flown = json.loads((out / "summary.json").read_text())
    offline = simulate.run(scn, duration=args.duration or scn.duration).summary
    print(f"\nflown through MAVLink ({'real time' if args.realtime else 'lockstep'}, {scn.controller.rate_hz:g} Hz, "
          f"{flown['setpoint']} setpoints, {flown['autopilot']} SITL):")
    print_key_metrics(flown)
    print("offline simulator, same scenario:")
    print_key_metrics({k: v for k, v in offline.items() if k not in ("wall_time_s", "real_time_factor")})
    loop = flown["loop"] or {}
    if loop.get("latency_p50_s") is not None:
        print(f"loop: {loop['steps']} steps, receive-to-send latency p50 {1e3 * loop['latency_p50_s']:.3f} ms, "
              f"p90 {1e3 * loop['latency_p90_s']:.3f} ms, overruns {loop['overruns']}")
    print(f"\ndemo took {time.perf_counter() - t0:.1f} s (flight {t_flight:.1f} s); figures in {out}/figures/, "
          f"animation {out}/animation.gif, log {out}/log.csv, MAVLink session {out}/session.tlog")
    return 0


def add_parser(sub) -> None:
    d = sub.add_parser("demo", help="start the SITL, fly the paper scenario over MAVLink, write the report")
    d.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    d.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    d.add_argument("--duration", type=positive_seconds, help="flight length [s] (default: the scenario's, 100 s)")
    d.add_argument("--no-telemetry", action="store_true", help="no zenoh router, no telemetry")
    d.add_argument("--config", help=argparse.SUPPRESS)  # another scenario, for development
    d.set_defaults(func=run)
