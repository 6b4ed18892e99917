"""The SITL's parameters as each autopilot names them, and their MAVLink encoding.

PX4 sends integer parameters bytewise (the int32's bits in the float field,
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot casts them to float
(MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT).  Parameters keep their autopilot's
units (PX4 MC_PITCHRATE_MAX in deg/s, ArduPilot LAND_SPEED in cm/s); the
SITL's own ``SIM_*`` parameters are SI.  The table is in docs/mavlink.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

from slungload.io.link import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT_TYPES = (INT32, INT16, INT8)
_F = struct.Struct("<f")
_I = struct.Struct("<i")


@dataclass
class Param:
    name: str
    type: int
    get: Callable[[], float]
    set: Callable[[float], None] | None = None  # None: read-only
    lo: float = -math.inf
    hi: float = math.inf
    why_readonly: str = "read-only"


def encode(value: float, ptype: int, bytewise: bool) -> float:
    """The float that goes in PARAM_VALUE.param_value."""
    if ptype in INT_TYPES:
        iv = int(round(value))
        if bytewise:
            return _F.unpack(_I.pack(iv))[0]
        return float(iv)
    return float(value)


def decode(raw: float, ptype: int, bytewise: bool) -> float:
    """The value a PARAM_SET carries (raises ValueError if it is not one)."""
    if ptype in INT_TYPES:
        if bytewise:
            return float(_I.unpack(_F.pack(raw))[0])
        if not math.isfinite(raw) or raw != round(raw):
            raise ValueError(f"{raw!r} is not an integer")
        return float(int(raw))
    if not math.isfinite(raw):
        raise ValueError(f"{raw!r} is not finite")
    return float(raw)


class ParamTable:
    """Parameters in index order (sorted by name, as PX4 lists them)."""

    def __init__(self, params: list[Param], bytewise: bool):
        self.params = sorted(params, key=lambda p: p.name)
        self.index = {p.name: i for i, p in enumerate(self.params)}
        self.bytewise = bytewise
        for p in self.params:
            if len(p.name) > 16:
                raise ValueError(f"parameter name {p.name} longer than 16 characters")

    def __len__(self) -> int:
        return len(self.params)

    def lookup(self, name: str | None, index: int) -> tuple[int, Param] | None:
        if index is not None and index >= 0:
            return (index, self.params[index]) if index < len(self.params) else None
        i = self.index.get(name)
        return None if i is None else (i, self.params[i])

    def value_message(self, i: int, echo_index: int | None = None):
        p = self.params[i]
        return mavlink.MAVLink_param_value_message(
            p.name.encode(), encode(p.get(), p.type, self.bytewise), p.type, len(self.params),
            i if echo_index is None else echo_index)

    def set(self, p: Param, raw: float) -> str:
        """Apply a PARAM_SET; returns "" or the reason it was refused."""
        if p.set is None:
            return f"{p.name} is {p.why_readonly}"
        try:
            v = decode(raw, p.type, self.bytewise)
        except ValueError as exc:
            return f"{p.name}: {exc}"
        if not (p.lo <= v <= p.hi):
            return f"{p.name}: {v:g} outside [{p.lo:g}, {p.hi:g}]"
        p.set(v)
        return ""
