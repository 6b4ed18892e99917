"""`companion config show CONFIG`: a scenario as every program sees it, after extends and --set, with units.

It prints valid TOML, one ``key = value  # unit, meaning`` line per leaf with
the defaults filled in, so its output can itself be flown.
"""

from __future__ import annotations

import sys

from slungload.io.config import add_set_argument


def add_parser(sub) -> None:
    c = sub.add_parser("config", help="inspect scenario configs (docs/configuration.md)")
    actions = c.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = actions.add_parser("show", help="print the resolved config (after extends and --set) with units")
    s.add_argument("config", help="a shipped name (paper, demo, ...) or a TOML file")
    add_set_argument(s)
    s.set_defaults(func=show)


def show(args) -> int:
    from companion.config import load
    from slungload.io.config import render

    sys.stdout.write(render(load(args.config, overrides=args.overrides).config))  # the controller is designed too
    return 0
