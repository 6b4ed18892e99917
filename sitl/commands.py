"""COMMAND_LONG / COMMAND_INT (and the SET_MODE message): each command checked, carried out and acked.

A refusal is acked with the personality's result (PX4 TEMPORARILY_REJECTED,
ArduPilot FAILED; DENIED for malformed parameters), counted in
``bad_commands`` and reported in a STATUSTEXT.  A command this SITL does not
implement is acked UNSUPPORTED and counted in ``unsupported_commands``.
"""

from __future__ import annotations

import math
from typing import Callable

from sitl import sensors
from sitl.streams import MSG_STREAM, Session, Streams, message_id
from slungload.io.dialect import mavlink

# MAV_CMD_COMPONENT_ARM_DISARM param2 = 21196 forces arming or disarming past the checks (common.xml, PX4).  The SITL
# takes it in both personalities; ArduPilot's own force-arm value, 2989, is not implemented.
FORCE_MAGIC = 21196


class Commands:
    """The command handlers of one autopilot; `say(severity, text, key)` reports, `flush_events()` sends the
    vehicle's events after a command changed something."""

    def __init__(self, vehicle, streams: Streams, counters: dict, say: Callable, flush_events: Callable,
                 heartbeat: Callable):
        self.vehicle = vehicle
        self.pers = vehicle.pers
        self.px4 = self.pers.name == "px4"
        self.streams = streams
        self.counters = counters
        self.say = say
        self.flush_events = flush_events
        self.heartbeat = heartbeat
        self._handlers = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._set_mode_command,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._capabilities,
        }

    def on_command(self, sess: Session, msg) -> None:
        """COMMAND_LONG or COMMAND_INT (whose x, y are integers: read as floats like the other parameters)."""
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        handler = self._handlers.get(cmd)
        if handler is None:
            self.counters["unsupported_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        handler(sess, msg, cmd, p)

    def on_set_mode(self, sess: Session, msg) -> None:
        """The SET_MODE message.  ArduPilot acks it with command = its message id (11); PX4 turns it into
        DO_SET_MODE."""
        cmd = mavlink.MAV_CMD_DO_SET_MODE if self.px4 else mavlink.MAVLINK_MSG_ID_SET_MODE
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._result(sess, msg, cmd, False, "set mode: only custom modes are supported",
                         mavlink.MAV_RESULT_DENIED)
            return
        self._set_mode(sess, msg, cmd, msg.custom_mode)

    # --- acks ----------------------------------------------------------------------------------------------------

    def _ack(self, sess, msg, command: int, result: int) -> None:
        sess.link.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()))

    def _result(self, sess, msg, cmd, ok: bool, reason: str, refused: int | None = None) -> None:
        if ok:
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self.counters["bad_commands"] += 1
            default = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED
            self._ack(sess, msg, cmd, default if refused is None else refused)
            self.say(mavlink.MAV_SEVERITY_CRITICAL, reason, key="cmd:" + reason[:24])
        self.flush_events()

    # --- flight --------------------------------------------------------------------------------------------------

    def _arm(self, sess, msg, cmd, p) -> None:
        force = abs(p[1] - FORCE_MAGIC) < 0.5
        if not math.isfinite(p[0]):
            return self._result(sess, msg, cmd, False, "arm: param1 not finite", mavlink.MAV_RESULT_DENIED)
        v = self.vehicle
        ok, reason = v.arm(force) if p[0] > 0.5 else v.disarm(force)
        self._result(sess, msg, cmd, ok, reason)

    def _set_mode_command(self, sess, msg, cmd, p) -> None:
        if not all(math.isfinite(x) for x in p[:3]):
            return self._result(sess, msg, cmd, False, "set mode: parameters not finite", mavlink.MAV_RESULT_DENIED)
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._result(sess, msg, cmd, False, "set mode: only custom modes are supported",
                                mavlink.MAV_RESULT_DENIED)
        self._set_mode(sess, msg, cmd, self.pers.custom_from_command(p[1], p[2]))

    def _set_mode(self, sess, msg, cmd, custom: int) -> None:
        mode = self.pers.by_custom(custom)
        if mode is None:
            name = self.pers.describe(custom)
            return self._result(sess, msg, cmd, False, f"Mode {name} not available in the SITL",
                                mavlink.MAV_RESULT_DENIED if self.px4 else mavlink.MAV_RESULT_FAILED)
        ok, reason = self.vehicle.set_mode(mode)
        self._result(sess, msg, cmd, ok, reason)

    def _takeoff(self, sess, msg, cmd, p) -> None:
        alt = p[6] if math.isfinite(p[6]) and p[6] > 0 else None  # param7: altitude, up
        ok, reason = self.vehicle.takeoff(alt)
        self._result(sess, msg, cmd, ok, reason)

    def _land(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.LAND" if self.px4 else "LAND"))
        self._result(sess, msg, cmd, ok, reason)

    def _rtl(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.RTL" if self.px4 else "RTL"))
        self._result(sess, msg, cmd, ok, reason)

    # --- messages ------------------------------------------------------------------------------------------------

    def _set_interval(self, sess, msg, cmd, p) -> None:
        mid = message_id(p[0])
        key = self.streams.set_message_interval(sess, mid, p[1])
        if key is None:
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
            self.say(mavlink.MAV_SEVERITY_WARNING, f"SET_MESSAGE_INTERVAL: message {mid} cannot be streamed",
                     key="interval")
            return
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        self.streams.start(sess, key)

    def _get_interval(self, sess, msg, cmd, p) -> None:
        mid = message_id(p[0])
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(mavlink.MAVLink_message_interval_message(mid, self.streams.message_interval(sess, mid)))

    def _one_message(self, mid: int):
        if mid in MSG_STREAM:
            return self.streams.message(MSG_STREAM[mid])
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return sensors.autopilot_version(self.px4)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        return None

    def _request_message(self, sess, msg, cmd, p) -> None:
        out = self._one_message(message_id(p[0]))
        if out is None:
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
            return
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(out)

    def _capabilities(self, sess, msg, cmd, p) -> None:
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(sensors.autopilot_version(self.px4))
