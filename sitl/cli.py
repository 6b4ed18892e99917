"""`sitl`: run the autopilot stand-in on a scenario config (docs/sitl.md).

    sitl --config paper|path/to/scenario.toml --mavlink udpout:127.0.0.1:14540 [--mavlink tcpin:127.0.0.1:5760 ...]
         [--set KEY=VALUE ...] [--baud N] [--personality px4|ardupilot] [--clock lockstep|realtime] [--speed X]
         [--rate HZ] [--sysid N] [--log DIR] [--allow-remote] [--signing-key FILE | --signing-passphrase-file FILE]

Link faults (docs/sitl.md, "Fault injection") are config keys: ``--set sitl.faults.down.loss=0.02``.

Expected failures (bad config, bad endpoint, port in use) print one line and
exit non-zero (2 for bad input, 1 for the rest); never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from slungload.io import affinity, keyfile, telemetry
from slungload.io.config import add_set_argument
from slungload.errors import CompanionError, ConfigError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sitl", description="Pure-Python SITL of a slung-load quadrotor that "
                                 "speaks MAVLink 2 like PX4 or ArduPilot.")
    ap.add_argument("--config", required=True, help="scenario: a shipped name (paper, demo, ...) or a TOML file; "
                    "the whole file is validated, [sitl] configures this program")
    add_set_argument(ap)
    ap.add_argument("--mavlink", action="append", required=True, metavar="ENDPOINT",
                    help="udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT or a serial device; "
                         "repeat for several links")
    ap.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    ap.add_argument("--personality", choices=("px4", "ardupilot"), help="override sitl.personality (same as "
                    "--set sitl.personality=...)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--speed", type=float, help="real-time speed factor (realtime clock only; default 1)")
    ap.add_argument("--rate", type=float, metavar="HZ",
                    help="lockstep/controller rate; default sitl.lockstep_rate_hz, else controller.rate_hz")
    ap.add_argument("--sysid", type=int, help="MAVLink system id (default [sitl].sysid, 1)")
    ap.add_argument("--log", metavar="DIR", help="write truth.csv, link<i>.tlog, events.txt, status.json")
    ap.add_argument("--allow-remote", action="store_true",
                    help="allow endpoints beyond loopback (off: only 127.0.0.0/8 and localhost)")
    keyfile.add_arguments(ap, "the SITL")
    affinity.add_arguments(ap, "simulation thread", "the next setpoint")
    telemetry.add_arguments(ap)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from slungload.jit import slow_path_notice

    if (notice := slow_path_notice()) is not None:
        print(f"sitl: {notice}", file=sys.stderr)
    try:
        return _run(args)
    except CompanionError as exc:
        print(f"sitl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


def _run(args) -> int:
    from slungload.io.schema import check_rate
    from sitl import config
    from sitl.server import Server

    overrides = [*args.overrides, *([("sitl.personality", args.personality)] if args.personality else [])]
    cfg = config.load(args.config, overrides)
    s = cfg.settings
    if args.sysid is not None:
        if not 1 <= args.sysid <= 255:
            raise ConfigError("--sysid", f"must be in 1..255, got {args.sysid}")
        s.sysid = args.sysid
    rate = s.lockstep_rate_hz
    if args.rate is not None:
        if not (args.rate > 0 and args.rate < float("inf")):
            raise ConfigError("--rate", f"must be positive, got {args.rate}")
        rate = args.rate
    check_rate(rate, cfg.world.plant_rate_hz, "--rate" if args.rate is not None else "sitl.lockstep_rate_hz")
    if args.speed is not None:
        if args.clock != "realtime":
            raise ConfigError("--speed", "applies to --clock realtime only")
        if not (0 < args.speed <= 1000):
            raise ConfigError("--speed", f"must be in (0, 1000], got {args.speed}")
    if args.busy_poll and args.clock != "lockstep":
        raise ConfigError("--busy-poll", "applies to --clock lockstep only")
    if args.baud <= 0:
        raise ConfigError("--baud", f"must be positive, got {args.baud}")
    tele = telemetry.apply_arguments(cfg.telemetry, args)
    key = keyfile.key_from_arguments(args)
    server = Server(cfg, args.mavlink, baud=args.baud, clock=args.clock, speed=args.speed or 1.0, rate_hz=rate,
                    log_dir=args.log, allow_remote=args.allow_remote, telemetry=tele,
                    busy_poll=args.busy_poll, signing_key=key)
    if args.pin_cpu is not None:
        try:
            affinity.pin_this_thread(args.pin_cpu)  # after the Server: its telemetry thread keeps the other CPUs
        except (OSError, ValueError) as exc:
            server.close()
            raise ConfigError("--pin-cpu", f"cannot run on CPU {args.pin_cpu}: {exc}") from None
    print(f"sitl: {s.personality} {args.clock} {rate:g} Hz on {', '.join(args.mavlink)}", file=sys.stderr,
          flush=True)
    server.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
