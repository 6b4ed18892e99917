"""The `companion` command: simulate, report, bench, results (and, with the MAVLink layers, run and demo)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from slungload.errors import CompanionError, ConfigError

from companion.argtypes import positive_seconds


def load_scenario(path: str, controller: str | None = None):
    """Load a config, optionally overriding the controller type (its table must be in the file)."""
    import tomllib

    from companion import config

    if controller is None:
        return config.load(path)
    scn = config.load(path)  # validate the file as it is first
    data = tomllib.loads(Path(path).read_text())
    data["controller"]["type"] = controller
    if controller not in data["controller"]:
        raise ConfigError(f"controller.{controller}", f"--controller {controller} needs a [controller.{controller}] "
                                                      f"table in {path}")
    out = config.parse(data, path)
    out.name = f"{scn.name}-{controller}" if controller != scn.controller.type else scn.name
    return out


def cmd_simulate(args) -> int:
    from companion import report, simulate
    from companion.runlog import params_dict, write_log, write_summary

    scn = load_scenario(args.config, args.controller)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    duration = args.duration if args.duration is not None else scn.duration
    print(f"simulating {scn.name}: controller {scn.controller.type} at {scn.controller.rate_hz:g} Hz, "
          f"plant at {scn.plant_rate_hz:g} Hz, {duration:g} s", file=sys.stderr)
    result = simulate.run(scn, duration=duration, progress=simulate.stderr_progress())
    summary = dict(result.summary, name=scn.name, model=params_dict(scn.model), plant=params_dict(scn.plant))
    write_log(out / "log.csv", result.log)
    write_summary(out / "summary.json", summary)
    if result.diverged_at is not None:
        print(f"warning: the state stopped being finite at t = {result.diverged_at:.3f} s", file=sys.stderr)
    if not args.no_plots and result.log.shape[0] > 1:
        report.render(out)
    print_key_metrics(summary)
    print(f"wrote {out}/log.csv, summary.json" + ("" if args.no_plots else ", figures/, animation.gif"))
    return 0


def print_key_metrics(s: dict) -> None:
    def mm(k):
        v = s.get(k)
        return "   n/a" if v is None else f"{1e3 * v:8.3f}"

    print(f"  e_F rms  before {mm('e_F_rms_before_m')} mm   after {mm('e_F_rms_after_m')} mm")
    print(f"  e_z rms  before {mm('e_z_rms_before_m')} mm   after {mm('e_z_rms_after_m')} mm")
    if s.get("alpha_max_abs_rad") is not None:
        print(f"  max |alpha| {s['alpha_max_abs_rad']:.4f} rad   max |theta| {s['theta_max_abs_rad']:.4f} rad")
        print(f"  u1 in [{s['u1_min_N']:.2f}, {s['u1_max_N']:.2f}] N, total variation "
              f"{s['u1_total_variation_N_per_s']:.1f} N/s;  max |tau| {s['tau_max_abs_Nm']:.4f} N m")
    if s.get("real_time_factor"):
        backend = f" ({s['backend']})" if s.get("backend") else ""
        print(f"  wall {s['wall_time_s']:.3f} s, {s['real_time_factor']:.0f}x real time{backend}")


def cmd_report(args) -> int:
    from companion import report

    paths = report.render(args.dir, animation=not args.no_animation)
    print(f"wrote {len(paths)} files under {args.dir}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run the closed loop offline (in-process, no MAVLink)")
    s.add_argument("--config", required=True, help="scenario TOML (see configs/)")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--duration", type=positive_seconds, help="override simulation.duration [s]")
    s.add_argument("--controller", choices=("paper", "improved", "lqr"), help="override controller.type")
    s.add_argument("--no-plots", action="store_true", help="skip figures and animation")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("report", help="render the figures and animation of a run directory")
    r.add_argument("dir", help="run directory holding log.csv, or a telemetry recording (companion monitor --record)")
    r.add_argument("--no-animation", action="store_true")
    r.set_defaults(func=cmd_report)

    from companion import bench, demo, results, runner

    runner.add_parser(sub)
    demo.add_parser(sub)
    bench.add_parser(sub)
    results.add_parser(sub)

    from companion import monitor, router

    monitor.add_parser(sub)
    router.add_parser(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
