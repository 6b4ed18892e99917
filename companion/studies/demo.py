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
from dataclasses import dataclass
from pathlib import Path

from companion.argtypes import positive_seconds
from slungload.io.config import add_set_argument, write_resolved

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


@dataclass(frozen=True)
class LockstepPlacement:
    """Where the two lockstep main threads run, and whether they busy-poll.

    The SITL's simulation thread and the companion's control thread hand every step to each other.  A
    sleeping thread woken from another CPU costs more than the step itself on this project's virtual
    machines; two threads on one CPU pay a context switch and each other's cache misses instead.  Each on a
    CPU of its own, busy-polling for the other's next message, is the fastest by far (docs/performance.md).
    Everything else (the zenoh router, the telemetry threads) is left to the scheduler.
    """

    sitl_cpu: int | None
    control_cpu: int | None
    busy_poll: bool

    def sitl_args(self) -> list[str]:
        return self._args(self.sitl_cpu)

    def run_args(self) -> list[str]:
        return self._args(self.control_cpu)

    def _args(self, cpu: int | None) -> list[str]:
        """The `--pin-cpu`/`--busy-poll` flags, the same for `sitl` and `companion run`."""
        return ([] if cpu is None else ["--pin-cpu", str(cpu)]) + (["--busy-poll"] if self.busy_poll else [])


def lockstep_placement() -> LockstepPlacement:
    """Two CPUs of this process's set, busy-polling; with one CPU (or no affinity), neither pinned nor busy
    (two busy-pollers on one CPU would each spin through the other's turn)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return LockstepPlacement(None, None, False)
    if len(cpus) < 2:
        return LockstepPlacement(None, None, False)
    return LockstepPlacement(cpus[-2], cpus[-1], True)


def start_sitl(config: Path, port: int, realtime: bool, log_dir: Path, placement: LockstepPlacement | None,
               telemetry: bool = True) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sitl.cli", "--config", str(config), "--mavlink", f"udpin:127.0.0.1:{port}",
           "--clock", "realtime" if realtime else "lockstep", "--log", str(log_dir)]
    if not telemetry:
        cmd.append("--no-telemetry")
    if placement is not None:
        cmd += placement.sitl_args()
    err = open(log_dir.parent / "sitl.stderr.txt", "w")
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)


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
    from companion.ground import report
    from companion import mission as runner
    from companion.studies import simulate
    from companion.config import load as load_scenario
    from companion.metrics import print_key_metrics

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
    router = None if args.no_telemetry else host_router()
    sitl = None
    try:
        sitl = start_sitl(config, port, args.realtime, out / "sitl", placement, telemetry=not args.no_telemetry)
        flight = argparse.Namespace(connect=f"udpout:127.0.0.1:{port}", baud=115200, config=str(config), setpoint=None,
                                    autopilot="auto", arm=False, duration=args.duration, log=str(out),
                                    lockstep=not args.realtime, no_telemetry=args.no_telemetry, overrides=[],
                                    pin_cpu=placement.control_cpu if placement else None,
                                    busy_poll=placement.busy_poll if placement else False)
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
    add_set_argument(d)
    d.set_defaults(func=run)
