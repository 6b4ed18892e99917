"""The whole product: `companion demo` end to end, and estimate against truth over zenoh from a flight.

Real processes on loopback: the SITL publishes its true state on slungload/<id>/truth, the companion the
state it controls on slungload/<id>/state, both through a zenoh router this test hosts on a free port.
"""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.ground.board import Board
from companion.ground.listener import Listener
from slungload.errors import ConfigError
from slungload.io.ports import free_tcp_port, free_udp_port
from tests.procs import ENV, ROOT, companion, sitl
from tests.test_telemetry_live import router, wait_until


def test_truth_and_estimate_are_published_during_a_flight(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    # Rates on the sample clock in lockstep too, so both sides keep the same steps and their samples line up.
    cfg = tmp_path / "demo.toml"
    cfg.write_text((ROOT / "configs" / "demo.toml").read_text() + '\n[telemetry]\npace = "sample"\n')
    got = []
    with router(endpoint):
        board = Board(stale_after=5.0)
        listener = Listener(board, (endpoint,), "client", on_sample=got.append)
        try:
            wait_until(lambda: listener.wait_subscribed(0) and listener.connected, 15, "the listener to connect")
            port = free_udp_port()
            tele = ["--zenoh-connect", endpoint, "--vehicle-id", "testuav"]
            with sitl(cfg, f"udpin:127.0.0.1:{port}", extra=tele):
                r = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(cfg), "--log",
                              str(tmp_path), "--lockstep", "--duration", "3", *tele, timeout=120)
            assert r.returncode == 0, r.stderr
            # `companion run` ends with how the flight ended, its key metrics and its run directory.
            assert "flight completed; flown 3.00 s, vehicle switched to LOITER" in r.stdout, r.stdout
            assert "e_F rms  before" in r.stdout and f"run directory: {tmp_path}" in r.stdout
            wait_until(lambda: any(s["topic"] == "status" and s.get("session") == "ok" for s in got), 10,
                       "the final status")
        finally:
            listener.close()
    topics = {}
    for s in got:
        assert s["vehicle"] == "testuav"
        topics.setdefault(s["topic"], []).append(s)
    assert {"truth", "state", "control", "reference", "timing", "status", "events"} <= set(topics)
    truth = {round(s["t"], 6): s for s in topics["truth"]}
    state = {round(s["t"], 6): s for s in topics["state"]}
    common = sorted(set(truth) & set(state))
    assert len(common) > 600, len(common)  # 3 s, both at 250 Hz of the same clock
    fields = ("x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad")
    err = max(abs(truth[t][f] - state[t][f]) for t in common for f in fields)
    assert err < 1e-5  # the estimate is the truth through float32 MAVLink fields
    # Events carry who said them; the text is bare (the monitor adds the origin and the run).
    said = {(s["source"], s["origin"], s["text"]) for s in topics["events"]}
    assert ("companion", "companion", "flying") in said and any(src == "sitl" for src, _, _ in said)
    assert ("companion", "autopilot", "Mode OFFBOARD") in said and ("sitl", "sitl", "Mode OFFBOARD") in said
    assert not any(text.startswith(("sitl:", "companion:", "autopilot:")) for _, _, text in said)


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmd and "pytest" not in cmd:
                pids.append(int(d.name))
    return pids


def test_demo_flies_reports_and_stops_its_children(tmp_path):
    out = tmp_path / "demo"
    r = companion("demo", "--out", str(out), "--duration", "4", timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["outcome"]["name"] == "COMPLETED" and s["autopilot"] == "px4" and s["flight_s"] >= 3.99
    assert s["e_F_rms_before_m"] < 1e-3
    assert len(list((out / "figures").glob("fig*.png"))) == 10
    assert (out / "animation.gif").stat().st_size > 10_000
    assert (out / "session.tlog").stat().st_size > 10_000 and (out / "sitl" / "truth.csv").exists()
    assert "flown through MAVLink" in r.stdout and "offline simulator" in r.stdout and "figures in" in r.stdout
    assert f"run directory {out}" in r.stdout
    assert _processes_mentioning(str(out)) == []  # the SITL child is gone
    progress = [ln for ln in r.stderr.splitlines() if ln.startswith("demo: t")]  # not a terminal: plain lines
    assert progress and "t    4.00 / 4 s (100 %)" in progress[-1] and "real time" in progress[-1], r.stderr


# The demo's scenario with its disturbances from t = 1 s (the shipped one starts them at 50 s).
EARLY_DISTURBANCES = """
[[disturbance]]
channel = "d_x"
kind = "uniform"
start = 1.0
low = -0.3
high = 0.3
hold = 0.1
seed = 1

[[disturbance]]
channel = "d_z"
kind = "uniform"
start = 1.0
low = -1.0
high = 1.0
hold = 0.1
seed = 2
"""


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _lines(stream) -> queue.Queue:
    """The lines of a child's stream, read on a thread (None at its end), so waits for one have deadlines."""
    q = queue.Queue()

    def read():
        for line in stream:
            q.put(line)
        q.put(None)

    threading.Thread(target=read, daemon=True).start()
    return q


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, True), (signal.SIGHUP, False)], ids=["ctrl-c", "hangup"])
def test_ctrl_c_ends_the_demo_interrupted_with_the_vehicle_safe_and_a_partial_report(tmp_path, sig, group):
    """Ctrl-C: SIGINT to the foreground process group; a closed terminal: SIGHUP to the demo (the SITL, in a
    session of its own, gets neither)."""
    from companion.config import load
    from companion.ground.report import disturbances, read_log

    cfg = tmp_path / "early.toml"
    cfg.write_text(f'extends = "{ROOT / "configs" / "demo.toml"}"\n' + EARLY_DISTURBANCES)
    out = tmp_path / "demo"
    # A session of its own, as a shell's job: the test signals its process group as a terminal's Ctrl-C does.
    demo = subprocess.Popen([sys.executable, "-m", "companion.cli", "demo", "--config", str(cfg), "--out", str(out),
                             "--duration", "30", "--no-telemetry", "--progress", "plain"], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sitl_pids = []
    try:
        lines, err = _lines(demo.stderr), []
        deadline = time.monotonic() + 180
        while not any(ln.startswith("demo: t") for ln in err):  # the first progress line: 3 s flown
            assert time.monotonic() < deadline, "".join(err)
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            assert line is not None, "".join(err)
            err.append(line)
            if not sitl_pids:
                sitl_pids = _children(demo.pid)
        assert len(sitl_pids) == 1 and _alive(sitl_pids[0])
        (os.killpg if group else os.kill)(demo.pid, sig)
        demo.wait(timeout=120)  # its stdout is a few lines, well within a pipe's buffer
        stdout = demo.stdout.read()
        while (line := lines.get(timeout=10)) is not None:
            err.append(line)
        stderr = "".join(err)
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait()
        for pid in sitl_pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert demo.returncode == 130, stderr
    assert "interrupted" in stderr and "link lost" not in stderr, stderr
    assert not _alive(sitl_pids[0])  # stopped by the demo, after the flight's teardown
    s = json.loads((out / "summary.json").read_text())
    assert s["outcome"] == {"result": "interrupted", "reason": sig.name, "name": "INTERRUPTED", "exit_code": 130}
    assert s["left_vehicle"] == "switched to LOITER"
    assert 2.9 < s["flight_s"] < 30
    status = json.loads((out / "sitl" / "status.json").read_text())  # the SITL at its exit: holding, airborne
    assert status["mode"] == "AUTO.LOITER" and status["armed"] and not status["crashed"] and not status["landed"]
    assert "flight interrupted" in stdout and f"run directory: {out}" in stdout
    # The partial report: the figures of what was flown, the disturbances from the SITL's truth.
    assert len(list((out / "figures").glob("fig*.png"))) == 10 and (out / "animation.gif").exists()
    log = read_log(out / "log.csv")
    td, dist = disturbances(out, log, s)
    np.testing.assert_allclose(td, log["t"], atol=1e-9)
    table = load(str(out / "scenario.toml")).disturbance_table(log["t"])
    np.testing.assert_array_equal(dist["dist_fz"], table[:, 1])
    assert np.abs(dist["dist_fz"][log["t"] > 1.1]).max() > 0.1  # and they did act


def _demo(*args, cwd):
    return subprocess.Popen([sys.executable, "-m", "companion.cli", "demo", "--duration", "1", "--no-telemetry",
                             "--quiet", *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_two_demos_at_once_write_and_report_their_own_run_directories(tmp_path):
    procs = [_demo(cwd=tmp_path), _demo(cwd=tmp_path)]
    try:
        results = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 2 and all(d.name.startswith("demo-") for d in dirs), dirs
    printed = []
    for p, (stdout, stderr) in zip(procs, results):
        assert p.returncode == 0, stderr
        line, = [ln for ln in stdout.splitlines() if "run directory" in ln]
        run_dir = tmp_path / line.split("run directory ")[1].split(":")[0]
        assert run_dir.name.endswith(f"-{p.pid}")
        assert json.loads((run_dir / "summary.json").read_text())["outcome"]["name"] == "COMPLETED"
        printed.append(run_dir)
    assert sorted(printed) == dirs


def test_a_demo_refuses_a_run_directory_another_demo_holds(tmp_path):
    from companion.studies.demo import locked

    out = tmp_path / "busy"
    with locked(out):
        p = _demo("--out", str(out), cwd=ROOT)
        stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 2, stderr
    assert f"--out: {out} is in use by another companion demo" in stderr and "Traceback" not in stderr
    assert list(out.iterdir()) == []  # nothing written, nothing started
    with pytest.raises(ConfigError, match="in use"), locked(out), locked(out):
        pass
