"""The SITL's MAVLink 2 signing policy (``sitl --signing-key FILE``; docs/security.md).

With a key, every link signs every frame the SITL sends and refuses every frame that is unsigned, signed
with another key or replayed (`slungload.io.signing.Signing`): commands, parameter writes, mode changes,
setpoints, the RC override, arming.  A refused frame is dropped before dispatch (a refused setpoint does
not tick the lockstep clock), counted by reason (status.json ``signing``) and reported by a STATUSTEXT at
most once a second.  Timestamps are the autopilot clock (10 us units) from the wall time at start, the
signing epoch a GPS fix gives a real autopilot: in lockstep they follow the steps, not the wall clock.

``[sitl.signing] allow_unsigned_read = true`` accepts, as ArduPilot can accept some unsigned messages,
what lets an unsigned ground station look: heartbeats, parameter reads, TIMESYNC, PING, and the commands
that only ask for messages (REQUEST_MESSAGE, GET_MESSAGE_INTERVAL, REQUEST_AUTOPILOT_CAPABILITIES); any
other unsigned command is refused at dispatch (`admit`) and counted as unsigned.

SETUP_SIGNING (the key's 32 bytes and a timestamp) is accepted only signed with the current key and while
disarmed: it replaces the key on every link at once, and an all-zero key with timestamp 0 turns signing
off (MAVLink's rule).  Without a key it is refused: the SITL has no USB link, the one place PX4 and ArduPilot
take an unsigned key from.  Its frame is never written to a tlog (slungload.io.link).
"""

from __future__ import annotations

import time

from slungload.io.dialect import mavlink
from slungload.io.signing import RADIO_MESSAGES, Signing, signing_timestamp

# Accepted unsigned with allow_unsigned_read: they make the SITL send, never change what it does.
READ_MESSAGES = frozenset((
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_TIMESYNC, mavlink.MAVLINK_MSG_ID_PING, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME))
# Commands pass the frame check unsigned with allow_unsigned_read; only these are then handled (`admit`).
COMMAND_MESSAGES = frozenset((mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT))
READ_COMMANDS = frozenset((mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                           mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES))
REASON_TEXT = {"unsigned": "unsigned", "bad_signature": "wrongly signed", "replay": "replayed"}


class SitlSigning:
    """The key on every link of `ap` (a `sitl.autopilot.Autopilot`), its refusals reported through `ap.say`."""

    def __init__(self, key: bytes, ap, links, settings, start_unix_s: float | None = None):
        self.ap = ap
        self.allow_read = settings.allow_unsigned_read
        epoch = signing_timestamp(time.time() if start_unix_s is None else start_unix_s)
        self.signing = Signing(key, timestamp=lambda: epoch + ap.t_us // 10,
                               allow_unsigned=self._passes_unsigned, on_refused=self._refused)
        self.active = True
        self.setups = {"accepted": 0, "refused": 0}
        for i, link in enumerate(links):
            self.signing.attach(link, link_id=i)

    def _passes_unsigned(self, msg_id: int) -> bool:
        return self.allow_read and (msg_id in READ_MESSAGES or msg_id in COMMAND_MESSAGES)

    def _refused(self, reason: str, msg_id: int) -> None:
        # By message id, not name: a client reads a STATUSTEXT naming its setpoint message as about its own
        # stream (the companion's watchdog does), and a forgery in its name is not.
        total = sum(self.signing.refused.values())
        self.ap.say(mavlink.MAV_SEVERITY_WARNING, f"signing: refused {REASON_TEXT[reason]} msg {msg_id} "
                    f"({total} in all)", key="signing")

    def admit(self, msg) -> bool:
        """Whether a message that came unsigned (allowed by `allow_unsigned_read`) may be handled."""
        if not self.active or msg.get_signed():
            return True
        mid = msg.get_msgId()
        if mid in READ_MESSAGES or mid in RADIO_MESSAGES or (mid in COMMAND_MESSAGES and msg.command in READ_COMMANDS):
            return True
        self.signing.refused["unsigned"] += 1
        self._refused("unsigned", mid)
        return False

    def on_setup_signing(self, sess, msg) -> bool:
        """SETUP_SIGNING: a new key (or signing off) on every link, signed with the current key, disarmed."""
        if not (self.active and msg.get_signed()):
            return self._refuse_setup("not signed with the current key")
        if self.ap.vehicle.armed:
            return self._refuse_setup("armed")
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.signing.rekey(None)
            self.active = False
            text = "signing: off (SETUP_SIGNING with a zero key)"
        else:
            self.signing.rekey(key)
            self.signing.advance(msg.initial_timestamp)
            text = "signing: key replaced (SETUP_SIGNING)"
        self.setups["accepted"] += 1
        self.ap.say(mavlink.MAV_SEVERITY_NOTICE, text)
        return False

    def _refuse_setup(self, why: str) -> bool:
        self.setups["refused"] += 1
        self.ap.say(mavlink.MAV_SEVERITY_WARNING, f"signing: SETUP_SIGNING refused ({why})", key="signing_setup")
        return False

    def status(self) -> dict:
        """The counters of status.json."""
        return {"active": self.active, "refused": dict(self.signing.refused),
                "accepted_unsigned": self.signing.accepted_unsigned, "setup_signing": dict(self.setups)}


def refuse_setup_without_key(ap) -> bool:
    """SETUP_SIGNING to a SITL started without a key: refused (no link here is a trusted USB port)."""
    ap.counters["ignored_messages"] += 1
    ap.say(mavlink.MAV_SEVERITY_WARNING, "signing: SETUP_SIGNING refused (no key: start the SITL with "
           "--signing-key)", key="signing_setup")
    return False
