"""Writing a run directory: log.csv, summary.json (and, through `companion.ground.report`, the figures)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from companion.metrics import LOG_COLUMNS


def write_log(path: Path, log: np.ndarray, columns=LOG_COLUMNS) -> None:
    """CSV with a header row, every value as ``%.10g`` (10 significant digits; ``nan`` for nan).

    The metrics in summary.json are computed from the arrays in memory, at full precision.
    """
    with open(path, "w") as fh:
        fh.write(",".join(columns) + "\n")
        if log.size:
            np.savetxt(fh, log, delimiter=",", fmt="%.10g")


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        return _clean(value.item())
    return value


def write_summary(path: Path, summary: dict) -> None:
    path.write_text(json.dumps(_clean(summary), indent=2) + "\n")


def params_dict(params) -> dict:
    return dataclasses.asdict(params)
