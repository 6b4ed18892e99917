"""The `companion` command: one entry point for the flight runtime, the ground tools and the study tools.

Each subcommand's module adds its own parser; they are imported here only to
register their arguments, and import their heavy dependencies when they run.
"""

from __future__ import annotations

import argparse
import sys

from slungload.errors import CompanionError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from companion import config_show, mission
    from companion.ground import monitor, report, router
    from companion.studies import bench, demo, results, simulate

    mission.add_parser(sub)
    config_show.add_parser(sub)
    demo.add_parser(sub)
    simulate.add_parser(sub)
    report.add_parser(sub)
    monitor.add_parser(sub)
    router.add_parser(sub)
    bench.add_parser(sub)
    results.add_parser(sub)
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
