"""Link budget: will the requested streams and setpoints fit a serial link?

A MAVLink 2 frame is 12 bytes of header and checksum plus the payload with
its trailing zero bytes truncated (no signing here); a serial byte costs 10
bits on the wire (8N1).  The sizes come from packing the real messages with
pymavlink, so they follow the dialect.  A plan above `LIMIT` of the link is
refused with the numbers and with the rates that would fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from slungload.io.dialect import mavlink  # noqa: E402

from slungload.errors import CompanionError  # noqa: E402

LIMIT = 0.8  # fraction of the link a plan may use
BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


def _worst_case(name: str) -> int:
    """Bytes on the wire of one message with every field non-zero (no truncation helps)."""
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths follow the wire order
    args = []
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes):
        alen = lengths[fname]
        if ftype == "char":
            args.append(b"X" * max(alen, 1))
        elif alen:
            args.append([1] * alen)
        else:
            args.append(1)
    msg = cls(*args)
    return len(msg.pack(mav))


SIZES: dict[str, int] = {}


def frame_bytes(name: str) -> int:
    if name not in SIZES:
        SIZES[name] = _worst_case(name)
    return SIZES[name]


@dataclass(frozen=True)
class Plan:
    """Messages at the control rate (state streams down, setpoints up) and housekeeping at fixed rates."""

    rate_hz: float  # control rate
    per_step_down: tuple  # messages the autopilot sends every control step
    per_step_up: tuple  # messages the companion sends every control step
    fixed_down: dict  # message -> rate [Hz]
    fixed_up: dict

    def bytes_per_second(self, rate_hz: float | None = None) -> tuple[float, float]:
        r = self.rate_hz if rate_hz is None else rate_hz
        down = r * sum(frame_bytes(m) for m in self.per_step_down) + sum(
            frame_bytes(m) * f for m, f in self.fixed_down.items())
        up = r * sum(frame_bytes(m) for m in self.per_step_up) + sum(frame_bytes(m) * f for m, f in self.fixed_up.items())
        return down, up

    def max_rate(self, capacity_Bps: float) -> float:
        """Highest control rate whose traffic stays within LIMIT of the capacity each way."""
        rates = []
        for per, fixed in ((self.per_step_down, self.fixed_down), (self.per_step_up, self.fixed_up)):
            per_b = sum(frame_bytes(m) for m in per)
            fixed_b = sum(frame_bytes(m) * f for m, f in fixed.items())
            if per_b:
                rates.append((LIMIT * capacity_Bps - fixed_b) / per_b)
        return max(0.0, min(rates)) if rates else math.inf


class LinkBudgetError(CompanionError):
    exit_code = 2


def check(plan: Plan, baud: int) -> dict:
    """Bytes per second each way against the link capacity; raise LinkBudgetError above LIMIT."""
    capacity = baud / BITS_PER_BYTE
    down, up = plan.bytes_per_second()
    worst = max(down, up)  # a serial link is full duplex: each direction has the whole capacity
    report = {"baud": baud, "capacity_Bps": capacity, "downlink_Bps": down, "uplink_Bps": up,
              "use": worst / capacity, "max_rate_hz": plan.max_rate(capacity)}
    if worst > LIMIT * capacity:
        lines = [f"link budget: at {plan.rate_hz:g} Hz the plan needs {down:.0f} B/s down and {up:.0f} B/s up; "
                 f"{baud} baud carries {capacity:.0f} B/s each way and the limit is {100 * LIMIT:.0f} % "
                 f"({LIMIT * capacity:.0f} B/s)."]
        lines += [f"  every step, down: {m} {frame_bytes(m)} B" for m in plan.per_step_down]
        lines += [f"  every step, up:   {m} {frame_bytes(m)} B" for m in plan.per_step_up]
        need = math.ceil(worst * BITS_PER_BYTE / LIMIT)
        lines.append(f"what fits: a control rate of at most {math.floor(report['max_rate_hz'])} Hz at {baud} baud, "
                     f"or at least {need} baud for {plan.rate_hz:g} Hz")
        raise LinkBudgetError("\n".join(lines))
    return report
