"""TOML configuration, validated: the `Section` reader that names the key of every error.

A scenario file is shared by the companion and the SITL.  Each program
validates the sections it owns (`slungload.scenario` the world, the
companion its controller and mission, the SITL its autopilot settings) and
checks that every top-level key belongs to one of them.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from slungload.errors import ConfigError

# Top-level keys of a scenario file, and who validates them.
SECTIONS = {
    "name": "scenario", "vehicle": "scenario", "plant": "scenario", "reference": "scenario",
    "initial": "scenario", "disturbance": "scenario", "simulation": "scenario",
    "controller": "companion", "mission": "companion", "mavlink": "companion", "telemetry": "companion",
    "sitl": "sitl",
}

MISSING = object()


class Section:
    """A TOML table being validated: typed getters that name the key, and a check for unknown keys."""

    def __init__(self, data, path: str):
        if not isinstance(data, dict):
            raise ConfigError(path, f"expected a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default=MISSING):
        self._used.add(name)
        if name not in self.data:
            if default is MISSING:
                raise ConfigError(self.key(name), "missing required key")
            return default
        return self.data[name]

    def number(self, name: str, default=MISSING, *, positive=False, nonneg=False, lo=None, hi=None) -> float:
        v = self.raw(name, default)
        if name not in self.data:
            return v  # defaults are trusted
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(self.key(name), f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(self.key(name), f"must be finite, got {v}")
        if positive and v <= 0:
            raise ConfigError(self.key(name), f"must be positive, got {v}")
        if nonneg and v < 0:
            raise ConfigError(self.key(name), f"must be >= 0, got {v}")
        if lo is not None and v < lo:
            raise ConfigError(self.key(name), f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise ConfigError(self.key(name), f"must be <= {hi}, got {v}")
        return v

    def integer(self, name: str, default=MISSING, *, lo=None, hi=None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(self.key(name), f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise ConfigError(self.key(name), f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise ConfigError(self.key(name), f"must be <= {hi}, got {v}")
        return v

    def boolean(self, name: str, default=MISSING) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise ConfigError(self.key(name), f"expected true or false, got {v!r}")
        return v

    def string(self, name: str, default=MISSING, choices=None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise ConfigError(self.key(name), f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(self.key(name), f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    def numbers(self, name: str, length=None, default=MISSING) -> list[float]:
        v = self.raw(name, default)
        if not isinstance(v, list):
            raise ConfigError(self.key(name), f"expected a list of numbers, got {v!r}")
        if length is not None and len(v) != length:
            raise ConfigError(self.key(name), f"expected {length} numbers, got {len(v)}")
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(self.key(name), f"expected finite numbers, got {x!r}")
        return [float(x) for x in v]

    def table(self, name: str, required=True) -> "Section | None":
        v = self.raw(name, MISSING if required else None)
        return None if v is None else Section(v, self.key(name))

    def tables(self, name: str) -> list["Section"]:
        v = self.raw(name, [])
        if not isinstance(v, list):
            raise ConfigError(self.key(name), "expected an array of tables ([[...]])")
        return [Section(item, f"{self.key(name)}[{i}]") for i, item in enumerate(v)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise ConfigError(self.key(unknown[0]), "unknown key" + (
                f" (also unknown: {', '.join(unknown[1:])})" if len(unknown) > 1 else ""))



def read_document(path: str | Path) -> dict:
    """Parse a TOML file; unreadable or invalid files raise ConfigError."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {p}: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{p}: not valid TOML: {exc}") from None


def check_top_level(data: dict) -> None:
    """Every top-level key must be a known section (each program validates its own in depth)."""
    for key in data:
        if key not in SECTIONS:
            raise ConfigError(key, f"unknown key (known: {', '.join(sorted(SECTIONS))})")
