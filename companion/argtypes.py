"""argparse types shared by the commands, so a bad value is a usage error that names the flag."""

from __future__ import annotations

import argparse
import math


def positive_seconds(text: str) -> float:
    """A positive, finite number (of seconds)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v
