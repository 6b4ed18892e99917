"""MAVLink 2 signing for both programs: pymavlink's signing on a `Link`, with its gaps filled.

    key = keyfile.key_from_arguments(args)           # --signing-key FILE | --signing-passphrase-file FILE
    signing = Signing(key, timestamp=clock)          # one per program: all its links share the stream table
    signing.attach(link, link_id=0)                  # every frame sent is signed, every frame received checked
    signing.refused                                  # {"unsigned": n, "bad_signature": n, "replay": n}

The key files are `slungload.io.keyfile`'s.  The key is never printed: `Signing` keeps it out of its repr.

pymavlink signs what is sent (``MAVLink.signing.sign_outgoing``) and checks what arrives
(``MAVLink.check_signature``, then ``allow_unsigned_callback`` for a frame that failed or had no signature);
a refused frame is dropped as BAD_DATA ("Invalid signature", counted in ``link.stats.crc_errors``) and never
reaches the program.  What pymavlink leaves out is filled here:

- It moves a stream's timestamp before checking the signature: a frame forged with a timestamp far ahead
  would make every later frame of that stream (link id, system, component) look old, a denial of service
  without the key, and every forged stream an entry in its table.  Here the signature is checked first;
  only a good frame moves its stream's timestamp or adds a stream.
- It counts a replay (a timestamp that does not move forward, or a new stream more than a minute behind our
  clock) as a bad signature: refusals are counted here by reason.
- Its stream table belongs to one MAVLink object, one link: a frame captured on one link would be a new
  stream on another.  All links of one `Signing` share one table, as ArduPilot's ``signing_streams``.
- Its own timestamp only counts frames up from the initial one: with `timestamp` (a clock in signing units,
  10 us since 2015-01-01) it never falls behind that clock (the SITL passes its autopilot clock).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from functools import partial

from slungload.io.dialect import mavlink
from slungload.io.keyfile import KEY_BYTES

__all__ = ["REASONS", "Signing", "signing_timestamp"]

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the origin of signing timestamps
UNITS_PER_S = 100_000  # signing timestamps count 10 us
SIGNATURE_BYTES = 6
REASONS = ("unsigned", "bad_signature", "replay")
# Accepted unsigned whatever the policy, as ArduPilot's accept list: a radio modem's own reports cannot be signed.
RADIO_MESSAGES = frozenset((mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO))


def signing_timestamp(unix_s: float) -> int:
    """A signing timestamp [10 us since 2015-01-01] of a Unix time [s]."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * UNITS_PER_S))


# --- signing on links -----------------------------------------------------------------------------------------

class _ClockedSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state whose timestamp never falls behind `clock()` (signing units).

    pymavlink reads ``timestamp`` to stamp a frame (then adds one) and to judge a new stream's age; keeping
    the clock under it makes both follow the program's clock without touching pymavlink's packing.
    """

    def __init__(self, clock: Callable[[], int]):
        self._clock = clock
        self._stamp = 0
        super().__init__()

    @property
    def timestamp(self) -> int:
        return max(self._stamp, self._clock())

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._stamp = value


class Signing:
    """One key on one or several links: what is refused is counted by reason (`refused`).

    `allow_unsigned(msg_id)` says which messages are accepted without a good signature (besides the radio's
    own); `on_refused(reason, msg_id)` hears of each refusal (the SITL's STATUSTEXT, the companion's check that
    its autopilot signs).  `timestamp`: a clock in signing units; None: the wall clock at `attach` and one up
    per frame sent (pymavlink's default).
    """

    def __init__(self, key: bytes, *, timestamp: Callable[[], int] | None = None,
                 allow_unsigned: Callable[[int], bool] | None = None,
                 on_refused: Callable[[str, int], None] | None = None):
        if len(key) != KEY_BYTES:
            raise ValueError(f"a signing key has {KEY_BYTES} bytes")
        self._key = bytes(key)
        self._timestamp = timestamp
        self._allow = allow_unsigned or (lambda msg_id: False)
        self.on_refused = on_refused
        self.streams: dict = {}  # (link id, system, component) -> last timestamp: shared by every link
        self.refused = dict.fromkeys(REASONS, 0)
        self.accepted_unsigned = 0
        # message id -> (reason, source system, source component) of its latest refusal
        self.last_refused: dict[int, tuple[str, int, int]] = {}
        self._mavs: list = []
        self._pending: str | None = None  # why the frame being decoded failed its check (None: it had no signature)
        self._source = (0, 0)  # the source ids of the frame being decoded

    def __repr__(self) -> str:
        return f"Signing(links={len(self._mavs)}, refused={self.refused})"

    def attach(self, link, link_id: int) -> None:
        """Sign everything `link` sends (with `link_id`) and check everything it receives."""
        mav = link.mav
        if self._timestamp is not None:
            mav.signing = _ClockedSigning(self._timestamp)
        s = mav.signing
        s.secret_key = self._key
        s.link_id = link_id
        s.timestamp = self._timestamp() if self._timestamp is not None else signing_timestamp(time.time())
        s.sign_outgoing = True
        s.allow_unsigned_callback = self._accept_unsigned
        s.stream_timestamps = self.streams
        # pymavlink calls check_signature and decode through the object: the signature is checked here in the safe
        # order (see the module), and decode is seen first for the frame's source ids (the callback lacks them).
        mav.check_signature = partial(self._check, mav)
        mav.decode = partial(self._decode, mav)
        self._mavs.append(mav)

    def rekey(self, key: bytes | None) -> None:
        """A new key on every link (SETUP_SIGNING); None turns signing off."""
        for mav in self._mavs:
            s = mav.signing
            s.secret_key = key
            s.sign_outgoing = key is not None
        if key is not None:
            self._key = bytes(key)

    def advance(self, timestamp: int) -> None:
        """Stamp from at least `timestamp` on (SETUP_SIGNING's initial timestamp)."""
        for mav in self._mavs:
            mav.signing.timestamp = max(mav.signing.timestamp, timestamp)

    def _decode(self, mav, msgbuf):
        v2 = msgbuf[0] == mavlink.PROTOCOL_MARKER_V2
        self._source = (msgbuf[5], msgbuf[6]) if v2 else (msgbuf[3], msgbuf[4])
        return mavlink.MAVLink.decode(mav, msgbuf)

    def _check(self, mav, msgbuf, src_system: int, src_component: int) -> bool:
        digest = hashlib.sha256(self._key + bytes(msgbuf[:-SIGNATURE_BYTES])).digest()[:SIGNATURE_BYTES]
        if digest != bytes(msgbuf[-SIGNATURE_BYTES:]):
            self._pending = "bad_signature"
            return False
        # A good signature: pymavlink's own timestamp rules (forward only per stream; a new stream at most a
        # minute behind our clock) decide, and record it.
        if not mavlink.MAVLink.check_signature(mav, msgbuf, src_system, src_component):
            self._pending = "replay"
            return False
        return True

    def _accept_unsigned(self, mav, msg_id: int) -> bool:
        reason, self._pending = self._pending or "unsigned", None
        if msg_id in RADIO_MESSAGES or self._allow(msg_id):
            self.accepted_unsigned += 1
            return True
        self.refused[reason] += 1
        self.last_refused[msg_id] = (reason, *self._source)
        if self.on_refused is not None:
            self.on_refused(reason, msg_id)
        return False

