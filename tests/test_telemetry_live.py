"""Telemetry through real zenoh sessions on loopback: fan-out, late joiners, restarts, no router, malformed
payloads, and `companion router` / `companion monitor` as subprocesses.

Every test uses its own free TCP port (never 7447), every wait has a deadline
that raises, and every subprocess is stopped by its pid on every exit path.
Nothing here asserts a timing: timings are in `companion bench telemetry`.
"""

import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.controllers.base import Command
from companion.ground.board import Board
from companion.ground.listener import Listener
from companion.ground.recording import FORMAT
from companion.ground.screen import Style, render
from companion.telemetry import LoopTiming, TelemetryPublisher
from slungload.references import REF_SIZE
from slungload.io.ports import free_tcp_port
from slungload.io.telemetry import TelemetryConfig, TruthPublisher, encode, state_body, zenoh_config

ROOT = Path(__file__).resolve().parent.parent
DT = 0.004  # 250 Hz
CMD = Command(u1=6.86, tau=0.001, s=0.01, sigma=math.nan, e_F=1e-3, e_z=-1e-3, sat_u1=False, sat_tau=False)
REF = np.zeros(REF_SIZE)


def wait_until(pred, timeout: float, what: str, step: float = 0.02):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)


@contextmanager
def router(endpoint: str):
    session = zenoh.open(zenoh_config("router", listen=(endpoint,)))
    try:
        yield session
    finally:
        session.close()


@contextmanager
def listeners(endpoint: str, n: int = 1, stale_after: float = 1.0, mode: str = "client"):
    """`n` monitors' receiving code (Board + Listener), each with the list of samples it accepted."""
    boards = [Board(stale_after=stale_after) for _ in range(n)]
    received = [[] for _ in range(n)]
    ls = [Listener(b, (endpoint,), mode, on_sample=got.append) for b, got in zip(boards, received)]
    try:
        for li in ls:
            wait_until(lambda: li.wait_subscribed(0) and li.connected, 15, "the monitor to connect")
        yield boards, received
    finally:
        for li in ls:
            li.close()


class Loop:
    """A fake 250 Hz control loop that publishes every step, paced on the monotonic clock while `paced` (unpaced,
    the sample times still advance by DT a step, so every step is due at the default rates)."""

    def __init__(self, pub: TelemetryPublisher):
        self.pub, self.k, self.next, self.paced = pub, 0, time.monotonic(), True

    def step(self, n: int = 1):
        for _ in range(n):
            t = self.k * DT
            state = np.array([t, 0.1, 2.0, 0.0, 0.01, 0.0, 0.02, 0.0])
            self.pub.publish_step(t, state, REF, CMD, LoopTiming(DT, 1e-4, 0))
            self.k += 1
            if not self.paced:
                continue
            self.next += DT
            delay = self.next - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def step_until(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            self.step(5)


def cfg(endpoint: str, **kw) -> TelemetryConfig:
    return TelemetryConfig(connect=(endpoint,), **kw)


# ------------------------------------------------------------------------------------------------------ in-process

def test_one_publisher_three_monitors_each_get_every_sample():
    # Delivery is counted exactly, independent of the machine's load: the loop publishes in bursts of BURST
    # steps (each burst a few kB, far below what zenoh's transmission queues hold, so its congestion control
    # never has a reason to drop) and waits for every monitor to have the burst before the next one.  The
    # delivered fraction at 250 Hz, under load, is measured by `companion bench telemetry`.
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    BURST, BURSTS = 10, 20

    def seqs(got, topic):
        return {d["seq"] for d in list(got) if d["topic"] == topic}

    with router(ep), listeners(ep, 3) as (boards, received):
        # flush_interval = 0: the sender thread is woken by each burst instead of looking every 10 ms.
        pub = TelemetryPublisher(cfg(ep, flush_interval=0.0), "fan")
        try:
            loop = Loop(pub)
            # Warm-up at 250 Hz: until every monitor hears the publisher (routes are set up once its session
            # joins), and has everything published so far (nothing is in flight when the bursts begin).
            loop.step_until(lambda: all(seqs(got, "state") and seqs(got, "control") for got in received), 15,
                            "all monitors to hear the publisher")
            warm = loop.k - 1
            wait_until(lambda: all(max(seqs(got, t)) >= warm for got in received for t in ("state", "control")),
                       15, "the warm-up samples to arrive")
            loop.paced = False
            first = loop.k  # every step is due at 250 Hz: step k is sample number k on state and control
            for _ in range(BURSTS):
                loop.step(BURST)
                last = loop.k - 1
                wait_until(lambda: all(last in seqs(got, t) for got in received for t in ("state", "control")),
                           15, f"every monitor to receive sample {last}")
        finally:
            pub.close()
    for i, got in enumerate(received):
        for topic in ("state", "control"):
            missing = set(range(first, last + 1)) - seqs(got, topic)
            assert not missing, f"monitor {i} lost {topic} samples {sorted(missing)}"
        assert boards[i].malformed == 0 and boards[i].vehicles["fan"].stream("companion").topics["state"].lost == 0
    assert pub.stats()["dropped"] == 0


def test_a_monitor_that_joins_late_sees_the_data_and_the_repeated_status():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep):
        # flush_interval = 0: the loop wakes the sender at every step (the other hand-off; the default polls).
        pub = TelemetryPublisher(cfg(ep, rates={"status": 5.0, "timing": 10.0}, flush_interval=0.0), "late")
        try:
            pub.status(link="up", session="active", mode="offboard", armed=True)
            loop = Loop(pub)
            loop.step(250)  # 1 s before anyone listens
            with listeners(ep) as ((board,), _):
                loop.step_until(lambda: "late" in board.vehicles and board.vehicles["late"].latest("status")
                                and board.vehicles["late"].latest("timing"), 15, "state, status and timing")
                v = board.vehicles["late"]
                status = v.latest("status")
                assert (status["link"], status["session"], status["mode"], status["armed"]) == \
                       ("up", "active", "offboard", True)
                assert v.latest("state")["t"] > 1.0 - 1e-9 and v.stream("companion").topics["state"].lost == 0
                text = render(board, time.monotonic(), ep, True, Style(False, False))
                assert "companion LIVE" in text and "mode offboard" in text
                # A step the caller got wrong (a 3-value state) is skipped and counted; publishing goes on.
                pub.publish_step(loop.k * DT, np.zeros(3), REF, CMD)
                loop.k += 1
                seq = v.latest("state")["seq"]
                loop.step_until(lambda: v.latest("state")["seq"] > seq + 10, 15, "publishing to go on")
                assert pub.stats()["dropped"] == 1 and board.malformed == 0
        finally:
            pub.close()


def test_a_3d_step_reaches_the_monitor_with_every_field_and_the_dashboard_shows_it():
    from tests.test_telemetry import CMD3D, EAST8, ERR3D, EST3D, NORTH8, REF3D, YAW, check_3d_samples, state3d

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep), listeners(ep) as ((board,), _):
        pub = TelemetryPublisher(cfg(ep), "uav3d")
        try:
            s3, k = state3d(), [0]

            def step():
                for _ in range(5):
                    pub.publish_step3d(k[0] * DT, s3, (np.array(NORTH8), np.array(EAST8), YAW, 0.01), REF3D, CMD3D,
                                       ERR3D, EST3D, LoopTiming(DT, 1e-4, 0))
                    k[0] += 1
                time.sleep(DT)
                v = board.vehicles.get("uav3d")
                return v is not None and all(v.latest(t) for t in ("state", "reference", "control"))

            wait_until(step, 15, "the 3D samples")
            v = board.vehicles["uav3d"]
            check_3d_samples(v.latest("state"), v.latest("reference"), v.latest("control"))
            assert board.malformed == 0 and pub.stats()["dropped"] == 0
            board.sample_history()
            text = render(board, time.monotonic(), ep, True, Style(False, False), 200)
            assert "pos    N +0.500  E -0.300  D -2.000 m" in text
        finally:
            pub.close()


def test_a_monitor_that_joins_after_the_status_and_events_were_sent_still_shows_them():
    # The status repeat is made too rare to arrive during the test (once every 1000 s), and the publisher
    # sends nothing after the monitor joins: only its queryable can tell the monitor the mode and the events.
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep):
        pub = TelemetryPublisher(cfg(ep, rates={"status": 0.001}), "joiner")
        try:
            wait_until(lambda: pub.stats()["connected"], 15, "the publisher to connect")
            pub.status(link="up", session="flying", mode="OFFBOARD", armed=True)
            for text in ("connected", "takeoff", "flying"):
                pub.event(text, "info")
            pub.event("Mode OFFBOARD", "info", origin="autopilot")
            wait_until(lambda: pub.stats()["published"] >= 5 and pub.stats()["queued"] == 0, 15, "the publishing")
            with listeners(ep) as ((board,), (got,)):
                wait_until(lambda: "joiner" in board.vehicles and len(board.vehicles["joiner"].events) == 4
                           and board.vehicles["joiner"].latest("status"), 15, "the status and the events")
                text = render(board, time.monotonic(), ep, True, Style(False, False), 200)
                run = pub.stats()["run"]
                assert "mode OFFBOARD" in text and "armed yes" in text and "session flying" in text
                assert [e.sample["text"] for e in board.vehicles["joiner"].events] == \
                       ["connected", "takeoff", "flying", "Mode OFFBOARD"]
                assert f"companion {run}: takeoff" in text and f"autopilot via companion {run}: Mode OFFBOARD" in text
                assert sorted(d["topic"] for d in got) == ["events"] * 4 + ["status"]  # each once
        finally:
            pub.close()


def test_a_running_monitor_asks_a_new_publisher_for_its_opening_events_and_shows_each_once():
    # The lockstep demo's case: the monitor runs first; a new publisher says things at once, possibly before
    # zenoh's routes to it are set up.  The monitor asks each new run for what it said; each event, heard
    # live or in the answer, is taken once.
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep):
        board, got = Board(), []
        listener = Listener(board, (ep,), on_sample=got.append)
        truth = None
        try:
            wait_until(lambda: listener.connected and listener.answered == 1, 15, "the monitor's first query")
            truth = TruthPublisher(cfg(ep), "opening")
            for k in range(10):
                truth.event(f"boot {k}", "info")
            k = 0

            def physics():
                nonlocal k
                truth.publish(k * 0.004, np.zeros(8))
                k += 1
                time.sleep(0.004)
                return "opening" in board.vehicles and len(board.vehicles["opening"].events) == 10 \
                    and listener.answered == 2

            wait_until(physics, 30, "the ten opening events and the answer of the new run", step=0)
            assert listener.queries == 2  # on connecting, and for the new run
            run = truth.stats()["run"]
            events = [d for d in list(got) if d["topic"] == "events"]
            assert sorted(d["seq"] for d in events) == list(range(10))  # each once, live or answered
            assert all(d["origin"] == "sitl" and d["run"] == run for d in events)
            text = render(board, time.monotonic(), ep, True, Style(False, False), 200)
            assert f"sitl {run}: boot 9" in text and "sitl: sitl" not in text
        finally:
            listener.close()
            if truth is not None:
                truth.close()


def test_after_the_router_comes_back_the_monitor_gets_what_was_said_meanwhile():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    board = Board()
    listener = Listener(board, (ep,))
    pub = TelemetryPublisher(cfg(ep), "outage")
    try:
        with router(ep):
            wait_until(lambda: listener.connected and pub.stats()["connected"], 20, "both to connect")
            pub.event("before", "info")
            wait_until(lambda: "outage" in board.vehicles and board.vehicles["outage"].events, 15, "the first event")
        wait_until(lambda: not listener.connected, 15, "the monitor to notice the router is gone")
        pub.event("during", "warning")  # published into nowhere: no router
        pub.status(mode="LOITER")
        wait_until(lambda: pub.stats()["queued"] == 0, 15, "the publisher to hand them to zenoh")
        with router(ep):
            wait_until(lambda: [e.sample["text"] for e in board.vehicles["outage"].events] == ["before", "during"]
                       and (board.vehicles["outage"].latest("status") or {}).get("mode") == "LOITER", 30,
                       "the event and the status from the outage, after reconnecting")
    finally:
        listener.close()
        pub.close()


def test_two_live_publishers_under_one_vehicle_id_are_shown_as_a_conflict():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep), listeners(ep) as ((board,), _):
        a, b = TelemetryPublisher(cfg(ep), "twin"), TelemetryPublisher(cfg(ep), "twin")
        try:
            la, lb = Loop(a), Loop(b)

            def both():
                la.step(2)
                lb.step(2)
                v = board.vehicles.get("twin")
                return v is not None and "companion" in v.conflicts(time.monotonic(), board.stale_after)

            wait_until(both, 30, "the conflict", step=0)
            v = board.vehicles["twin"]
            runs = {s.run for s in v.conflicts(time.monotonic(), board.stale_after)["companion"]}
            assert runs == {a.stats()["run"], b.stats()["run"]} and v.restarts["companion"] == 0
            text = render(board, time.monotonic(), ep, True, Style(False, False), 300)
            assert "CONFLICT: 2 live companion runs publish as twin" in text and "restarts" not in text
            for run in runs:
                assert v.streams[("companion", run)].topics["state"].lost == 0  # each run's own sequence
        finally:
            a.close()
            b.close()


def test_the_status_follows_the_vehicles_mode_when_someone_else_changes_it():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    heartbeat = {"mode": "POSCTL", "armed": True}
    with router(ep), listeners(ep) as ((board,), _):
        pub = TelemetryPublisher(cfg(ep, rates={"status": 0.001}), "follow")
        try:
            pub.follow_status(lambda: dict(heartbeat))

            def mode():
                v = board.vehicles.get("follow")
                status = v.latest("status") if v else None
                return status and status["mode"]

            wait_until(lambda: mode() == "POSCTL", 15, "the first reading")
            pub.status(session="flying", mode="OFFBOARD")  # what the companion asked for ...
            heartbeat["mode"] = "OFFBOARD"  # ... and the vehicle confirms
            wait_until(lambda: mode() == "OFFBOARD", 15, "OFFBOARD")
            heartbeat["mode"] = "LOITER"  # a ground station takes over: nobody calls status()
            wait_until(lambda: mode() == "LOITER", 15, "LOITER")
            assert "mode LOITER" in render(board, time.monotonic(), ep, True, Style(False, False))
            # A mode announced ahead of a heartbeat that never confirms it gives way to the heartbeat.
            pub.status(mode="AUTO.LAND")
            wait_until(lambda: mode() == "AUTO.LAND", 15, "the announced mode")
            wait_until(lambda: mode() == "LOITER", 15, "the heartbeat's mode again")
            assert board.vehicles["follow"].latest("status")["session"] == "flying"
        finally:
            pub.close()


def test_a_restarted_publisher_is_shown_stale_then_live_again():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep), listeners(ep, stale_after=0.5) as ((board,), _):
        first = TelemetryPublisher(cfg(ep), "phoenix")
        try:
            Loop(first).step_until(lambda: "phoenix" in board.vehicles, 15, "the first run")
        finally:
            first.close()  # the companion dies
        v = board.vehicles["phoenix"]
        run1 = v.stream("companion").run
        wait_until(lambda: v.source_state("companion", time.monotonic(), 0.5) == "stale", 10, "stale")
        assert "companion STALE" in render(board, time.monotonic(), ep, True, Style(False, False))
        second = TelemetryPublisher(cfg(ep), "phoenix")  # ... and comes back with a new run
        try:
            Loop(second).step_until(lambda: v.stream("companion").run != run1 and
                                    v.source_state("companion", time.monotonic(), 0.5) == "live", 15, "recovery")
        finally:
            second.close()
        assert v.restarts["companion"] == 1 and v.stream("companion").run == second.stats()["run"]
        assert "companion LIVE" in render(board, v.stream("companion").last_rx, ep, True, Style(False, False))


def test_without_a_router_publishing_neither_hangs_nor_crashes_and_connects_when_one_appears(caplog):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    caplog.set_level(logging.WARNING, logger="slungload.io.telemetry")
    pub = TelemetryPublisher(cfg(ep), "lonely")
    truth = TruthPublisher(cfg(ep), "lonely")
    try:
        loop = Loop(pub)
        loop.step(400)  # 1.6 s, over a retry or two
        pub.status(link="down")
        pub.event("no router yet", "warning")
        truth.publish(0.0, np.zeros(8))
        s = pub.stats()
        assert not s["connected"] and s["published"] == 0 and s["dropped"] > 0 and s["error"]
        unreachable = [r for r in caplog.records if "cannot reach zenoh" in r.getMessage()
                       and "companion lonely" in r.getMessage()]
        assert len(unreachable) == 1  # reported once, not once per retry
        with router(ep), listeners(ep) as ((board,), _):
            loop.step_until(lambda: "lonely" in board.vehicles and board.vehicles["lonely"].latest("state")
                            and board.vehicles["lonely"].latest("status"), 20,
                            "the publisher to connect to the new router, and its status")
            assert pub.stats()["connected"]
            assert board.vehicles["lonely"].latest("status")["link"] == "down"  # set while no router: kept
            # The event of that time was never published, but the publisher kept it for queries.
            wait_until(lambda: [e.sample["text"] for e in board.vehicles["lonely"].events] == ["no router yet"], 15,
                       "the event from before the router, through the query")
            assert any("connected to zenoh" in r.getMessage() for r in caplog.records)
    finally:
        pub.close()
        truth.close()
    assert not pub._sender._thread.is_alive() and not truth._sender._thread.is_alive()


def test_a_peer_without_anyone_to_talk_to_reports_once_and_closes(caplog):
    caplog.set_level(logging.WARNING, logger="slungload.io.telemetry")
    pub = TelemetryPublisher(TelemetryConfig(mode="peer", connect=(f"tcp/127.0.0.1:{free_tcp_port()}",)), "alone")
    try:
        Loop(pub).step(100)
        wait_until(lambda: pub.stats()["connected"], 15, "the peer session to open")
    finally:
        pub.close()
    assert sum("no zenoh router or peer" in r.getMessage() for r in caplog.records) == 1
    assert not pub._sender._thread.is_alive()


def test_sitl_truth_events_and_a_peer_to_peer_link_without_router():
    # The SITL's truth reaches a monitor that connects directly to a listening peer (no router at all).
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    truth = TruthPublisher(TelemetryConfig(mode="peer", connect=(), listen=(ep,)), "sim")
    try:
        wait_until(lambda: truth.stats()["connected"], 15, "the SITL's session")
        with listeners(ep, mode="peer") as ((board,), (got,)):
            k = 0

            def physics():
                nonlocal k
                for _ in range(8):  # 2 kHz physics, 250 Hz truth (the default rate): one in 8 is published
                    truth.publish(k * 0.0005, np.full(8, 0.5), [0.1, 0.2, 0.3])
                    k += 1
                time.sleep(0.004)
                return sum(d["topic"] == "truth" for d in list(got)) >= 50

            wait_until(physics, 30, "50 truth samples", step=0)
            wait_until(lambda: truth.event("gust", "notice") or board.vehicles["sim"].latest("events"), 15,
                       "an event")
        v = board.vehicles["sim"]
        d = v.latest("truth")
        assert d["source"] == "sitl" and d["x"] == 0.5 and d["dist_tau"] == 0.3
        assert v.latest("events")["text"] == "gust" and v.latest("events")["severity"] == "notice"
        ts = np.array([d["t"] for d in got if d["topic"] == "truth"])
        assert np.allclose(np.round(ts / 0.004) * 0.004, ts)  # only every 8th physics step
    finally:
        truth.close()


def test_malformed_payloads_are_skipped_and_counted_live():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep), listeners(ep) as ((board,), (got,)):
        raw = zenoh.open(zenoh_config("client", connect=(ep,)))
        try:
            def good(seq):
                return encode("rogue", "state", "companion", "r", seq, 0.0, 1.0, state_body([0.0] * 8))

            def warm():
                raw.put("slungload/rogue/state", good(0))
                time.sleep(0.05)
                return "rogue" in board.vehicles

            wait_until(warm, 15, "the monitor to hear the rogue session", step=0)
            bad = [b"not json", b"[]", good(1).replace(b'"v":1', b'"v":2'), good(1).replace(b'"seq":1,', b""),
                   good(1).replace(b'"x":0.0', b'"x":"zero"')]
            for p in bad:
                raw.put("slungload/rogue/state", p)
            raw.put("slungload/rogue/state", good(1000))  # in order after the bad ones: when it is in, so are they
            wait_until(lambda: any(d["seq"] == 1000 for d in list(got)), 15, "the sample after the bad ones")
        finally:
            raw.close()
        assert board.malformed == len(bad)
        assert board.vehicles["rogue"].latest("state")["seq"] == 1000


# ------------------------------------------------------------------------------------------------------ subprocesses

def companion(*args) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


def env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


class Proc:
    """A subprocess whose stderr is read by a thread (so lines can be awaited), stopped by its pid on exit."""

    def __init__(self, args):
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                  text=True, env=env(), cwd=ROOT)
        self.err: list[str] = []
        self.out: list[str] = []  # read as it comes, so a chatty child never blocks on a full pipe
        self._ts = [threading.Thread(target=lambda: self.err.extend(self.p.stderr), daemon=True),
                    threading.Thread(target=lambda: self.out.extend(self.p.stdout), daemon=True)]
        for t in self._ts:
            t.start()

    def wait_line(self, text: str, timeout: float):
        wait_until(lambda: any(text in line for line in self.err) or self.p.poll() is not None, timeout,
                   f"{text!r} from {self.p.args[3:]}")
        assert any(text in line for line in self.err), f"exited {self.p.returncode}: {''.join(self.err)}"

    def stop(self, sig=signal.SIGTERM, timeout: float = 15) -> int:
        if self.p.poll() is None:
            os.kill(self.p.pid, sig)
        try:
            return self.p.wait(timeout)
        finally:
            for t in self._ts:
                t.join(5)

    def kill(self):
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
            self.p.wait(10)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    @property
    def stderr(self) -> str:
        return "".join(self.err)


def test_router_monitor_jsonl_and_record_as_subprocesses_then_report(tmp_path):
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    rec = tmp_path / "flight.jsonl"
    procs = []
    try:
        r = Proc(companion("router", "--listen", ep))
        procs.append(r)
        r.wait_line("listening on", 30)
        m = Proc(companion("monitor", "--connect", ep, "--jsonl", "--record", str(rec), "--duration", "60"))
        procs.append(m)
        m.wait_line("listening on", 30)
        pub = TelemetryPublisher(cfg(ep), "sub1")
        try:
            pub.status(link="up", mode="offboard", armed=True)
            loop = Loop(pub)
            # Until the monitor has recorded a good stretch (the file is written as samples arrive).
            loop.step_until(lambda: rec.exists() and rec.read_text().count('"topic":"control"') >= 300, 60,
                            "the monitor to record 300 control samples")
            pub.event("landing", "info")
            loop.step(25)
        finally:
            pub.close()
        assert m.stop(signal.SIGINT) == 0, m.stderr  # Ctrl-C: a clean exit
        assert "Traceback" not in m.stderr and "malformed" in m.stderr
        out = m.stdout.splitlines()
        samples = [json.loads(line) for line in out]
        topics = {s["topic"] for s in samples}
        assert {"state", "control", "reference", "status", "events"} <= topics
        assert all(s["vehicle"] == "sub1" and s["v"] == 1 and "rx" in s for s in samples)
        lines = rec.read_text().splitlines()
        assert json.loads(lines[0])["recording"] == FORMAT and len(lines) == len(samples) + 1
        # companion report renders the recording.
        rep = subprocess.run(companion("report", str(rec), "--no-animation"), capture_output=True, text=True,
                             env=env(), cwd=ROOT, timeout=120)
        assert rep.returncode == 0, rep.stderr
        assert (tmp_path / "flight" / "sub1" / "figures" / "fig04_e_F.png").exists()
        # The router stops on SIGTERM, cleanly.
        assert r.stop(signal.SIGTERM) == 0 and "stopped" in r.stderr and "Traceback" not in r.stderr
    finally:
        for p in procs:
            p.kill()


def test_monitor_without_router_draws_on_a_pipe_and_exits_cleanly_on_ctrl_c():
    m = Proc(companion("monitor", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"))
    try:
        m.wait_line("listening on", 30)
        wait_until(lambda: "still trying" in m.stderr, 30, "the monitor to report the missing router")
        assert m.stop(signal.SIGINT) == 0, m.stderr
        out = m.stdout
        assert "waiting for telemetry" in out and "not connected" in out and "\x1b[" not in out
        assert "Traceback" not in m.stderr and "never connected" in m.stderr
    finally:
        m.kill()


def test_monitor_shows_only_the_vehicle_asked_for_and_stops_after_its_duration():
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with router(ep):
        pub = TelemetryPublisher(cfg(ep), "multi1")
        other = TelemetryPublisher(cfg(ep), "multi2")
        try:
            m = Proc(companion("monitor", "--connect", ep, "--duration", "4", "--vehicle", "multi2"))
            try:
                loops = [Loop(pub), Loop(other)]
                deadline = time.monotonic() + 60
                while m.p.poll() is None:
                    assert time.monotonic() < deadline, "the monitor did not stop after --duration"
                    for lp in loops:
                        lp.step(2)
                assert m.stop() == 0, m.stderr  # it exited by itself; stop() only collects its output
                out = m.stdout
                assert "multi2" in out and "multi1" not in out and "companion LIVE" in out
            finally:
                m.kill()
        finally:
            pub.close()
            other.close()


@pytest.mark.parametrize("args, key", [
    (("monitor", "--connect", "tcp/10.1.2.3:7447"), "--connect"),
    (("monitor", "--vehicle", "a/b"), "--vehicle"),
    (("router", "--listen", "tcp/0.0.0.0:7447"), "--listen"),  # loopback-ok: a refusal
    (("router", "--listen", "tcp/127.0.0.1"), "--listen"),
])
def test_bad_endpoints_and_ids_fail_before_any_network_with_the_flag_named(args, key):
    r = subprocess.run(companion(*args), capture_output=True, text=True, env=env(), cwd=ROOT, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"companion: error: {key}:") and "Traceback" not in r.stderr


def test_a_router_on_a_port_in_use_fails_cleanly():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router(ep):
        r = subprocess.run(companion("router", "--listen", ep), capture_output=True, text=True, env=env(), cwd=ROOT,
                           timeout=60)
    assert r.returncode == 1 and "cannot start a zenoh router" in r.stderr and "Address already in use" in r.stderr
