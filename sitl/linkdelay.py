"""One direction of a link's delay, in autopilot time: what was sent at t comes out at t + delay + jitter.

Pure (no I/O, no clock of its own): the caller pushes each message with the autopilot time it entered the
link and pops what is due at the time it looks.  What enters the link at one time gets one extra delay,
uniform in [0, jitter], drawn from the seed and that time since the `epoch` (the world's start): a burst
goes through together, as through a USB-serial adapter, and a message that enters at a time nothing else
decides (a heartbeat on the wall clock, in lockstep) changes the delay of no other, so a lockstep run is the
same for the same seed.  The order is kept, as on a serial link (a message is never due before the one
pushed before it).  The SITL holds its uplink and downlink in these
(`sitl.streams.DelayedLink`, `sitl.autopilot.Autopilot.hold`): docs/sitl.md, "Link delay and stream timing".
`sitl.faults.FaultLine` adds the faults of [sitl.faults] to it.
"""

from __future__ import annotations

import random
from collections import deque


class DelayLine:
    """A FIFO of (due time [us], item): `push(t_us, item)`, then `pop_due(t_us)` / `pop_all()`."""

    def __init__(self, delay_s: float, jitter_s: float, seed: str):
        self.delay_us = int(round(delay_s * 1e6))
        self.jitter_us = jitter_s * 1e6
        self.seed = seed  # a str: hashed the same way in every process
        self.epoch_us = 0  # the jitter's time origin (the SITL sets the world's start)
        self._jitter_at = (None, 0)  # (time, its extra delay): one draw per time
        self._queue: deque = deque()
        self._last_due = None

    def start(self, epoch_us: int) -> None:
        """The world starts at `epoch_us`: the draws count from it."""
        self.epoch_us = epoch_us

    def jitter(self, t_us: int) -> int:
        """The extra delay [us] of what enters the link at `t_us`."""
        at, extra = self._jitter_at
        if at != t_us:
            extra = int(round(random.Random(f"{self.seed}/{t_us - self.epoch_us}").uniform(0.0, self.jitter_us)))
            self._jitter_at = (t_us, extra)
        return extra

    def __len__(self) -> int:
        return len(self._queue)

    def push(self, t_us: int, item) -> int:
        """Hold `item`, sent at autopilot time `t_us`; returns the time [us] it is due."""
        due = t_us + self.delay_us
        if self.jitter_us:
            due += self.jitter(t_us)
        if self._last_due is not None and due < self._last_due:
            due = self._last_due  # a link does not reorder: never before the previous message
        self._last_due = due
        self._queue.append((due, item))
        return due

    def pop_due(self, t_us: int) -> list:
        """The items due at or before `t_us`, in order, taken out."""
        q = self._queue
        out = []
        while q and q[0][0] <= t_us:
            out.append(q.popleft()[1])
        return out

    def pop_all(self) -> list:
        """Every item held, in order, taken out (whatever its due time)."""
        out = [item for _, item in self._queue]
        self._queue.clear()
        return out
