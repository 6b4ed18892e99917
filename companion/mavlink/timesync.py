"""TIMESYNC: estimate the autopilot's clock against ours.

We send TIMESYNC(tc1 = 0, ts1 = our time in ns); the autopilot answers with
tc1 = its time and our ts1 echoed.  With the round trip split evenly, the
offset (autopilot - ours) is ``tc1 - (ts1 + now) / 2``.  The estimate keeps
the sample with the shortest round trip of the recent ones, the least
disturbed by queueing; its round trip, halved, is the setpoint delay the predictor assumes unless the
config gives one (`[mavlink.predictor] setpoint_delay_s`).  In lockstep "our time" is the SITL's tick, so
the round trip is in autopilot time, the SITL's injected delays included.
"""

from __future__ import annotations

from collections import deque


class TimeSync:
    def __init__(self, window: int = 8):
        self.samples: deque = deque(maxlen=window)

    def request(self, mav, now_ns: int):
        return mav.timesync_encode(0, now_ns)

    def on_reply(self, msg, now_ns: int) -> bool:
        """Take a TIMESYNC reply to one of ours; return True if it was one."""
        if msg.tc1 == 0:
            return False  # a request, not a reply
        rtt = now_ns - msg.ts1
        if rtt < 0 or rtt > 10_000_000_000:
            return False  # not one of ours
        self.samples.append((rtt, msg.tc1 - (msg.ts1 + now_ns) / 2))
        return True

    @property
    def round_trip_ns(self) -> float | None:
        """The shortest recent round trip [ns], or None before the first reply."""
        return min(self.samples)[0] if self.samples else None

    @property
    def offset_ns(self) -> float | None:
        """Autopilot clock minus ours [ns], or None before the first reply."""
        return min(self.samples)[1] if self.samples else None
