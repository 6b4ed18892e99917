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
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def sitl_child(config: Path, port: int, realtime: bool, log_dir: Path, placement, telemetry: bool = True):
    """The SITL on udpin:127.0.0.1:`port`, its stderr in sitl.stderr.txt next to `log_dir`; stopped on every exit."""
    from slungload.io.processes import running, sitl_command

    extra = ([] if telemetry else ["--no-telemetry"]) + (placement.sitl_args() if placement is not None else [])
    cmd = sitl_command(config, f"udpin:127.0.0.1:{port}", clock="realtime" if realtime else "lockstep",
                       log_dir=log_dir, extra=extra)
    with open(log_dir.parent / "sitl.stderr.txt", "w") as err, running(cmd, stdout=subprocess.DEVNULL, stderr=err):
        yield


def host_router():
    """A zenoh router on the default telemetry endpoint, in this process; None if one already listens there."""
    import zenoh

    from slungload.io.telemetry import DEFAULT_ENDPOINT, zenoh_config

    try:
        session = zenoh.open(zenoh_config("router", listen=(DEFAULT_ENDPOINT,)))
    except zenoh.ZError:
        print(f"companion demo: {DEFAULT_ENDPOINT} is taken (a router already runs?): publishing to it",
              file=sys.stderr)
        return None
    print(f"companion demo: zenoh router on {DEFAULT_ENDPOINT}; watch with `companion monitor`", file=sys.stderr)
    return session


def run(args) -> int:
    from dataclasses import replace

    from companion.config import load as load_scenario
    from companion.ground import report
    from companion.metrics import print_key_metrics
    from companion.mission import Outcome, RunOptions, fly
    from companion.studies import simulate
    from slungload.io.config import write_resolved
    from slungload.io.ports import free_udp_port
    from slungload.io.processes import lockstep_placement

    config = write_resolved(args.config or "demo", args.overrides, Path(args.out) / "scenario.toml")  # both sides fly it
    scn = load_scenario(str(config))  # fail on a bad config before starting anything
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sitl").mkdir(exist_ok=True)
    port = free_udp_port()
    t0 = time.perf_counter()
    # Compile (or load) the shared numeric kernels here first: two processes writing numba's cache for the
    # same functions at once can corrupt it.
    simulate.run(scn, duration=0.01)
    placement = None if args.realtime else lockstep_placement()
    options = RunOptions(connect=f"udpout:127.0.0.1:{port}", scenario=scn, duration=args.duration, log_dir=out,
                         lockstep=not args.realtime, pin_cpu=placement.control_cpu if placement else None,
                         busy_poll=placement.busy_poll if placement else False,
                         telemetry=replace(scn.settings["telemetry"], enabled=False) if args.no_telemetry else None)
    router = None if args.no_telemetry else host_router()
    try:
        with sitl_child(config, port, args.realtime, out / "sitl", placement, telemetry=not args.no_telemetry):
            flown = fly(options)
    finally:
        if router is not None:
            router.close()
    if flown.outcome is not Outcome.COMPLETED:
        print(f"companion demo: the flight failed (exit {flown.exit_code}); see {flown.paths.summary} and "
              f"{out}/sitl.stderr.txt", file=sys.stderr)
        return flown.exit_code
    t_flight = time.perf_counter() - t0
    report.render(out)
    offline = simulate.run(scn, duration=args.duration or scn.duration).summary
    s = flown.metrics
    print(f"\nflown through MAVLink ({'real time' if args.realtime else 'lockstep'}, {scn.controller.rate_hz:g} Hz, "
          f"{s['setpoint']} setpoints, {s['autopilot']} SITL):")
    print_key_metrics(s)
    print("offline simulator, same scenario:")
    print_key_metrics({k: v for k, v in offline.items() if k not in ("wall_time_s", "real_time_factor")})
    loop = s["loop"] or {}
    if loop.get("latency_p50_s") is not None:
        print(f"loop: {loop['steps']} steps, receive-to-send latency p50 {1e3 * loop['latency_p50_s']:.3f} ms, "
              f"p90 {1e3 * loop['latency_p90_s']:.3f} ms, overruns {loop['overruns']}")
    print(f"\ndemo took {time.perf_counter() - t0:.1f} s (flight {t_flight:.1f} s); figures in {out}/figures/, "
          f"animation {out}/animation.gif, log {flown.paths.log}, MAVLink session {flown.paths.tlog}")
    return 0


def add_parser(sub) -> None:
    from companion.argtypes import positive_seconds
    from slungload.io.config import add_set_argument

    d = sub.add_parser("demo", help="start the SITL, fly the paper scenario over MAVLink, write the report")
    d.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    d.add_argument("--realtime", action="store_true", help="real time instead of lockstep")
    d.add_argument("--duration", type=positive_seconds, help="flight length [s] (default: the scenario's, 100 s)")
    d.add_argument("--no-telemetry", action="store_true", help="no zenoh router, no telemetry")
    d.add_argument("--config", help=argparse.SUPPRESS)  # another scenario, for development
    add_set_argument(d)
    d.set_defaults(func=run)
