"""Fault injection in one direction of one link, in autopilot time: loss, Gilbert-Elliott bursts, duplication,
reordering, byte corruption, blackout windows and a serial baud-rate limit, on top of the delay and jitter.

A `FaultLine` is a `sitl.linkdelay.DelayLine` whose frames (packed MAVLink bytes) may be dropped, doubled,
held back, corrupted or queued behind each other, as `[sitl.faults]` (slungload/io/schema.py) asks.  Every
draw is made from the seed and the frame's entry time since the world's start (`start`), as the jitter is:
a frame's fate is drawn from (seed, entry time, message id, how many frames of that id entered at that
time), so a frame the wall clock sends (a heartbeat in lockstep) changes no other frame's fate, and two
identical lockstep flights see the same faults.  The faults act from the world's start (before it, what the
autopilot did depends on the wall clock in lockstep), or from boot with [sitl.faults].from_boot.  The burst chain moves once per step of the autopilot
clock, so a burst is a stretch of autopilot time, the same whichever frames cross it.

The SITL's downlink writes what a `FaultLine` lets through (`sitl.streams.DelayedLink`); its uplink holds what
arrived as frames in an `Uplink` and parses them again when due, so a corrupted frame meets pymavlink's
CRC check there.  The lockstep tick never enters a line.  docs/sitl.md, "Fault injection".
"""

from __future__ import annotations

import hashlib
import random

from sitl.linkdelay import DelayLine
from slungload.io.dialect import mavlink

MAVLINK2_HEADER = 10  # bytes before the payload: what corruption leaves alone, so the receiver stays in sync
COUNTERS = ("frames", "lost", "burst_lost", "blacked_out", "duplicated", "reordered", "corrupted", "baud_queued",
            "baud_overflow")


def uniforms(key: str, n: int) -> tuple[float, ...]:
    """`n` uniform draws in [0, 1) from `key`: its BLAKE2b digest, 53 bits a draw as `random.random` has (the
    same in every process; a tenth of the cost of seeding a `random.Random` per frame)."""
    d = hashlib.blake2b(key.encode(), digest_size=8 * n).digest()
    return tuple((int.from_bytes(d[8 * i:8 * i + 8], "little") >> 11) * 2.0 ** -53 for i in range(n))


def msg_id(frame: bytes) -> int:
    """The message id in a MAVLink 2 frame's header (the SITL speaks only MAVLink 2)."""
    return frame[7] | frame[8] << 8 | frame[9] << 16


class FaultLine(DelayLine):
    """A `DelayLine` of frames with `faults` (a `DirectionFaults`) applied as they enter; `step_us` is the
    autopilot clock's step, the burst chain's.  `counters` count what happened (`COUNTERS`)."""

    def __init__(self, faults, delay_s: float, jitter_s: float, seed: str, step_us: int, from_boot: bool = False):
        super().__init__(delay_s, jitter_s, seed)
        self.faults = faults
        self.step_us = step_us
        self.from_boot = from_boot
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.baud_wait_max_s = 0.0  # the longest a frame waited for the frames before it to be serialized
        self.started = False  # the faults act from the world's start (with from_boot, all but the blackouts before)
        self._windows_us = [(round(a * 1e6), round(b * 1e6)) for a, b in faults.blackouts]
        self._random = bool(faults.loss or faults.burst.p_good_to_bad or faults.duplicate or faults.reorder
                            or faults.corrupt)
        self._reorder_us = faults.reorder_max_s * 1e6
        self._uart_free = 0  # when the serial line is free, in units of 1/baud us (exact integers)
        self._reset()

    def _reset(self) -> None:
        self._bad = False  # the burst chain's state, after step `_chain_step`
        self._chain_step = -1
        self._entering = (None, {})  # (entry time, frames of each message id that entered then)

    def start(self, epoch_us: int) -> None:
        super().start(epoch_us)
        self.started = True
        self._reset()

    # --- the draws -----------------------------------------------------------------------------------------------

    def _key(self, t_us: int, frame: bytes) -> str:
        """The frame's draw key: the seed, its entry time since the world's start, its message id and how many
        frames of that id entered at that time before it."""
        at, count = self._entering
        if at != t_us:
            count = {}
            self._entering = (t_us, count)
        mid = msg_id(frame)
        k = count.get(mid, 0)
        count[mid] = k + 1
        return f"{self.seed}/f/{t_us - self.epoch_us}/{mid}/{k}"

    def _in_burst(self, t_us: int) -> bool:
        """The burst chain's state at the step of `t_us`, moved once per step since the last frame."""
        b = self.faults.burst
        step = (t_us - self.epoch_us) // self.step_us
        while self._chain_step < step:
            self._chain_step += 1
            u, = uniforms(f"{self.seed}/b/{self._chain_step}", 1)
            self._bad = u >= b.p_bad_to_good if self._bad else u < b.p_good_to_bad
        return self._bad

    def _corrupted(self, frame: bytes, key: str) -> bytes:
        """`frame` with `corrupt_bytes` of its payload and checksum flipped (header kept)."""
        rng = random.Random(key)
        out = bytearray(frame)
        positions = range(MAVLINK2_HEADER, len(out))
        for i in rng.sample(positions, min(self.faults.corrupt_bytes, len(positions))):
            out[i] ^= rng.randrange(1, 256)
        return bytes(out)

    # --- the line --------------------------------------------------------------------------------------------------

    def _serialized(self, t_us: int, size: int) -> int | None:
        """With a baud limit: when the frame's last bit is out [us] (None: the transmit buffer is full)."""
        f = self.faults
        baud = f.baud
        now = t_us * baud
        begin = max(now, self._uart_free)
        if f.buffer_bytes and (begin - now) / 10_000_000 + size > f.buffer_bytes:
            self.counters["baud_overflow"] += 1
            return None
        if begin > now:
            self.counters["baud_queued"] += 1
            self.baud_wait_max_s = max(self.baud_wait_max_s, (begin - now) / baud / 1e6)
        self._uart_free = end = begin + 10 * size * 1_000_000
        return -(-end // baud)

    def _insert(self, due: int, frame: bytes) -> None:
        q = self._queue
        i = len(q)
        while i and q[i - 1][0] > due:
            i -= 1
        q.insert(i, (due, frame))

    def push(self, t_us: int, frame: bytes) -> list[int]:
        """`frame` enters at autopilot time `t_us`: the times [us] its copies are due (none: lost)."""
        if not (self.started or self.from_boot):
            return [super().push(t_us, frame)]  # before the world's start: only the delay and jitter
        c = self.counters
        f = self.faults
        c["frames"] += 1
        rel = t_us - self.epoch_us
        if self.started and any(a <= rel < b for a, b in self._windows_us):
            c["blacked_out"] += 1
            return []
        reordered = False
        copies = 1
        if self._random:
            key = self._key(t_us, frame)
            # Every draw at once, whatever the outcome: a frame's fate depends on its key alone.
            u_loss, u_burst, u_dup, u_reorder, u_extra, u_corrupt = uniforms(key, 6)
            if u_loss < f.loss:
                c["lost"] += 1
                return []
            if f.burst.p_good_to_bad and self._in_burst(t_us) and u_burst < f.burst.loss_in_bad:
                c["burst_lost"] += 1
                return []
            if u_corrupt < f.corrupt:
                c["corrupted"] += 1
                frame = self._corrupted(frame, key)
            if u_dup < f.duplicate:
                c["duplicated"] += 1
                copies = 2
            reordered = u_reorder < f.reorder
        dues = []
        for copy in range(copies):
            base = t_us
            if f.baud:
                base = self._serialized(t_us, len(frame))
                if base is None:
                    continue
            due = base + self.delay_us + (self.jitter(t_us) if self.jitter_us else 0)
            if reordered and copy == 0:
                c["reordered"] += 1
                due += max(1, round((1.0 - u_extra) * self._reorder_us))  # (0, reorder_max_s]
            else:
                if self._last_due is not None and due < self._last_due:
                    due = self._last_due
                self._last_due = due
            self._insert(due, frame)
            dues.append(due)
        return dues

    def report(self) -> dict:
        """The counters, for status.json."""
        return {**self.counters, "baud_wait_max_s": self.baud_wait_max_s}


class Uplink:
    """The uplink of a link with faults: each message received enters as its frame, and what is due is parsed
    again (pymavlink's parser), so a corrupted frame fails its CRC and is dropped (``crc_dropped``)."""

    def __init__(self, line: FaultLine):
        self.line = line
        self.crc_dropped = 0
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True  # a bad frame becomes BAD_DATA, not an exception

    def __len__(self) -> int:
        return len(self.line)

    def start(self, epoch_us: int) -> None:
        self.line.start(epoch_us)

    def push(self, t_us: int, msg) -> list[int]:
        return self.line.push(t_us, bytes(msg.get_msgbuf()))

    def _parse(self, frames: list) -> list:
        out = []
        for frame in frames:
            for m in self.parser.parse_buffer(frame) or ():
                if m.get_type() == "BAD_DATA":
                    self.crc_dropped += 1
                else:
                    out.append(m)
        return out

    def pop_due(self, t_us: int) -> list:
        return self._parse(self.line.pop_due(t_us))

    def pop_all(self) -> list:
        return self._parse(self.line.pop_all())

    def report(self) -> dict:
        return {**self.line.report(), "crc_dropped": self.crc_dropped}


def direction(faults, delay_s: float, jitter_s: float, seed: str, step_us: int,
              from_boot: bool = False) -> DelayLine | None:
    """The line of one direction: None (nothing to do), a `DelayLine` (delay and jitter only) or a `FaultLine`.

    `delay_s`, `jitter_s` are [sitl.link]'s, which the direction's own `delay_s`, `jitter_s` replace if set.
    """
    delay = delay_s if faults.delay_s is None else faults.delay_s
    jitter = jitter_s if faults.jitter_s is None else faults.jitter_s
    if faults.active:
        return FaultLine(faults, delay, jitter, seed, step_us, from_boot)
    if delay or jitter:
        return DelayLine(delay, jitter, seed)
    return None


def lines(index: int, settings, step_us: int) -> tuple[DelayLine | Uplink | None, DelayLine | None]:
    """(uplink, downlink line) of the `index`-th link for `settings` ([sitl]): [sitl.link], [sitl.faults]."""
    lk = settings.link
    boot = settings.faults.from_boot
    f = settings.faults.of(index)
    up = direction(f.up, lk.up_delay_s, lk.up_jitter_s, f"{lk.seed}/{index}/up", step_us, boot)
    down = direction(f.down, lk.down_delay_s, lk.down_jitter_s, f"{lk.seed}/{index}/down", step_us, boot)
    return (Uplink(up) if isinstance(up, FaultLine) else up), down


def report(line) -> dict | None:
    """The fault counters of a line (None: it injects no faults)."""
    return line.report() if isinstance(line, (FaultLine, Uplink)) else None
