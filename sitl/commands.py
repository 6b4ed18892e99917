"""COMMAND_LONG / COMMAND_INT (and the SET_MODE message): each command checked, carried out and acked.

Every parameter a command reads is range-checked before anything is done or
acked (`command_args`): out of range (NaN, inf, not an integer where one is meant,
outside the values MAVLink defines) is acked DENIED, counted in
``bad_commands`` and reported in a STATUSTEXT naming the parameter; a
parameter the command does not read is ignored, as MAVLink says of unused
ones.  A command that is in range but refused (a mode, arming) is acked
with the personality's result (PX4 TEMPORARILY_REJECTED, ArduPilot FAILED),
counted in ``bad_commands`` and reported.  A command this SITL does not
implement is acked UNSUPPORTED and counted in ``unsupported_commands``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from sitl import sensors
from sitl.streams import Session, Streams
from slungload import frames
from slungload.io.dialect import mavlink

# MAV_CMD_COMPONENT_ARM_DISARM param2 = 21196 forces arming or disarming past the checks (common.xml, PX4);
# ArduPilot also takes 2989.
FORCE_MAGIC = 21196
ARDUPILOT_FORCE_MAGIC = 2989
MAX_MSG_ID = 2**24 - 1  # MAVLink 2 message ids are 24 bits
MAX_INTERVAL_US = 2**31 - 1  # MESSAGE_INTERVAL.interval_us is an int32


@dataclass(frozen=True)
class Arg:
    """A command parameter the SITL reads: `index` 0 is param1 (COMMAND_INT: 4 and 5 are x and y, 6 is z)."""

    index: int
    name: str
    lo: float = -math.inf
    hi: float = math.inf
    integer: bool = False
    choices: tuple = ()  # if given, the only values allowed
    unset_ok: bool = False  # NaN means "the default"

    def problem(self, v: float) -> str:
        """Why `v` is out of range, or ""."""
        if math.isnan(v) and self.unset_ok:
            return ""
        if self.choices:
            return "" if v in self.choices else f"{v:g} is not one of {', '.join(f'{c:g}' for c in self.choices)}"
        if not math.isfinite(v):
            return f"{v:g} is not finite"
        if self.integer and v != math.floor(v):
            return f"{v:g} is not an integer"
        if not self.lo <= v <= self.hi:
            return f"{v:g} outside [{self.lo:g}, {self.hi:g}]"
        return ""


def _message_id(index: int, hi: int = MAX_MSG_ID) -> Arg:
    return Arg(index, "message id", 0, hi, integer=True)


def command_args(px4: bool) -> dict:
    """The parameters each implemented command reads, per personality."""
    byte = dict(lo=0, hi=255, integer=True)
    return {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: (
            Arg(0, "arm", choices=(0.0, 1.0)),
            # NaN: unset (MAVSDK sends it), as PX4 and ArduPilot read it: not the magic number, not forced.
            Arg(1, "force", choices=(0.0, FORCE_MAGIC) if px4 else (0.0, FORCE_MAGIC, ARDUPILOT_FORCE_MAGIC),
                unset_ok=True)),
        # PX4: base mode, main mode, sub mode; ArduPilot: base mode, mode number (param3 unused).
        mavlink.MAV_CMD_DO_SET_MODE: (Arg(0, "base mode", **byte), Arg(1, "main mode", **byte),
                                      Arg(2, "sub mode", **byte)) if px4 else
                                     (Arg(0, "base mode", **byte), Arg(1, "mode", 0, 2**32 - 1, integer=True)),
        mavlink.MAV_CMD_NAV_TAKEOFF: (Arg(6, "altitude", 0.0, 10_000.0, unset_ok=True),),
        mavlink.MAV_CMD_NAV_LAND: (),
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: (),
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (_message_id(0), Arg(1, "interval", -1, MAX_INTERVAL_US)),
        # MESSAGE_INTERVAL.message_id is a uint16: a larger id could not even be answered.
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: (_message_id(0, 0xFFFF),),
        mavlink.MAV_CMD_REQUEST_MESSAGE: (_message_id(0),),
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: (Arg(0, "version", choices=(1.0,)),),
        mavlink.MAV_CMD_GET_HOME_POSITION: (),
    }


def command_name(cmd: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    return entry.name if entry is not None else f"command {cmd}"


class Commands:
    """The command handlers of one autopilot; `say(severity, text, key)` reports, `flush_events()` sends the
    vehicle's events after a command changed something."""

    def __init__(self, vehicle, streams: Streams, counters: dict, say: Callable, flush_events: Callable,
                 on_request: dict):
        self.vehicle = vehicle
        self.pers = vehicle.pers
        self.px4 = self.pers.name == "px4"
        self.streams = streams
        self.counters = counters
        self.say = say
        self.flush_events = flush_events
        self.on_request = on_request  # message id -> the message REQUEST_MESSAGE answers with (not a stream)
        self.args = command_args(self.px4)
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
            mavlink.MAV_CMD_GET_HOME_POSITION: self._home,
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
        for arg in self.args[cmd]:
            why = arg.problem(p[arg.index])
            if why:
                self.counters["bad_commands"] += 1
                self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
                self.say(mavlink.MAV_SEVERITY_WARNING, f"{command_name(cmd)}: param{arg.index + 1} ({arg.name}) "
                         f"{why}", key=f"cmd_range:{cmd}")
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
        force = p[1] in (FORCE_MAGIC, ARDUPILOT_FORCE_MAGIC)
        v = self.vehicle
        ok, reason = v.arm(force) if p[0] == 1 else v.disarm(force)
        self._result(sess, msg, cmd, ok, reason)

    def _set_mode_command(self, sess, msg, cmd, p) -> None:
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
        v = self.vehicle
        # param7: AMSL on PX4, above home on ArduCopter (slungload.frames.takeoff_z_up); NaN: the default.
        alt = None if math.isnan(p[6]) else frames.takeoff_z_up(self.pers.name, p[6], v.settings.home.alt,
                                                                v.home_ned[2])
        ok, reason = v.takeoff(alt)
        self._result(sess, msg, cmd, ok, reason)

    def _land(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.LAND" if self.px4 else "LAND"))
        self._result(sess, msg, cmd, ok, reason)

    def _rtl(self, sess, msg, cmd, p) -> None:
        ok, reason = self.vehicle.set_mode(self.pers.by_name("AUTO.RTL" if self.px4 else "RTL"))
        self._result(sess, msg, cmd, ok, reason)

    # --- messages ------------------------------------------------------------------------------------------------

    def _set_interval(self, sess, msg, cmd, p) -> None:
        mid = int(p[0])
        too_fast = self.streams.too_fast(mid, p[1])
        if too_fast:
            self.counters["bad_commands"] += 1
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
            self.say(mavlink.MAV_SEVERITY_INFO, too_fast, key=f"interval_fast:{mid}")
            return
        key = self.streams.set_message_interval(sess, mid, p[1])
        if key is None:
            self.counters["bad_commands"] += 1
            if self.px4:
                self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED)
                self.say(mavlink.MAV_SEVERITY_WARNING, f"SET_MESSAGE_INTERVAL: message {mid} cannot be streamed",
                         key="interval")
            else:  # GCS_MAVLINK::set_mavlink_message_id_interval's words and result
                self._ack(sess, msg, cmd, mavlink.MAV_RESULT_FAILED)
                self.say(mavlink.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({mid})", key=f"no_ap_message:{mid}")
            return
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        self.streams.start(sess, key)

    def _get_interval(self, sess, msg, cmd, p) -> None:
        mid = int(p[0])
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(mavlink.MAVLink_message_interval_message(mid, self.streams.message_interval(sess, mid)))

    def _one_message(self, mid: int):
        """What REQUEST_MESSAGE answers: the messages of a stream, or of a message sent on request; None."""
        key = self.streams.by_id.get(mid)
        if key is not None:
            return self.streams.message(key)
        make = self.on_request.get(mid)
        return None if make is None else (make(),)

    def _request_message(self, sess, msg, cmd, p) -> None:
        out = self._one_message(int(p[0]))
        if out is None:
            self.counters["bad_commands"] += 1
            # ArduPilot (handle_command_request_message): FAILED for a message it has no ap_message for.
            self._ack(sess, msg, cmd, mavlink.MAV_RESULT_DENIED if self.px4 else mavlink.MAV_RESULT_FAILED)
            return
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send_all(out)

    def _home(self, sess, msg, cmd, p) -> None:
        """MAV_CMD_GET_HOME_POSITION (deprecated for REQUEST_MESSAGE, still sent by clients): HOME_POSITION."""
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send_all(self.streams.message("home_position"))

    def _capabilities(self, sess, msg, cmd, p) -> None:
        self._ack(sess, msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        sess.link.send(sensors.autopilot_version(self.px4))
