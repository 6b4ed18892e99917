"""Writing a run directory: log.csv, summary.json (and, through `companion.ground.report`, the figures).

log.csv is one format whether written at once (`write_log`, the offline simulator) or streamed during a
flight (`log_writer`): a header row, then every value as ``%.10g`` (10 significant digits; ``nan`` for nan).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from slungload.io.csvformat import SPEC as LOG_FORMAT, write_rows
from slungload.io.durable import DurableWriter, row_format

from companion.metrics import LOG_COLUMNS

LOG_CAPACITY = 4096  # rows queued at most (about 4 MB): seconds at 500 Hz, the writer drains 10 times a second


def _header(columns) -> str:
    return ",".join(columns) + "\n"


def write_log(path: Path, log: np.ndarray, columns=LOG_COLUMNS) -> None:
    """The whole log at once, the bytes savetxt would write, formatted in one compiled pass
    (slungload.io.csvformat: 0.6 s of savetxt for the 100 s paper scenario).  The metrics in summary.json
    are computed from the arrays in memory, at full precision."""
    with open(path, "wb") as fh:
        fh.write(_header(columns).encode())
        if log.size:
            write_rows(fh, log)


def log_writer(path: Path, columns) -> DurableWriter:
    """log.csv streamed row by row (a new file, header first) by a background writer: `put(row)` never blocks."""
    return DurableWriter(path, row_format(len(columns), LOG_FORMAT), header=_header(columns).encode(),
                         capacity=LOG_CAPACITY)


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
