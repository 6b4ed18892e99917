"""slungload.io.link, .endpoints, .waiter, .tlog: endpoint rules, loopback binding, every message dispatched, bad
input counted, .tlog, waiting for input."""

import os
import select
import socket
import threading
import time

import pytest

from slungload.io import waiter as waiter_module
from slungload.io.endpoints import EndpointError, check_zenoh_endpoint, is_loopback, parse_mavlink_endpoint
from slungload.io.dialect import mavlink
from slungload.io.link import LinkError, open_link
from slungload.io.tlog import TlogWriter
from slungload.io.waiter import InputWaiter
from slungload.io.dialect import mavutil


def wait_poll(link, n, timeout=10.0):
    got = []
    deadline = time.monotonic() + timeout
    while len(got) < n:
        if time.monotonic() > deadline:
            raise TimeoutError(f"expected {n} messages, got {len(got)}: {[m.get_type() for m in got]}")
        got += link.poll()
        time.sleep(0.005)
    return got


@pytest.fixture
def pair():
    server = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    client = open_link(f"udpout:127.0.0.1:{server.local_address()[1]}", source_system=255, source_component=190)
    try:
        yield server, client
    finally:
        client.close()
        server.close()


def hb():
    return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


def test_endpoints_are_loopback_unless_allowed():
    assert parse_mavlink_endpoint("udpout:127.0.0.1:14540").kind == "udpout"
    assert parse_mavlink_endpoint("tcpin:localhost:5760").port == 5760
    for bad in ("udpin:0.0.0.0:14540", "tcpin:0.0.0.0:5760", "udpout:10.0.0.2:14540", "udpbcast:127.0.0.255:1",  # loopback-ok: a refusal (or its doc), not a use
                "udp:127.0.0.1:1", "udpout:127.0.0.1:notaport", "udpout:127.0.0.1:70000", "bogus", ""):
        with pytest.raises(EndpointError):
            parse_mavlink_endpoint(bad)
    assert parse_mavlink_endpoint("udpin:0.0.0.0:14540", allow_remote=True).host == "0.0.0.0"  # loopback-ok: a refusal (or its doc), not a use
    with pytest.raises(EndpointError):
        parse_mavlink_endpoint("udpbcast:127.0.0.255:1", allow_remote=True)  # loopback-ok: a refusal (or its doc), not a use


def test_mavlink_and_zenoh_endpoints_share_one_loopback_policy():
    from slungload.errors import ConfigError

    for host in ("127.0.0.1", "127.3.4.5", "localhost"):
        assert is_loopback(host)
        assert parse_mavlink_endpoint(f"udpin:{host}:14540").host == host
        assert check_zenoh_endpoint(f"tcp/{host}:7447", "k")
    for host in ("0.0.0.0", "10.0.0.2", "example.com"):  # loopback-ok: refusals
        assert not is_loopback(host)
        with pytest.raises(EndpointError):
            parse_mavlink_endpoint(f"udpin:{host}:14540")
        with pytest.raises(ConfigError):
            check_zenoh_endpoint(f"tcp/{host}:7447", "k")
    assert is_loopback("::1") and check_zenoh_endpoint("tcp/[::1]:7447", "k")


def test_udpout_binds_loopback_before_sending(pair):
    _, client = pair
    assert client.local_address()[0] == "127.0.0.1"


def test_every_message_of_a_datagram_is_returned_in_order(pair):
    server, client = pair
    msgs = [hb(), mavlink.MAVLink_system_time_message(1, 2), mavlink.MAVLink_ping_message(3, 4, 0, 0)]
    client.send_all(msgs)  # one datagram
    got = wait_poll(server, 3)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "SYSTEM_TIME", "PING"]
    assert server.stats.rx_messages == 3 and client.stats.tx_messages == 3
    # The server answers the peer it heard from.
    server.send(hb())
    assert wait_poll(client, 1)[0].get_srcSystem() == 1


def test_bad_input_is_counted_and_does_not_corrupt_the_next_datagram(pair):
    server, client = pair
    good = client.pack(hb())
    bad_crc = bytearray(client.pack(hb()))
    bad_crc[-1] ^= 0xFF
    sock = client.conn.port
    addr = ("127.0.0.1", server.local_address()[1])
    sock.sendto(bytes(bad_crc), addr)
    sock.sendto(b"\x01\x02garbage" + good, addr)  # junk before a good frame
    sock.sendto(good[:7], addr)  # a truncated frame: must not swallow the next datagram's frame
    sock.sendto(good, addr)
    unknown = bytearray(good)
    unknown[7:10] = (0xAB, 0xCD, 0x00)  # an id no dialect has (CRC cannot be checked: counted as unknown)
    sock.sendto(bytes(unknown), addr)
    got = wait_poll(server, 2)
    time.sleep(0.05)
    got += server.poll()
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]
    st = server.stats
    assert st.crc_errors == 1
    assert st.bad_frames == 2  # the junk prefix and the truncated frame
    assert st.unknown_messages == 1


def test_tlog_holds_sent_and_received_and_pymavlink_replays_it(tmp_path):
    path = tmp_path / "s.tlog"
    server = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1, tlog=path)
    client = open_link(f"udpout:127.0.0.1:{server.local_address()[1]}", source_system=255, source_component=190)
    try:
        client.send(hb())
        wait_poll(server, 1)
        server.send(mavlink.MAVLink_system_time_message(5, 6))
        wait_poll(client, 1)
    finally:
        client.close()
        server.close()
    raw = path.read_bytes()
    assert int.from_bytes(raw[:8], "big") == pytest.approx(time.time() * 1e6, abs=60e6)
    log = mavutil.mavlink_connection(str(path))
    types = []
    while (m := log.recv_match()) is not None:
        types.append((m.get_type(), m.get_srcSystem()))
    assert types == [("HEARTBEAT", 255), ("SYSTEM_TIME", 1)]


def test_a_given_tlog_writer_starts_a_new_file_and_pymavlink_replays_it(tmp_path):
    path = tmp_path / "session.tlog"
    path.write_bytes(b"an older session")
    tlog = TlogWriter(path)  # the companion's: a new file, streamed during the flight
    server = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1, tlog=tlog)
    client = open_link(f"udpout:127.0.0.1:{server.local_address()[1]}", source_system=255, source_component=190)
    try:
        client.send_all([hb(), mavlink.MAVLink_system_time_message(1, 2)])
        wait_poll(server, 2)
        server.send(mavlink.MAVLink_ping_message(3, 4, 0, 0))
    finally:
        client.close()
        server.close()  # closes its tlog: the rest written, fsync
    assert tlog.stats()["written"] == 3 and tlog.stats()["dropped"] == 0
    log = mavutil.mavlink_connection(str(path))
    types = []
    while (m := log.recv_match()) is not None:
        types.append(m.get_type())
    assert types == ["HEARTBEAT", "SYSTEM_TIME", "PING"]


def test_open_errors_are_clean(tmp_path):
    holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
    holder.bind(("127.0.0.1", 0))
    holder.listen(1)
    try:
        with pytest.raises(LinkError, match="cannot open"):
            open_link(f"tcpin:127.0.0.1:{holder.getsockname()[1]}", source_system=1, source_component=1)
    finally:
        holder.close()
    with pytest.raises(LinkError, match="no such device"):
        open_link(str(tmp_path / "ttyNONE"), source_system=1, source_component=1)
    f = tmp_path / "plain"
    f.write_text("x")
    with pytest.raises(EndpointError, match="regular file"):
        open_link(str(f), source_system=1, source_component=1)
    assert os.environ["MAVLINK20"] == "1"


def test_tcp_client_can_leave_and_another_connect():
    server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    port = server.local_address()[1]
    try:
        for _ in range(2):
            c = open_link(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
            try:
                c.send(hb())
                assert wait_poll(server, 1)[0].get_type() == "HEARTBEAT"
            finally:
                c.close()
            deadline = time.monotonic() + 10
            while server.peer_connected:
                assert time.monotonic() < deadline, "server did not notice the client leaving"
                server.poll()
                time.sleep(0.01)
        assert server.peer_left == 2
    finally:
        server.close()


def readable(sock) -> bool:
    return bool(select.select([sock], [], [], 0)[0])


@pytest.mark.parametrize("busy_poll", [False, True])
def test_input_waiter_returns_on_input_or_at_the_timeout(busy_poll, monkeypatch):
    rx, rx2, tx = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3))
    for sk in (rx, rx2, tx):
        sk.bind(("127.0.0.1", 0))
    waiter = InputWaiter(busy_poll)
    try:
        t0 = time.monotonic()
        waiter.wait([rx.fileno()], 0.05)  # nothing comes: the whole timeout, busy part included
        assert time.monotonic() - t0 >= 0.05 - 1e-3
        # A wait returns with input there (the 30 s timeouts are never reached: each wait ends on its input).
        tx.sendto(b"x", rx.getsockname())
        waiter.wait([rx.fileno()], 30.0)
        assert readable(rx) and rx.recv(16) == b"x"
        # Input that comes after the busy part: the blocking part wakes on it.
        sender = threading.Timer(0.1, lambda: tx.sendto(b"y", rx.getsockname()))
        sender.start()
        waiter.wait([rx.fileno()], 30.0)
        assert readable(rx) and rx.recv(16) == b"y"
        sender.join()
        # Another descriptor set (a reconnected TCP link): the waiter watches the new one.
        tx.sendto(b"z", rx2.getsockname())
        waiter.wait([rx2.fileno()], 30.0)
        assert readable(rx2) and rx2.recv(16) == b"z"
    finally:
        for sk in (rx, rx2, tx):
            sk.close()
    # No descriptor (a TCP listener before its client): a short sleep of idle_s, not the whole timeout.
    slept = []
    monkeypatch.setattr(waiter_module, "sleep", slept.append)
    InputWaiter(busy_poll, idle_s=0.001).wait([], 0.5)
    InputWaiter(busy_poll, idle_s=0.001).wait([], 0.0002)
    assert slept == [0.001, 0.0002]
