"""`companion run`: fly a scenario against an autopilot (the SITL, or a real one over a serial link).

`fly(RunOptions) -> FlightResult` is the mission, the verbs of `companion.mavlink.flight.Flight` in the
order pymavlink's guided_flight example reads: connect, wait until ready, arm and take off (from the
ground), engage, fly the scenario, leave.  `companion demo` and `companion bench` call it too; the CLI only
maps its arguments onto `RunOptions`.

This module imports only the standard library at load time (`companion run --help` starts at once); `fly`
imports the flight runtime (numpy, pymavlink, the controllers).

Exit codes (`Outcome`; docs/mavlink.md): 0 flown and left as configured; 1 error; 2 bad arguments or config
(also a link budget that does not fit); 3 autopilot link lost; 4 the autopilot refused (arming, mode); 5 a
wait timed out; 6-12 the flight watchdog's verdicts (crashed, the autopilot's failsafe, taken over, setpoints
ignored, implausible state, clock anomaly, degraded loop or link); 130 interrupted (Ctrl-C or SIGTERM; the
vehicle is left safe first).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from companion.outcome import Outcome

if TYPE_CHECKING:
    from collections.abc import Callable

    from companion.config import Scenario
    from companion.mavlink.flight import Flight
    from slungload.io.telemetry import TelemetryConfig

DEFAULT_BAUD = 921600


@dataclass(frozen=True)
class RunOptions:
    """Everything a flight takes besides the scenario's own settings (`[mavlink]`, `[mission]`)."""

    connect: str  # the autopilot's endpoint (slungload.io.link): udpout:127.0.0.1:14540, a serial device...
    scenario: Scenario  # the loaded config (companion.config.load)
    setpoint: str | None = None  # actuator | rates | attitude; None: `mavlink.setpoint`
    autopilot: str = "auto"  # auto | px4 | ardupilot: what the heartbeat must say
    arm: bool = False  # arm and take off when the vehicle is on the ground
    duration: float | None = None  # [s]; None: `mission.duration_s`, else `simulation.duration`
    log_dir: Path | None = None  # the run directory; None: runs/NAME-TIMESTAMP
    lockstep: bool = False  # the autopilot is the SITL in lockstep: keep its clock running in every wait
    busy_poll: bool = False  # lockstep only: spin briefly for the next state set instead of blocking
    pin_cpu: int | None = None  # run the control thread on this CPU
    baud: int = DEFAULT_BAUD  # serial links
    telemetry: TelemetryConfig | None = None  # None: the scenario's `[telemetry]`
    # Called with the `Flight` on every pump while the scenario is flown (companion.progress.FlightProgress).
    progress: Callable[[Flight], None] | None = None
    # MAVLink 2 signing key (slungload.io.keyfile): every frame signed, an autopilot that does not sign refused.
    signing_key: bytes | None = field(default=None, repr=False)


@dataclass(frozen=True)
class FlightPaths:
    """What a flight wrote into its run directory."""

    run_dir: Path
    log: Path  # log.csv
    summary: Path  # summary.json
    tlog: Path  # session.tlog

    @classmethod
    def of(cls, run_dir: Path) -> FlightPaths:
        return cls(run_dir, run_dir / "log.csv", run_dir / "summary.json", run_dir / "session.tlog")


@dataclass(frozen=True)
class FlightResult:
    outcome: Outcome
    reason: str | None  # what ended the flight, unless it was completed
    left_vehicle: str | None  # e.g. "switched to LOITER"
    metrics: dict  # summary.json's content (NaN where the file has null)
    paths: FlightPaths

    @property
    def exit_code(self) -> int:
        return self.outcome.exit_code


def fly(options: RunOptions) -> FlightResult:
    """Fly `options.scenario` against the autopilot at `options.connect` and leave the vehicle safe.

    Raises `CompanionError` when the options cannot be flown (nothing is opened or written then); once the
    link is open every way a flight ends is a `FlightResult`, with the run directory written.
    """
    from companion.mavlink.flight import Flight

    flight = Flight(options)
    with flight.opened():  # every exit: hold or land an engaged vehicle, close streams and link, write the logs
        flight.connect()
        flight.wait_ready()
        if flight.on_ground():
            flight.arm()
            flight.take_off()
        flight.engage()
        flight.fly_scenario()
        flight.leave()
    return FlightResult(Outcome(flight.exit_code), flight.outcome.get("reason"), flight.left, flight.summary,
                        FlightPaths.of(flight.out))


def cmd_run(args) -> int:
    """`companion run`: the arguments as `RunOptions`, flown."""
    from companion.config import load as load_scenario
    from companion.progress import FlightProgress
    from slungload.io import keyfile, telemetry

    key = keyfile.key_from_arguments(args)
    scn = load_scenario(args.config, overrides=args.overrides)
    progress = FlightProgress("run", args.progress)
    options = RunOptions(connect=args.connect, scenario=scn, setpoint=args.setpoint, autopilot=args.autopilot,
                         arm=args.arm, duration=args.duration, log_dir=Path(args.log) if args.log else None,
                         lockstep=args.lockstep, busy_poll=args.busy_poll, pin_cpu=args.pin_cpu, baud=args.baud,
                         telemetry=telemetry.apply_arguments(scn.settings["telemetry"], args), progress=progress,
                         signing_key=key)
    try:
        flown = fly(options)
    finally:
        progress.close()
    print_flight_end(flown)
    return flown.exit_code


def print_flight_end(flown: FlightResult) -> None:
    """How the flight ended, its key metrics (as far as it flew) and where its run directory is (stdout)."""
    import sys

    from companion.metrics import print_key_metrics
    from companion.progress import flight_warnings

    s = flown.metrics
    for warning in flight_warnings(s):
        print(f"companion: warning during the flight: {warning}", file=sys.stderr)
    ended = flown.outcome.name.lower() + (f": {flown.reason}" if flown.reason else "")
    print(f"\nflight {ended}; flown {s.get('flight_s', 0.0):.2f} s" +
          (f", vehicle {flown.left_vehicle}" if flown.left_vehicle else ""))
    if s.get("samples"):
        print_key_metrics(s)
    print(f"run directory: {flown.paths.run_dir}")


def add_parser(sub) -> None:
    from companion import progress
    from companion.argtypes import positive_seconds
    from slungload.contract import SETPOINTS
    from slungload.io import affinity, keyfile, telemetry
    from slungload.io.config import add_set_argument

    r = sub.add_parser("run", help="fly a scenario over MAVLink (the SITL or a real autopilot)")
    r.add_argument("--connect", required=True, help="endpoint: udpout:127.0.0.1:14540, tcp:127.0.0.1:5760, "
                                                    "udpin:127.0.0.1:14550, or a serial device")
    r.add_argument("--baud", type=int, default=DEFAULT_BAUD, help=f"serial baud rate (default {DEFAULT_BAUD})")
    r.add_argument("--config", required=True, help="scenario: a shipped name (paper, demo, ...) or a TOML file")
    add_set_argument(r)
    r.add_argument("--setpoint", choices=SETPOINTS, help="override mavlink.setpoint")
    r.add_argument("--autopilot", choices=("auto", "px4", "ardupilot"), default="auto")
    r.add_argument("--arm", action="store_true", help="arm and take off when the vehicle is on the ground")
    r.add_argument("--duration", type=positive_seconds, help="flight length [s] (default mission.duration_s or simulation.duration)")
    r.add_argument("--log", help="run directory (default runs/NAME-TIMESTAMP)")
    r.add_argument("--lockstep", action="store_true",
                   help="the autopilot is the SITL in lockstep: keep its clock running during every wait")
    keyfile.add_arguments(r, "the companion")
    affinity.add_arguments(r, "control thread", "the next state set")
    progress.add_argument(r)
    telemetry.add_arguments(r)
    r.set_defaults(func=cmd_run)
