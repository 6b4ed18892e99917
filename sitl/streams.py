"""Stream scheduling: which message goes out when, per link, in autopilot (boot) time.

Each link (`Session`) keeps its own intervals, as PX4 and ArduPilot keep them
per telemetry port.  `Streams` holds the rates at boot (``[sitl.streams]``,
sent at boot only if ``streams_at_boot``), answers SET_MESSAGE_INTERVAL,
GET_MESSAGE_INTERVAL and ArduPilot's REQUEST_DATA_STREAM, and after each step
sends what is due: status first, the state set last, ending with PAYLOAD.

In lockstep every step ends with SYSTEM_TIME on every link, due or not (`tick`): it is the lockstep clock,
the message a companion answers with its one setpoint of that period.  The streams may then come at any
rates and with any delay, and a period that delivers no state message still ends.  The system_time stream
is that message in lockstep, so it is not also sent as a stream.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from slungload.io.schema import STATE_STREAMS
from slungload.io.dialect import mavlink
from slungload.io.link import Link

STREAM_MSG = {"local_position_ned": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
              "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE,
              "attitude_quaternion": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
              "highres_imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
              "payload": mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
              "sys_status": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
              "system_time": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME}
MSG_STREAM = {v: k for k, v in STREAM_MSG.items()}
# Send order within one step: status first, the state set last, ending with PAYLOAD.
STREAM_ORDER = ("sys_status", "system_time") + STATE_STREAMS
# ArduPilot's REQUEST_DATA_STREAM groups, for the messages this SITL has.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("highres_imu",),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("sys_status",),
    mavlink.MAV_DATA_STREAM_POSITION: ("local_position_ned",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("attitude", "attitude_quaternion", "payload"),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("system_time",),
}
HEARTBEAT_INTERVAL_US = 1_000_000  # heartbeats are not a stream: always 1 Hz


@dataclass
class Session:
    """One link and its per-link stream state."""

    link: Link
    interval_us: dict = field(default_factory=dict)  # stream -> interval [us], 0 = off
    next_due_us: dict = field(default_factory=dict)


def interval_us(rate_hz: float) -> int:
    """The interval [us] of a rate [Hz]; 0 (off) for a rate <= 0."""
    return int(round(1e6 / rate_hz)) if rate_hz > 0 else 0


class Streams:
    """The stream intervals of every session and the sending of what is due.

    `message(key)` gives the message of a stream as it is now; `now_us()` the autopilot clock [us].
    """

    def __init__(self, sessions: list[Session], rates_hz: dict, at_boot: bool, message: Callable,
                 now_us: Callable[[], int], tick: Callable | None = None):
        self.sessions = sessions
        self.tick = tick  # lockstep: the message that ends every step (SYSTEM_TIME); None in real time
        self.rates_hz = rates_hz  # [sitl.streams], the rate a stream returns to on "default" (interval 0)
        self.message = message
        self.now_us = now_us
        for sess in sessions:
            for k in STREAM_ORDER:
                sess.interval_us[k] = interval_us(rates_hz[k] if at_boot else 0.0)
                sess.next_due_us[k] = 0

    def set_default_rate(self, key: str, hz: float) -> None:
        """A new default rate (the SIM_SR_* parameters): in force on every link at once."""
        self.rates_hz[key] = hz
        now = self.now_us()
        for sess in self.sessions:
            sess.interval_us[key] = interval_us(hz)
            sess.next_due_us[key] = now

    def send_due(self) -> None:
        """After a step: every stream due in autopilot time, status first, the state set last (PAYLOAD ends it)."""
        t = self.now_us()
        tick = self.tick() if self.tick is not None else None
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
                    due.append(self.message(k))
            if tick is not None:
                due.append(tick)
            if due:
                sess.link.send_all(due)

    def send_state_set(self, state_msgs: dict) -> None:
        """The current state set of every streamed state message (the lockstep keep-alive), whether due or not."""
        for sess in self.sessions:
            msgs = [state_msgs[k] for k in STATE_STREAMS if sess.interval_us[k]]
            if self.tick is not None:
                msgs.append(self.tick())
            if msgs:
                sess.link.send_all(msgs)

    def set_message_interval(self, sess: Session, msg_id: int, us: float) -> str | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: the stream key whose interval was set, None if `msg_id` is no stream.

        `us` (finite: the caller checked it) 0 restores the default rate, < 0 stops the stream.  The caller acks,
        then calls `start`.
        """
        key = MSG_STREAM.get(msg_id)
        if key is None:
            return None
        if us == 0:
            iv = interval_us(self.rates_hz[key])
        elif us < 0:
            iv = 0
        else:
            iv = max(1, int(us))
        sess.interval_us[key] = iv
        return key

    def start(self, sess: Session, key: str) -> None:
        """After a SET_MESSAGE_INTERVAL: the stream once at once (no deadlock in lockstep), then on its interval."""
        iv = sess.interval_us[key]
        if iv:
            sess.link.send(self.message(key))
            sess.next_due_us[key] = self.now_us() + iv

    def message_interval(self, sess: Session, msg_id: int) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL: the interval [us] MESSAGE_INTERVAL reports (0: no such stream, -1: off)."""
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return HEARTBEAT_INTERVAL_US
        key = MSG_STREAM.get(msg_id)
        return 0 if key is None else (sess.interval_us[key] or -1)

    def request_data_stream(self, sess: Session, msg) -> None:
        """REQUEST_DATA_STREAM (ArduPilot): a group of streams at one rate, or off; what starts is sent at once."""
        sid = msg.req_stream_id
        keys = [k for g in DATA_STREAMS.values() for k in g] if sid == mavlink.MAV_DATA_STREAM_ALL \
            else DATA_STREAMS.get(sid, ())
        rate = msg.req_message_rate if msg.start_stop else 0
        now = self.now_us()
        out = []
        for k in keys:
            sess.interval_us[k] = interval_us(rate)
            sess.next_due_us[k] = now + sess.interval_us[k]
            if rate:
                out.append(self.message(k))
        if out:
            sess.link.send_all(out)

