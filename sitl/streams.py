"""Stream scheduling: which message goes out when, per link, in autopilot (boot) time.

Each link (`Session`) keeps its own intervals, as PX4 and ArduPilot keep them
per telemetry port.  `Streams` holds the rates at boot (``[sitl.streams]``,
sent at boot only if ``streams_at_boot``), answers SET_MESSAGE_INTERVAL,
GET_MESSAGE_INTERVAL and ArduPilot's REQUEST_DATA_STREAM, and after each step
sends what is due: another system's frames first (the payload's position), then status, the state set last,
ending with PAYLOAD.  A stream's message is a tuple (the payload stream is PAYLOAD_R and PAYLOAD in a 3D
world); a stream the autopilot lacks (the payload without its sensor) is answered as a message it has not.

In lockstep every step ends with SYSTEM_TIME on every link, due or not (`tick`): it is the lockstep clock,
the message a companion answers with its one setpoint of that period.  The streams may then come at any
rates and with any delay, and a period that delivers no state message still ends.  The system_time stream
is that message in lockstep, so it is not also sent as a stream.

Timing like a real autopilot's: each stream is due at its phase (``[sitl.stream_phase]``) plus whole
intervals, so streams of different rates need not land on the same step; PX4 never streams faster than
``[sitl].max_stream_rate_hz``, ArduPilot keeps whole-millisecond intervals and refuses a
SET_MESSAGE_INTERVAL faster than its SCHED_LOOP_RATE allows (``[sitl].loop_rate_hz``, `too_fast`).  A link
with a downlink delay is a `DelayedLink`: what is sent is held in its `DelayLine` until due, and the
lockstep tick is never held, always the last message of its step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from sitl.faults import Uplink
from sitl.linkdelay import DelayLine
from slungload.io.schema import STATE_STREAMS
from slungload.io.dialect import mavlink
from slungload.io.link import Link

STREAM_MSG = {"local_position_ned": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
              "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE,
              "attitude_quaternion": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
              "highres_imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
              "payload": mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
              "sys_status": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
              "system_time": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
              "global_position_int": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
              "gps_raw_int": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
              "home_position": mavlink.MAVLINK_MSG_ID_HOME_POSITION,
              "extended_sys_state": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
              "battery_status": mavlink.MAVLINK_MSG_ID_BATTERY_STATUS}
# The status streams (not part of the state set a lockstep client waits for).
STATUS_STREAMS = ("sys_status", "system_time", "extended_sys_state", "battery_status", "home_position",
                  "gps_raw_int", "global_position_int")
# Send order within one step: status first, the state set last, ending with PAYLOAD.
STREAM_ORDER = STATUS_STREAMS + STATE_STREAMS
# ArduPilot's REQUEST_DATA_STREAM groups, for the messages this SITL has.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("highres_imu",),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("sys_status", "gps_raw_int", "extended_sys_state"),
    mavlink.MAV_DATA_STREAM_POSITION: ("local_position_ned", "global_position_int"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("attitude", "attitude_quaternion", "payload"),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("system_time", "battery_status"),
}
HEARTBEAT_INTERVAL_US = 1_000_000  # heartbeats are not a stream: always 1 Hz
# ArduPilot (GCS_Common.cpp, cap_message_interval): no stream interval below SCHED_LOOP_RATE's period / 0.8.
ARDUPILOT_LOOP_SHARE = 800  # us of loop period per ms of interval
ARDUPILOT_MAX_INTERVAL_MS = 60000


class DelayedLink:
    """The sending side of a `Link` through its downlink delay: `send` and `send_all` hold, `release` writes
    what is due (then a `tail` that is never held: the lockstep tick) in one write.  Reading is the link's.

    A message is packed when it is sent (the SITL reuses its message objects; the sequence numbers follow
    the order sent, which the delay keeps), and written when due; the lockstep tick, packed when written,
    overtakes them (the receiver counts the held frames after it as late).  A `sitl.faults.FaultLine` may
    drop, double, reorder or corrupt the packed frames: the receiver sees the gaps a real link shows.
    """

    def __init__(self, link: Link, line: DelayLine, now_us: Callable[[], int]):
        self.link = link
        self.line = line
        self.now_us = now_us
        self.stats = link.stats
        self.poll = link.poll

    def send(self, msg) -> None:
        self.line.push(self.now_us(), self.link.pack(msg))

    def send_all(self, msgs) -> None:
        t = self.now_us()
        for m in msgs:
            self.line.push(t, self.link.pack(m))

    def send_frames(self, frames) -> None:
        """Frames packed by another system (its own ids and sequence), held like the rest."""
        t = self.now_us()
        for f in frames:
            self.line.push(t, f)

    def _write(self, frames: list, tail) -> None:
        frames.extend(self.link.pack(m) for m in tail)
        if frames:
            self.link.write(frames, len(frames))

    def release(self, tail=()) -> None:
        """Write every held message due by now, then `tail`."""
        self._write(self.line.pop_due(self.now_us()), tail)

    def release_all(self, tail=()) -> None:
        """Write every held message, due or not, then `tail` (the lockstep keep-alive: time stands still)."""
        self._write(self.line.pop_all(), tail)


@dataclass
class Session:
    """One link and its per-link stream state.

    `link` is the `Link`, or a `DelayedLink` around it when the downlink is delayed (`held` is then that
    wrapper); `up` holds what arrived until the uplink delay has passed (None: handled on arrival; a
    `sitl.faults.Uplink` with faults).
    """

    link: Link | DelayedLink
    up: DelayLine | Uplink | None = None
    held: DelayedLink | None = None
    interval_us: dict = field(default_factory=dict)  # stream -> interval [us], 0 = off
    next_due_us: dict = field(default_factory=dict)


def interval_us(rate_hz: float) -> int:
    """The interval [us] of a rate [Hz]; 0 (off) for a rate <= 0."""
    return int(round(1e6 / rate_hz)) if rate_hz > 0 else 0


class Streams:
    """The stream intervals of every session and the sending of what is due.

    `message(key)` gives the messages (a tuple) of a stream as they are now; `now_us()` the autopilot clock [us].
    `phase_s` ([sitl.stream_phase]) offsets each stream's due times; `max_rate_hz` (PX4) caps every stream,
    `loop_rate_hz` (ArduPilot's SCHED_LOOP_RATE) limits them as ArduPilot does; 0: no limit.  `absent`: stream
    keys this autopilot does not have (never sent, no message id); `others()`: frames packed by other systems
    (the payload's position) to send first after a step.
    """

    def __init__(self, sessions: list[Session], rates_hz: dict, at_boot: bool, message: Callable,
                 now_us: Callable[[], int], tick: Callable | None = None, phase_s=None, max_rate_hz: float = 0.0,
                 loop_rate_hz: float = 0.0, absent: tuple = (), others: Callable | None = None):
        self.sessions = sessions
        self.tick = tick  # lockstep: the message that ends every step (SYSTEM_TIME); None in real time
        self.rates_hz = rates_hz  # [sitl.streams], the rate a stream returns to on "default" (interval 0)
        self.message = message
        self.now_us = now_us
        self.absent = frozenset(absent)
        self.others = others
        self.by_id = {v: k for k, v in STREAM_MSG.items() if k not in self.absent}  # message id -> stream
        self.phase_us = {k: int(round(getattr(phase_s, k, 0.0) * 1e6)) for k in STREAM_ORDER}
        self.min_interval_us = interval_us(max_rate_hz)
        # ArduPilot's scheduler period (AP_Scheduler::get_loop_period_us, integer us).
        self.loop_period_us = int(1_000_000 // loop_rate_hz) if loop_rate_hz > 0 else 0
        for sess in sessions:
            for k in STREAM_ORDER:
                sess.interval_us[k] = self._interval_of_rate(rates_hz[k] if at_boot and k not in self.absent
                                                             else 0.0)
                sess.next_due_us[k] = self.phase_us[k]

    def rephase(self) -> None:
        """At the world's start: every stream due at its phase from now, as at boot."""
        now = self.now_us()
        for sess in self.sessions:
            for k in STREAM_ORDER:
                sess.next_due_us[k] = now + self.phase_us[k]

    def _limit(self, us: int) -> int:
        """A stream interval [us] (> 0) as the autopilot runs it: ArduPilot in whole milliseconds, at least
        its loop period / 0.8 (cap_message_interval); PX4 never faster than its cap."""
        if self.loop_period_us:
            ms = min(max(1, us // 1000), ARDUPILOT_MAX_INTERVAL_MS)
            if ms * ARDUPILOT_LOOP_SHARE < self.loop_period_us:
                ms = int(self.loop_period_us / ARDUPILOT_LOOP_SHARE)
            return ms * 1000
        return max(us, self.min_interval_us)

    def _interval_of_rate(self, hz: float) -> int:
        us = interval_us(hz)
        return self._limit(us) if us else 0

    def too_fast(self, msg_id: int, us: float) -> str | None:
        """ArduPilot's refusal of a SET_MESSAGE_INTERVAL (`us` finite, >= -1) faster than SCHED_LOOP_RATE allows:
        its STATUSTEXT, or None (accepted; also always on PX4 and without a loop rate)."""
        key = self.by_id.get(msg_id)
        if not self.loop_period_us or key is None or us < 0:
            return None
        # GCS_MAVLINK::set_message_interval: the interval in whole ms (0: the default rate's).
        ms = interval_us(self.rates_hz[key]) // 1000 if us == 0 else \
            1 if us < 1000 else min(int(us) // 1000, ARDUPILOT_MAX_INTERVAL_MS)
        if ms and ms * ARDUPILOT_LOOP_SHARE < self.loop_period_us:
            return f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE"
        return None

    def set_default_rate(self, key: str, hz: float) -> None:
        """A new default rate (the SIM_SR_* parameters): in force on every link at once."""
        self.rates_hz[key] = hz
        now = self.now_us()
        for sess in self.sessions:
            sess.interval_us[key] = self._interval_of_rate(hz) if key not in self.absent else 0
            sess.next_due_us[key] = now + self.phase_us[key]

    def send_due(self) -> None:
        """After a step: other systems' frames, then every stream due in autopilot time, status first, the state
        set last (PAYLOAD ends it)."""
        t = self.now_us()
        tick = self.tick() if self.tick is not None else None
        others = self.others() if self.others is not None else []
        for sess in self.sessions:
            due = []
            iv = sess.interval_us
            nd = sess.next_due_us
            for k in STREAM_ORDER:
                i = iv[k]
                if i and t >= nd[k]:
                    n = nd[k] + i
                    nd[k] = n if n > t else t + i
                    if tick is not None and k == "system_time":
                        continue  # the tick below is this stream's message
                    due.extend(self.message(k))
            held = sess.held
            if held is not None:
                held.send_frames(others)
                held.send_all(due)
                held.release(() if tick is None else (tick,))
                continue
            if tick is not None:
                due.append(tick)
            if others:
                link = sess.link
                frames = others + [link.pack(m) for m in due]
                link.write(frames, len(frames))
            elif due:
                sess.link.send_all(due)

    def release(self) -> None:
        """Real time, between steps: what the downlink delays have made due."""
        for sess in self.sessions:
            if sess.held is not None:
                sess.held.release()

    def send_state_set(self, state_msgs: dict) -> None:
        """The current state set of every streamed state message (the lockstep keep-alive), whether due or not,
        after everything a downlink delay still holds (autopilot time stands still meanwhile)."""
        for sess in self.sessions:
            msgs = [m for k in STATE_STREAMS if sess.interval_us[k] for m in state_msgs[k]]
            if self.tick is not None:
                msgs.append(self.tick())
            if sess.held is not None:
                sess.held.release_all(msgs)
            elif msgs:
                sess.link.send_all(msgs)

    def set_message_interval(self, sess: Session, msg_id: int, us: float) -> str | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: the stream key whose interval was set, None if `msg_id` is no stream.

        `us` (finite: the caller checked it) 0 restores the default rate, < 0 stops the stream.  The caller acks,
        then calls `start`.
        """
        key = self.by_id.get(msg_id)
        if key is None:
            return None
        if us == 0:
            iv = self._interval_of_rate(self.rates_hz[key])
        elif us < 0:
            iv = 0
        else:
            iv = self._limit(max(1, int(us)))
        sess.interval_us[key] = iv
        return key

    def start(self, sess: Session, key: str) -> None:
        """After a SET_MESSAGE_INTERVAL: the stream once at once (no deadlock in lockstep), then on its interval
        (shifted by its phase)."""
        iv = sess.interval_us[key]
        if iv:
            sess.link.send_all(self.message(key))
            sess.next_due_us[key] = self.now_us() + iv + self.phase_us[key]

    def message_interval(self, sess: Session, msg_id: int) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL: the interval [us] MESSAGE_INTERVAL reports (0: no such stream, -1: off)."""
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return HEARTBEAT_INTERVAL_US
        key = self.by_id.get(msg_id)
        return 0 if key is None else (sess.interval_us[key] or -1)

    def request_data_stream(self, sess: Session, msg) -> None:
        """REQUEST_DATA_STREAM (ArduPilot): a group of streams at one rate, or off; what starts is sent at once.

        With a loop rate, as ArduPilot: the interval is 1000 // rate whole ms (so above 1000 Hz the stream
        stops), then capped at the loop's limit, never refused.
        """
        sid = msg.req_stream_id
        keys = [k for g in DATA_STREAMS.values() for k in g] if sid == mavlink.MAV_DATA_STREAM_ALL \
            else DATA_STREAMS.get(sid, ())
        keys = [k for k in keys if k not in self.absent]
        rate = msg.req_message_rate if msg.start_stop else 0
        if self.loop_period_us:
            ms = 1000 // rate if rate > 0 else 0
            iv = self._limit(ms * 1000) if ms else 0
        else:
            iv = self._interval_of_rate(rate)
        now = self.now_us()
        out = []
        for k in keys:
            sess.interval_us[k] = iv
            sess.next_due_us[k] = now + iv + self.phase_us[k]
            if iv:
                out.extend(self.message(k))
        if out:
            sess.link.send_all(out)

