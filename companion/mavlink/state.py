"""Assemble the paper-frame state from MAVLink messages, tracking staleness per source.

Sources (the SITL's documented contract, docs/mavlink.md):

* position:  LOCAL_POSITION_NED (x, vx, z, vz)
* attitude:  ATTITUDE (pitch, pitchspeed) or ATTITUDE_QUATERNION (q, pitchspeed)
* payload:   DEBUG_VECT named "PAYLOAD" (cable angle, rate)

Each source remembers its autopilot timestamp [s] and the local receive time
(monotonic clock). A state is *complete* when every source has a finite
sample; it is *new* when the newest sample of each source carries the same
autopilot time and that time has not been used before (in lockstep the SITL
sends one such set per step); it is *fresh* when no source is older than the
allowed age (real time). The loop never commands on a stale, incomplete or
non-finite state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slungload import frames
from slungload.contract import PAYLOAD_NAME

SOURCES = ("position", "attitude", "payload")


@dataclass
class Sample:
    values: tuple  # source-specific, MAVLink frame
    t_ap: float  # autopilot time [s]
    t_rx: float  # local receive time (monotonic) [s]


@dataclass
class StateAssembler:
    """Feed it every message (`on_message`); when `has_new_set`, `take` the state."""

    max_age_s: float = 0.2  # a source older than this (receive time) is stale in real time
    samples: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=lambda: {"nonfinite": 0, "quaternion": 0})
    _used_t: float = -math.inf

    def on_message(self, msg, t_rx: float) -> str | None:
        """Take a message if it is a state source; return the source name it updated."""
        mtype = msg.get_type()
        if mtype == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.vx, msg.z, msg.vz)
            src, t_ap = "position", msg.time_boot_ms * 1e-3
        elif mtype == "ATTITUDE":
            vals = (msg.pitch, msg.pitchspeed)
            src, t_ap = "attitude", msg.time_boot_ms * 1e-3
        elif mtype == "ATTITUDE_QUATERNION":
            try:
                pitch = frames.pitch_from_quaternion((msg.q1, msg.q2, msg.q3, msg.q4))
            except ValueError:
                self.rejected["quaternion"] += 1
                return None
            vals = (pitch, msg.pitchspeed)
            src, t_ap = "attitude", msg.time_boot_ms * 1e-3
        elif mtype == "DEBUG_VECT" and _name(msg.name) == PAYLOAD_NAME:
            vals = (msg.x, msg.y)
            src, t_ap = "payload", msg.time_usec * 1e-6
        else:
            return None
        if not all(math.isfinite(v) for v in vals):
            self.rejected["nonfinite"] += 1
            return None
        self.samples[src] = Sample(vals, t_ap, t_rx)
        return src

    def complete(self) -> bool:
        return all(s in self.samples for s in SOURCES)

    def stale_sources(self, now: float) -> list[str]:
        """Sources missing or older than `max_age_s` at local time `now`."""
        return [s for s in SOURCES if s not in self.samples or now - self.samples[s].t_rx > self.max_age_s]

    def set_time(self) -> float | None:
        """The autopilot time shared by the newest sample of every source, or None if they differ.

        Times are compared at 1 ms, the resolution of time_boot_ms.
        """
        if not self.complete():
            return None
        ts = [self.samples[s].t_ap for s in SOURCES]
        return ts[0] if max(ts) - min(ts) < 0.5e-3 else None

    def has_new_set(self) -> bool:
        t = self.set_time()
        return t is not None and t > self._used_t + 0.5e-3

    def take(self) -> tuple[float, float, np.ndarray]:
        """(autopilot time, newest receive time, paper-frame state) of the current samples; marks the set used."""
        pos = self.samples["position"].values
        att = self.samples["attitude"].values
        pay = self.samples["payload"].values
        t_ap = max(self.samples[s].t_ap for s in SOURCES)
        t_rx = max(self.samples[s].t_rx for s in SOURCES)
        self._used_t = t_ap
        state = frames.state_from_mavlink(pos[0], pos[1], pos[2], pos[3], att[0], att[1], pay[0], pay[1])
        return t_ap, t_rx, state


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00")
