"""One MAVLink 2 connection from an endpoint string: the helper the SITL and the companion share.

    link = open_link("udpout:127.0.0.1:14540", source_system=1, source_component=1, tlog="run/link.tlog")
    link.send(link.mav.heartbeat_encode(...))     # pack, write, log
    for msg in link.poll():                        # every message that arrived, none thrown away
        ...
    link.stats.crc_errors, link.stats.bad_frames   # bad input, counted
    link.close()

Endpoints (pymavlink's syntax; pymavlink's `mavutil` opens the transport):

* ``udpout:HOST:PORT`` sends to HOST:PORT and receives the replies.  pymavlink
  leaves the socket unbound, so the kernel would bind it to 0.0.0.0; it is
  bound to 127.0.0.1 first (to 0.0.0.0 only with ``allow_remote``).
* ``udpin:HOST:PORT`` listens; it replies to every peer it has heard from.
* ``tcpin:HOST:PORT`` listens for one TCP client; ``tcp:HOST:PORT`` connects.
* a serial device path (a real port, or a pty) at ``baud``.

Anything that would listen on, or bind to, an address other than loopback is
refused unless ``allow_remote=True``; UDP broadcast endpoints are always refused.

Reading: `poll()` never blocks.  It drains the transport (each datagram, or
each chunk of a byte stream), feeds the bytes to pymavlink's parser and
returns every message decoded, in order.  Frames that fail (bad CRC,
malformed, bytes between frames) are counted in `stats` and dropped.
`recv_match` is not used: it throws away every message it does not match.

Waiting: `InputWaiter(busy_poll).wait(fds, timeout)` blocks until a link
has input; with ``busy_poll`` it first polls without sleeping, for up to
BUSY_POLL_S.
A lockstep pair on two CPUs then sees each other's messages at once instead
of paying the wake-up of a sleeping process on another CPU, which on virtual
machines costs more than a whole simulation step (docs/performance.md).  It
costs a CPU per side while it spins: never for two busy-pollers on one CPU.

Logging: with ``tlog`` every message sent and received is appended to a
.tlog in pymavlink's format (8-byte big-endian microsecond wall-clock
timestamp, then the raw frame), which `mavutil.mavlink_connection(path)`
replays.
"""

from __future__ import annotations

import ipaddress
import os
import select
import socket
import struct
import time
from dataclasses import dataclass, field

from slungload.io.dialect import mavlink, mavutil

from slungload.errors import CompanionError  # noqa: E402

__all__ = ["mavlink", "Endpoint", "EndpointError", "LinkError", "LinkStats", "Link", "open_link", "parse_endpoint",
           "TlogWriter", "InputWaiter", "BUSY_POLL_S"]

STREAM_CHUNK = 4096  # bytes read per call from a byte stream (TCP, serial)
UDP_MAX = 65535
BUSY_POLL_S = 0.002  # lockstep peers answer within ~0.2 ms; past this the peer is stalled: sleep instead


class InputWaiter:
    """Waits until one of a set of descriptors has input: one `select.poll` object, rebuilt when the set
    changes (a TCP link's descriptor changes when its peer reconnects).

    With ``busy_poll`` the first BUSY_POLL_S of a wait poll without sleeping (see the module docstring).
    With no descriptor at all (a TCP listener before its client) a wait sleeps, at most ``idle_s``."""

    def __init__(self, busy_poll: bool = False, idle_s: float = 0.001):
        self.busy_s = BUSY_POLL_S if busy_poll else 0.0
        self.idle_s = idle_s
        self._fds: tuple = ()
        self._poller = None

    def wait(self, fds, timeout: float) -> None:
        """Return when a descriptor of `fds` is readable or `timeout` s have passed."""
        timeout = max(0.0, timeout)
        fds = tuple(fds)
        if not fds:
            time.sleep(min(timeout, self.idle_s))
            return
        if fds != self._fds:
            self._poller = select.poll()
            for fd in fds:
                self._poller.register(fd, select.POLLIN)
            self._fds = fds
        poller = self._poller
        if self.busy_s > 0.0:
            start = time.monotonic()
            end = start + min(self.busy_s, timeout)
            now = start
            while now < end:
                if poller.poll(0):
                    return
                now = time.monotonic()
            timeout -= now - start
            if timeout <= 0.0:
                return
        try:
            poller.poll(timeout * 1000.0)
        except (InterruptedError, ValueError, OSError):
            pass


class EndpointError(CompanionError):
    """An endpoint string that is malformed or not allowed (a bad argument)."""

    exit_code = 2


class LinkError(CompanionError):
    """The endpoint is well formed but cannot be opened (port in use, no such device...)."""

    exit_code = 1


@dataclass(frozen=True)
class Endpoint:
    """A parsed endpoint: ``kind`` is udpout, udpin, tcpin, tcp or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    text: str = ""

    @property
    def listens(self) -> bool:
        return self.kind in ("udpin", "tcpin")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_endpoint(text: str, allow_remote: bool = False) -> Endpoint:
    """Validate an endpoint string; raise EndpointError naming what is wrong."""
    if not isinstance(text, str) or not text:
        raise EndpointError("empty MAVLink endpoint")
    kind, sep, rest = text.partition(":")
    if kind in ("udpbcast", "mcast", "udp", "tcp+", "ws", "wss", "wsserver", "uds", "unix"):  # loopback-ok: a refusal (or its doc), not a use
        raise EndpointError(f"endpoint {text!r}: {kind}: is not supported "
                            "(use udpout:, udpin:, tcpin:, tcp: or a serial device path)")
    if kind in ("udpout", "udpin", "tcpin", "tcp") and sep:
        host, sep2, port_s = rest.rpartition(":")
        if not sep2 or not host:
            raise EndpointError(f"endpoint {text!r}: expected {kind}:HOST:PORT")
        try:
            port = int(port_s)
        except ValueError:
            raise EndpointError(f"endpoint {text!r}: port {port_s!r} is not a number") from None
        if not 0 <= port <= 65535 or (port == 0 and kind in ("udpout", "tcp")):
            raise EndpointError(f"endpoint {text!r}: port {port} out of range")
        if host not in ("localhost", "0.0.0.0") and not _looks_like_ip(host):
            raise EndpointError(f"endpoint {text!r}: host {host!r} must be an IPv4 address or localhost")
        if not allow_remote and not _is_loopback(host):
            raise EndpointError(f"endpoint {text!r}: {host} is not a loopback address; "
                                "only loopback is allowed unless remote endpoints are explicitly enabled")
        return Endpoint(kind=kind, host=host, port=port, text=text)
    if text.startswith("/") or text.startswith("."):
        return Endpoint(kind="serial", device=text, text=text)
    raise EndpointError(f"endpoint {text!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT, "
                        "tcp:HOST:PORT or a serial device path")


def _looks_like_ip(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        return False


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
    seq_lost: int = 0  # gaps in the peers' sequence numbers
    tx_dropped: int = 0  # writes the transport could not take at once (a serial port that is not drained)
    _last_seq: dict = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}


class TlogWriter:
    """Append frames to a .tlog: 8-byte big-endian microseconds, then the raw frame."""

    def __init__(self, path):
        self._fh = open(path, "ab")
        self._pack = struct.Struct(">Q").pack

    def write(self, frame: bytes, usec: int | None = None) -> None:
        if usec is None:
            usec = int(time.time() * 1.0e6)
        self._fh.write(self._pack(usec))
        self._fh.write(frame)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class Link:
    """A MAVLink 2 connection: pack-and-send, non-blocking receive of every message, counters, .tlog.

    Use `open_link`; `mav` is pymavlink's MAVLink object (its ``*_encode``
    methods build messages; its ``seq`` and ids stamp what `send` packs).
    """

    def __init__(self, endpoint: Endpoint, conn, tlog: TlogWriter | None):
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
            os.set_blocking(conn.port.fd, False)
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
                n = os.write(self.conn.port.fd, data)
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
                usec = int(time.time() * 1.0e6)
                for f in frames:
                    self.tlog.write(f, usec)

    # --- receiving -----------------------------------------------------------------------------------------------

    def fileno(self) -> int | None:
        """A descriptor to select() on, or None (e.g. a TCP listener before its client)."""
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _read_datagram(self) -> bytes:
        try:
            data = self.conn.port.recv(UDP_MAX) if not self.conn.udp_server else self.conn.recv()
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:  # ICMP port unreachable of a peer that is not there (yet): not data
            return b""
        return data or b""

    def _read_stream(self) -> bytes:
        conn = self.conn
        if self.endpoint.kind == "tcpin" and conn.port is None:
            conn.recv(0)  # accepts a waiting client, if any
            if conn.port is None:
                return b""
        sock = conn.port
        try:
            data = sock.read(STREAM_CHUNK) if self.endpoint.kind == "serial" else sock.recv(STREAM_CHUNK)
        except (BlockingIOError, InterruptedError):
            return b""
        except Exception:  # a reset connection or a serial port that went away
            data = b""
            if self.endpoint.kind == "serial":
                return b""
        if not data and self.endpoint.kind == "tcpin":
            # The client left (EOF): listen for the next one, as an autopilot's TCP port does.
            try:
                sock.close()
            except OSError:
                pass
            conn.port = None
            conn.fd = conn.listen.fileno()
            self.peer_left += 1
        return data or b""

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
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        return out

    def _accept(self, msgs, out) -> None:
        st = self.stats
        tlog = self.tlog
        usec = int(time.time() * 1.0e6) if tlog is not None else 0
        for m in msgs:
            mid = m._header.msgId if m._header is not None else -1
            if m.get_type() == "BAD_DATA":
                reason = getattr(m, "reason", "") or ""
                if "CRC" in reason or "signature" in reason:
                    st.crc_errors += 1
                else:
                    st.bad_frames += 1
                continue
            if tlog is not None:
                tlog.write(bytes(m.get_msgbuf()), usec)
            if mid < 0 or m.get_type().startswith("UNKNOWN_"):
                st.unknown_messages += 1
                continue
            src = (m._header.srcSystem, m._header.srcComponent)
            seq = m._header.seq
            last = st._last_seq.get(src)
            if last is not None:
                st.seq_lost += (seq - last - 1) & 0xFF
            st._last_seq[src] = seq
            st.rx_messages += 1
            out.append(m)

    # --- life ----------------------------------------------------------------------------------------------------

    @property
    def peer_connected(self) -> bool:
        """TCP: a client is attached.  UDP out/serial: always.  UDP in: a peer has been heard."""
        if self.endpoint.kind == "tcpin":
            return self.conn.port is not None
        if self.endpoint.kind == "udpin":
            return bool(self.conn.clients)
        return True

    def local_address(self):
        """(host, port) the socket is bound to (handy with port 0), or None for serial."""
        sock = getattr(self.conn, "listen", None) or getattr(self.conn, "port", None)
        try:
            return sock.getsockname()
        except (AttributeError, OSError):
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


def open_link(endpoint: str | Endpoint, *, source_system: int, source_component: int, baud: int = 115200,
              allow_remote: bool = False, tlog=None) -> Link:
    """Open a MAVLink 2 link; raise EndpointError for a bad endpoint, LinkError if it cannot be opened.

    `tlog` is a path (appended to) or a TlogWriter (shared by several links), or None.
    """
    ep = endpoint if isinstance(endpoint, Endpoint) else parse_endpoint(endpoint, allow_remote)
    if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
        raise EndpointError(f"source ids out of range: system {source_system}, component {source_component}")
    if ep.kind == "serial" and not (isinstance(baud, int) and baud > 0):
        raise EndpointError(f"baud must be a positive integer, got {baud!r}")
    try:
        if ep.kind == "udpout":
            conn = mavutil.mavlink_connection(f"udpout:{ep.host}:{ep.port}", source_system=source_system,
                                              source_component=source_component)
            # Bind before the first send, else the kernel binds the socket to every interface.
            conn.port.bind(("0.0.0.0" if allow_remote and not _is_loopback(ep.host) else "127.0.0.1", 0))
        elif ep.kind == "udpin":
            conn = mavutil.mavlink_connection(f"udpin:{ep.host}:{ep.port}", source_system=source_system,
                                              source_component=source_component)
        elif ep.kind == "tcpin":
            conn = mavutil.mavlink_connection(f"tcpin:{ep.host}:{ep.port}", source_system=source_system,
                                              source_component=source_component)
        elif ep.kind == "tcp":
            conn = mavutil.mavlink_connection(f"tcp:{ep.host}:{ep.port}", source_system=source_system,
                                              source_component=source_component, retries=1)
            conn.port.setblocking(False)
        else:
            if not os.path.exists(ep.device):
                raise LinkError(f"cannot open {ep.device}: no such device")
            if os.path.isfile(ep.device):
                raise EndpointError(f"endpoint {ep.device!r} is a regular file, not a serial device")
            conn = mavutil.mavlink_connection(ep.device, baud=baud, source_system=source_system,
                                              source_component=source_component)
    except CompanionError:
        raise
    except (OSError, socket.error) as exc:
        raise LinkError(f"cannot open {ep.text}: {exc.strerror or exc}") from None
    except Exception as exc:  # pyserial's SerialException and the like
        raise LinkError(f"cannot open {ep.text}: {exc}") from None
    writer = tlog if isinstance(tlog, TlogWriter) or tlog is None else TlogWriter(tlog)
    return Link(ep, conn, writer)
