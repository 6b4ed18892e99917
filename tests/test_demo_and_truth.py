"""The whole product: `companion demo` end to end, and estimate against truth over zenoh from a flight.

Real processes on loopback: the SITL publishes its true state on slungload/<id>/truth, the companion the
state it controls on slungload/<id>/state, both through a zenoh router this test hosts on a free port.
"""

import json
from pathlib import Path

from companion.ground.board import Board
from companion.ground.listener import Listener
from slungload.io.ports import free_tcp_port, free_udp_port
from tests.procs import ROOT, companion, sitl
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
    texts = [s["text"] for s in topics["events"]]
    assert any("sitl:" in t for t in texts) and any("companion: flying" in t for t in texts)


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
    assert _processes_mentioning(str(out)) == []  # the SITL child is gone
