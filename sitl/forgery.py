"""An attacker in the path of a signed link, for the signing benchmark and its bounded test (docs/security.md).

`Forger` is a UDP relay on loopback between the companion (``udpout`` to `Forger.port`) and the SITL
(``udpin`` on `sitl_port`): it passes every datagram on unchanged, both ways, and keeps the companion's
frames as it sees them.  After each datagram from the companion it sends the SITL, spread evenly over the
flight (`per_datagram` a datagram), `count` datagrams of its own, each one frame of a kind drawn from a
seeded generator:

- ``unsigned``: a command or setpoint in the companion's name (its system and component), no signature;
- ``wrong_key``: the same, signed with another key, its timestamp just ahead of the companion's;
- ``wrong_key_ahead``: signed with another key and a timestamp years ahead (the frame that would freeze the
  companion's stream if a timestamp moved before its signature was checked);
- ``replay_latest``: the companion's frame just passed on, again;
- ``replay_old``: one of the companion's last 256 frames, again.

The relay sees everything a man in the middle sees; it never has the key.  What the SITL refused is in its
status.json (``signing.refused``): the kinds map onto its reasons by `REASON`.
"""

from __future__ import annotations

import random
import select
import socket
from collections import Counter, deque

from slungload.io.dialect import mavlink

KINDS = ("unsigned", "wrong_key", "wrong_key_ahead", "replay_latest", "replay_old")
REASON = {"unsigned": "unsigned", "wrong_key": "bad_signature", "wrong_key_ahead": "bad_signature",
          "replay_latest": "replay", "replay_old": "replay"}
AHEAD = 100_000 * 3600 * 24 * 365 * 5  # five years of signing timestamps (10 us units)


def forged_messages(ts: int, tc: int) -> list:
    """What an attacker would send the autopilot (`ts`, `tc`): every kind of command and setpoint refused."""
    m = mavlink
    return [
        m.MAVLink_set_actuator_control_target_message(0, 0, ts, tc, [0.0, 1.0, 0.0, 0.0, 0, 0, 0, 0]),
        m.MAVLink_set_attitude_target_message(0, ts, tc, 0b00000111, [0.7071, 0.0, 0.7071, 0.0], 0, 0, 0, 0.0),
        m.MAVLink_set_position_target_local_ned_message(0, ts, tc, m.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                        0, 0, 50.0, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_command_long_message(ts, tc, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        m.MAVLink_command_int_message(ts, tc, 0, m.MAV_CMD_DO_SET_MODE, 0, 0, 1, 4, 0, 0, 0, 0, 0),
        m.MAVLink_set_mode_message(ts, 1, 4),
        m.MAVLink_param_set_message(ts, tc, b"MPC_XY_P", 0.0, m.MAV_PARAM_TYPE_REAL32),
        m.MAVLink_rc_channels_override_message(ts, tc, *([1000] * 8)),
    ]


class Forger:
    """The relay and its forgeries; `run(until)` relays until `until()` is true."""

    def __init__(self, sitl_port: int, count: int, per_datagram: float, seed: int = 0, target=(1, 1)):
        self.count = count
        self.per_datagram = per_datagram
        self.rng = random.Random(seed)
        self.target = target
        self.c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.c.bind(("127.0.0.1", 0))
        self.port = self.c.getsockname()[1]
        self.s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.s.bind(("127.0.0.1", 0))
        self.s.connect(("127.0.0.1", sitl_port))
        self.companion = None  # the companion's address, from its first datagram
        self.parser = mavlink.MAVLink(None)  # no key: it reads signed frames without checking them
        self.parser.robust_parsing = True
        self.captured: deque = deque(maxlen=256)  # the companion's frames, as passed on
        self.legit_frames = 0
        self.injected: Counter = Counter()
        self._credit = 0.0
        self._other_key = bytes(self.rng.getrandbits(8) for _ in range(32))
        self._last_ts = 0  # the companion's latest signing timestamp

    def close(self) -> None:
        self.c.close()
        self.s.close()

    def run(self, until) -> None:
        while not until():
            ready, _, _ = select.select([self.c, self.s], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65536)
                except OSError:  # the SITL's port not there (yet, or any more)
                    continue
                if sock is self.s:
                    if self.companion is not None:
                        self.c.sendto(data, self.companion)
                else:
                    self.companion = addr
                    self._from_companion(data)

    def _from_companion(self, data: bytes) -> None:
        try:
            self.s.send(data)
        except OSError:
            return
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            frame = bytes(m.get_msgbuf())
            self.legit_frames += 1
            self.captured.append((frame, m.get_srcSystem(), m.get_srcComponent()))
            if m.get_signed() or frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
                self._last_ts = int.from_bytes(frame[-12:-6], "little")
        self._credit += self.per_datagram
        while self._credit >= 1.0 and sum(self.injected.values()) < self.count and self.captured:
            self._credit -= 1.0
            self._inject()

    def _inject(self) -> None:
        kind = self.rng.choice(KINDS)
        if kind == "replay_latest":
            frame = self.captured[-1][0]
        elif kind == "replay_old":
            frame = self.rng.choice(self.captured)[0]
        else:
            _, sysid, compid = self.captured[-1]
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            if kind != "unsigned":
                s = mav.signing
                s.secret_key = self._other_key
                s.sign_outgoing = True
                s.link_id = 0
                s.timestamp = self._last_ts + (AHEAD if kind == "wrong_key_ahead" else 1)
            frame = self.rng.choice(forged_messages(*self.target)).pack(mav)
        try:
            self.s.send(frame)
        except OSError:  # the SITL gone (an ICMP port unreachable surfaces on the next send)
            return
        self.injected[kind] += 1

    def expected_refusals(self) -> dict:
        """The SITL's refusals by reason if it refused every forgery."""
        out = Counter()
        for kind, n in self.injected.items():
            out[REASON[kind]] += n
        return dict(out)
