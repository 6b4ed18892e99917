"""One MAVLink 2 connection from an endpoint string: the helper the SITL and the companion share.

    link = open_link("udpout:127.0.0.1:14540", source_system=1, source_component=1, tlog="run/link.tlog")
    link.send(link.mav.heartbeat_encode(...))     # pack, write, log
    for msg in link.poll():                        # every message that arrived, none thrown away
        ...
    link.stats.crc_errors, link.stats.bad_frames   # bad input, counted
    link.close()

Endpoints are pymavlink's syntax (`slungload.io.endpoints` has the grammar and the loopback policy);
pymavlink's `mavutil` opens the transport.  pymavlink leaves a ``udpout`` socket unbound, so the kernel
would bind it to 0.0.0.0; it is bound to 127.0.0.1 first (to 0.0.0.0 only with ``allow_remote``).

Reading: `poll()` never blocks.  It drains the transport (each datagram, or
each chunk of a byte stream), feeds the bytes to pymavlink's parser and
returns every message decoded, in order.  Frames that fail (bad CRC,
malformed, bytes between frames) are counted in `stats` and dropped.
`recv_match` is not used: it throws away every message it does not match.
Waiting for input on several links: `slungload.io.waiter.InputWaiter`.

Logging: with ``tlog`` every message sent and received is appended to a
.tlog (`slungload.io.tlog`), streamed to disk by a background writer: logging never blocks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from slungload.errors import CompanionError
from slungload.io.dialect import mavlink, mavutil
from slungload.io.endpoints import (
    MAVLINK_NETWORK_KINDS, EndpointError, MavlinkEndpoint, is_loopback, parse_mavlink_endpoint,
)
from slungload.io.tlog import TlogWriter, wall_usec

__all__ = ["LinkError", "LinkStats", "Link", "open_link"]

STREAM_CHUNK = 4096  # bytes read per call from a byte stream (TCP, serial)
SEQ_HALF = 128  # a sequence number at most this far behind the newest is a late frame, not a wrap


class LinkError(CompanionError):
    """The endpoint is well formed but cannot be opened (port in use, no such device...)."""

    exit_code = 1


# --- where pymavlink has no public API ----------------------------------------------------------------------------
# mavutil's connection objects expose their socket only as the attribute `port` (a TCP listener's as `listen`, the
# peers an udpin has heard as `clients`), and its parser has no reset.  Every use of those internals is here.

def _socket(conn):
    """The connected socket of a mavutil UDP or TCP connection; None for a tcpin before its client."""
    return conn.port


def _bound_socket(conn):
    """The socket bound to the local address: a tcpin's listener, else the connection's socket."""
    return getattr(conn, "listen", None) or conn.port


def _has_peer(conn, kind: str) -> bool:
    """tcpin: a client is attached; udpin: a peer has been heard."""
    return conn.port is not None if kind == "tcpin" else bool(conn.clients)


def _bind_before_send(conn, host: str) -> None:
    """Bind a udpout socket before its first send: mavudp leaves it unbound, and the kernel would bind it to
    every interface."""
    conn.port.bind((host, 0))


def _listen_again(conn) -> None:
    """A tcpin client left (EOF): close its socket and watch the listener for the next one, as an autopilot's
    TCP port does.  mavtcpin does this itself only on a read error, not on EOF."""
    try:
        conn.port.close()
    except OSError:
        pass
    conn.port = None
    conn.fd = conn.listen.fileno()


def _drop_partial_frame(mav) -> None:
    """Forget the bytes of an unfinished frame in pymavlink's parser (the state `MAVLink.__init__` sets)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2


@dataclass
class LinkStats:
    """What crossed the link, and the bad input it dropped."""

    rx_messages: int = 0
    rx_bytes: int = 0
    tx_messages: int = 0
    tx_bytes: int = 0
    crc_errors: int = 0  # frames whose checksum (or signature) did not match
    bad_frames: int = 0  # malformed frames: bad length, bad flags, garbage between frames
    unknown_messages: int = 0  # well-formed frames of a message id the dialect lacks
    seq_lost: int = 0  # frames missing from the peers' sequence numbers (gaps not filled by a late frame)
    seq_late: int = 0  # frames behind a peer's newest sequence number: overtaken on the way, or duplicates
    tx_dropped: int = 0  # writes the transport could not take at once (a serial port that is not drained)
    _last_seq: dict = field(default_factory=dict, repr=False)
    _missing: dict = field(default_factory=dict, repr=False)  # source -> the sequence numbers a gap skipped

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def count_seq(self, src, seq: int) -> None:
        """A frame of `src` with sequence number `seq`: gaps ahead count lost, until a late frame fills them.

        A frame up to half the sequence range behind the newest came late (a reordering link, a radio's
        retry; in lockstep the SITL's tick overtakes its delayed streams): not 255 frames lost.  Sequence
        numbers wrap at 256, so a gap of more than 127 frames reads as late frames.
        """
        last = self._last_seq.get(src)
        if last is None:
            self._last_seq[src] = seq
            self._missing[src] = set()
            return
        missing = self._missing[src]
        ahead = (seq - last) & 0xFF
        if ahead == 0 or ahead > SEQ_HALF:
            self.seq_late += 1
            if seq in missing:
                missing.discard(seq)
                self.seq_lost -= 1
            return
        self.seq_lost += ahead - 1
        missing.update((last + k) & 0xFF for k in range(1, ahead))
        if missing:
            self._missing[src] = {x for x in missing if 0 < (seq - x) & 0xFF < SEQ_HALF}  # still fillable
        self._last_seq[src] = seq


class Link:
    """A MAVLink 2 connection: pack-and-send, non-blocking receive of every message, counters, .tlog.

    Use `open_link`; `mav` is pymavlink's MAVLink object (its ``*_encode``
    methods build messages; its ``seq`` and ids stamp what `send` packs).
    """

    def __init__(self, endpoint: MavlinkEndpoint, conn, tlog: TlogWriter | None):
        self.endpoint = endpoint
        self.conn = conn  # the pymavlink mavfile (transport)
        self.mav = conn.mav
        self.mav.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        self.stats = LinkStats()
        self.tlog = tlog
        self.closed = False
        self.peer_left = 0  # TCP clients that disconnected
        self._datagrams = endpoint.kind in ("udpin", "udpout")
        self._serial = endpoint.kind == "serial"
        if self._serial:
            os.set_blocking(conn.fd, False)
        self._read = self._read_datagram if self._datagrams else self._read_stream

    # --- sending -------------------------------------------------------------------------------------------------

    def pack(self, msg) -> bytes:
        """Pack `msg` with this link's ids and next sequence number (advancing it); nothing is written."""
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    def send(self, msg) -> None:
        """Pack and write one message."""
        self.write(self.pack(msg), 1)

    def send_all(self, msgs) -> None:
        """Pack several messages and write them at once (one datagram on UDP, as PX4 batches its streams)."""
        if msgs:
            frames = [self.pack(m) for m in msgs]
            self.write(frames, len(frames))

    def write(self, frames, count: int) -> None:
        """Write packed frame(s): bytes, or a list of bytes written together; each is logged."""
        single = isinstance(frames, (bytes, bytearray))
        data = frames if single else b"".join(frames)
        self.stats.tx_messages += count
        self.stats.tx_bytes += len(data)
        try:
            if self._serial:
                # pyserial's write retries EAGAIN forever (even with write_timeout 0): write to its non-blocking
                # descriptor directly, so a port nobody drains drops data instead of stalling the caller.
                n = os.write(self.conn.fd, data)
                if n < len(data):
                    self.stats.tx_dropped += 1
            else:
                self.conn.write(data)
        except Exception:  # noqa: BLE001 - OSError, pyserial's SerialTimeoutException: the write is lost
            self.stats.tx_dropped += 1
        # Logged after the write, so in lockstep the peer already works on it.
        if self.tlog is not None:
            if single:
                self.tlog.write(frames)
            else:
                self.tlog.write_all(frames)

    # --- receiving -----------------------------------------------------------------------------------------------

    def fileno(self) -> int | None:
        """A descriptor to select() on, or None (e.g. a TCP listener before its client)."""
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _read_datagram(self) -> bytes:
        try:
            data = self.conn.recv()  # one datagram; "" when none waits or the peer is not there (yet)
        except OSError:  # anything else the socket reports is not data either
            return b""
        return data or b""

    def _read_stream(self) -> bytes:
        conn = self.conn
        if self._serial:
            try:
                return conn.recv(STREAM_CHUNK) or b""
            except Exception:  # noqa: BLE001 - pyserial's SerialException: a port that went away
                return b""
        if self.endpoint.kind == "tcpin" and not _has_peer(conn, "tcpin"):
            conn.recv(0)  # accepts a waiting client, if any
            if not _has_peer(conn, "tcpin"):
                return b""
        # Read the socket itself: mavtcp prints and reconnects on EOF, and mavtcpin does not notice EOF.
        try:
            data = _socket(conn).recv(STREAM_CHUNK)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:  # a reset connection
            data = b""
        if not data and self.endpoint.kind == "tcpin":
            _listen_again(conn)
            self.peer_left += 1
        return data

    def poll(self, max_reads: int = 64) -> list:
        """Every message that has arrived, in order; never blocks.  Bad frames are counted, not returned."""
        out = []
        mav = self.mav
        for _ in range(max_reads):
            data = self._read()
            if not data:
                break
            self.stats.rx_bytes += len(data)
            msgs = mav.parse_buffer(data)
            if msgs:
                self._accept(msgs, out)
            if self._datagrams and mav.buf_len() > 0:
                # A datagram holds whole frames: a partial one left over is malformed, and carrying it
                # into the next datagram would corrupt that datagram's first (good) frame.
                self.stats.bad_frames += 1
                _drop_partial_frame(mav)
        return out

    def _accept(self, msgs, out) -> None:
        st = self.stats
        tlog = self.tlog
        usec = wall_usec() if tlog is not None else 0
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                reason = getattr(m, "reason", "") or ""
                if "CRC" in reason or "signature" in reason:
                    st.crc_errors += 1
                else:
                    st.bad_frames += 1
                continue
            if tlog is not None and kind != "SETUP_SIGNING":  # its payload is a signing key: never logged
                tlog.write(bytes(m.get_msgbuf()), usec)
            if kind.startswith("UNKNOWN_"):
                st.unknown_messages += 1
                continue
            st.count_seq((m.get_srcSystem(), m.get_srcComponent()), m.get_seq())
            st.rx_messages += 1
            out.append(m)

    # --- life ----------------------------------------------------------------------------------------------------

    @property
    def peer_connected(self) -> bool:
        """TCP: a client is attached.  UDP out/serial: always.  UDP in: a peer has been heard."""
        return _has_peer(self.conn, self.endpoint.kind) if self.endpoint.listens else True

    def local_address(self):
        """(host, port) the socket is bound to (handy with port 0), or None for serial."""
        if self._serial:
            return None
        try:
            return _bound_socket(self.conn).getsockname()
        except OSError:
            return None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.conn.close()
        except OSError:
            pass
        if self.tlog is not None:
            self.tlog.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_link(endpoint: str | MavlinkEndpoint, *, source_system: int, source_component: int, baud: int = 115200,
              allow_remote: bool = False, tlog=None) -> Link:
    """Open a MAVLink 2 link; raise EndpointError for a bad endpoint, LinkError if it cannot be opened.

    `tlog` is a path (appended to) or a TlogWriter (shared by several links of one thread), or None.
    """
    ep = endpoint if isinstance(endpoint, MavlinkEndpoint) else parse_mavlink_endpoint(endpoint, allow_remote)
    if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
        raise EndpointError(f"source ids out of range: system {source_system}, component {source_component}")
    if ep.kind == "serial" and not (isinstance(baud, int) and baud > 0):
        raise EndpointError(f"baud must be a positive integer, got {baud!r}")
    try:
        if ep.kind in MAVLINK_NETWORK_KINDS:
            # One connection attempt for tcp: a refused connect is an error to report, not to sleep over.
            retries = {"retries": 1} if ep.kind == "tcp" else {}
            conn = mavutil.mavlink_connection(f"{ep.kind}:{ep.host}:{ep.port}", source_system=source_system,
                                              source_component=source_component, **retries)
            if ep.kind == "udpout":
                _bind_before_send(conn, "0.0.0.0" if allow_remote and not is_loopback(ep.host) else "127.0.0.1")
        else:
            if not os.path.exists(ep.device):
                raise LinkError(f"cannot open {ep.device}: no such device")
            if os.path.isfile(ep.device):
                raise EndpointError(f"endpoint {ep.device!r} is a regular file, not a serial device")
            conn = mavutil.mavlink_connection(ep.device, baud=baud, source_system=source_system,
                                              source_component=source_component)
    except CompanionError:
        raise
    except OSError as exc:
        raise LinkError(f"cannot open {ep.text}: {exc.strerror or exc}") from None
    except Exception as exc:  # pyserial's SerialException and the like
        raise LinkError(f"cannot open {ep.text}: {exc}") from None
    writer = tlog if isinstance(tlog, TlogWriter) or tlog is None else TlogWriter(tlog, append=True)
    return Link(ep, conn, writer)
