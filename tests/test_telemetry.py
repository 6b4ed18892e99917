"""Telemetry without a network: configuration, the payload schema, rate limiting, the monitor's model and
rendering, and recordings rendered by `companion report` (zenoh sessions are in test_telemetry_live.py)."""

import argparse
import ast
import json
import math
import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from companion import config as companion_config
from companion.controllers.base import Command
from companion.ground.board import Board
from companion.ground.recording import convert, header_line
from companion.ground.screen import Style, bar, render, sparkline
from companion.telemetry import LoopTiming, TelemetryPublisher
from slungload import frames
from slungload.io.config import read_document, validate
from slungload.errors import ConfigError
from slungload.references import REF_SIZE
from slungload.io.endpoints import check_zenoh_endpoint
from slungload.io.telemetry import (
    DEFAULT_ENDPOINT, HEADER, SCHEMA, SCHEMA_VERSION, Decimator, PayloadError, TelemetryConfig, add_arguments,
    apply_arguments, control_body, decode, encode, reference_body, state_body, truth_body,
    zenoh_config,
)

ROOT = Path(__file__).resolve().parent.parent


def parse(table: dict) -> TelemetryConfig:
    """The [telemetry] table validated as part of a whole scenario, as every program reads it."""
    doc = read_document("paper")
    doc["telemetry"] = table
    return validate(doc, "paper").telemetry.build()


def error_key(table: dict) -> str:
    with pytest.raises(ConfigError) as exc:
        parse(table)
    return exc.value.key, str(exc.value)


# ------------------------------------------------------------------------------------------------------ config

def test_defaults_stay_on_this_machine():
    cfg = parse({})
    assert cfg == TelemetryConfig()
    assert cfg.enabled and cfg.mode == "client" and cfg.connect == (DEFAULT_ENDPOINT,) and cfg.listen == ()
    assert DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"
    assert cfg.rates["state"] == 250 and cfg.rates["control"] == 250 and not cfg.allow_non_loopback


def test_a_full_section_parses():
    cfg = parse({"enabled": False, "vehicle_id": "uav-2", "mode": "peer", "connect": ["tcp/127.0.0.1:7000"],
                 "listen": ["tcp/127.0.0.1:0", "tcp/[::1]:7001"], "queue": 64, "flush_interval": 0,
                 "rates": {"state": 100, "timing": 0}})
    assert (cfg.enabled, cfg.vehicle_id, cfg.mode, cfg.queue, cfg.flush_interval) == (False, "uav-2", "peer", 64, 0)
    assert cfg.listen == ("tcp/127.0.0.1:0", "tcp/[::1]:7001")
    assert cfg.rates["state"] == 100 and cfg.rates["timing"] == 0 and cfg.rates["control"] == 250


@pytest.mark.parametrize("table, key, words", [
    ({"mode": "router"}, "telemetry.mode", "client, peer"),
    ({"connect": ["tcp/192.168.1.20:7447"]}, "telemetry.connect[0]", "not a loopback address"),
    ({"connect": ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447"]}, "telemetry.connect[1]", "--allow-non-loopback"),  # loopback-ok: a refusal (or its doc), not a use
    ({"connect": ["tcp/example.com:7447"]}, "telemetry.connect[0]", "not a loopback address"),
    ({"mode": "peer", "listen": ["tcp/10.0.0.1:7447"]}, "telemetry.listen[0]", "not a loopback address"),
    ({"connect": ["udp/127.0.0.1:7447"]}, "telemetry.connect[0]", "tcp/HOST:PORT"),
    ({"connect": ["tcp/127.0.0.1:70000"]}, "telemetry.connect[0]", "port"),
    ({"connect": "tcp/127.0.0.1"}, "telemetry.connect[0]", "tcp/HOST:PORT"),
    ({"connect": [7447]}, "telemetry.connect[0]", "expected a string"),
    ({"bogus": 1}, "telemetry.bogus", "unknown key"),
    ({"rates": {"state": 250, "speed": 3}}, "telemetry.rates.speed", "unknown key"),
    ({"rates": {"state": -1}}, "telemetry.rates.state", ">= 0"),
    ({"rates": {"control": "fast"}}, "telemetry.rates.control", "expected a number"),
    ({"vehicle_id": "uav/1"}, "telemetry.vehicle_id", "vehicle id"),
    ({"vehicle_id": "*"}, "telemetry.vehicle_id", "vehicle id"),
    ({"listen": ["tcp/127.0.0.1:7448"]}, "telemetry.listen", "client does not listen"),
    ({"enabled": "yes"}, "telemetry.enabled", "true or false"),
    ({"queue": 0}, "telemetry.queue", ">= 1"),
    ({"flush_interval": -0.01}, "telemetry.flush_interval", ">= 0"),
    ({"flush_interval": 5}, "telemetry.flush_interval", "<= 1"),
])
def test_config_errors_name_the_key(table, key, words):
    k, msg = error_key(table)
    assert k == key and words in msg


def test_non_loopback_endpoints_need_the_explicit_switch():
    cfg = parse({"allow_non_loopback": True, "connect": ["tcp/192.168.1.20:7447"]})
    assert cfg.connect == ("tcp/192.168.1.20:7447",)
    for ep in ("tcp/127.0.0.1:7447", "tcp/127.3.4.5:1", "tcp/localhost:7447", "tcp/[::1]:7447"):
        assert check_zenoh_endpoint(ep, "k") == ep


def test_the_companion_config_validates_the_telemetry_section():
    data = read_document("improved")
    assert companion_config.parse(dict(data)).settings["telemetry"] == TelemetryConfig()
    data["telemetry"] = {"mode": "multicast"}
    with pytest.raises(ConfigError) as exc:
        companion_config.parse(data)
    assert exc.value.key == "telemetry.mode"
    data["telemetry"] = {"vehicle_id": "uav7", "rates": {"state": 50}}
    assert companion_config.parse(data).settings["telemetry"].vehicle_id == "uav7"


def test_cli_flags_override_the_section_and_name_the_flag():
    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = apply_arguments(TelemetryConfig(), p.parse_args(["--vehicle-id", "b2", "--zenoh-mode", "peer",
                                                           "--zenoh-listen", "tcp/127.0.0.1:7450"]))
    assert (cfg.vehicle_id, cfg.mode, cfg.listen) == ("b2", "peer", ("tcp/127.0.0.1:7450",))
    assert not apply_arguments(TelemetryConfig(), p.parse_args(["--no-telemetry"])).enabled
    with pytest.raises(ConfigError) as exc:
        apply_arguments(TelemetryConfig(), p.parse_args(["--zenoh-connect", "tcp/8.8.8.8:7447"]))
    assert exc.value.key == "--zenoh-connect" and "loopback" in str(exc.value)
    ok = apply_arguments(TelemetryConfig(), p.parse_args(["--zenoh-connect", "tcp/8.8.8.8:7447",
                                                          "--allow-non-loopback"]))
    assert ok.connect == ("tcp/8.8.8.8:7447",)
    with pytest.raises(ConfigError) as exc:
        apply_arguments(TelemetryConfig(), p.parse_args(["--vehicle-id", "a b"]))
    assert exc.value.key == "--vehicle-id"


def test_every_zenoh_config_has_scouting_and_gossip_off_and_explicit_endpoints():
    for mode, listen, connect in (("client", (), ("tcp/127.0.0.1:7447",)), ("peer", ("tcp/127.0.0.1:0",), ()),
                                  ("router", ("tcp/127.0.0.1:7447",), ())):
        c = zenoh_config(mode, listen, connect)
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False
        assert json.loads(c.get_json("scouting/gossip/enabled")) is False
        assert json.loads(c.get_json("mode")) == mode
        assert json.loads(c.get_json("listen/endpoints")) == list(listen)
        assert json.loads(c.get_json("connect/endpoints")) == list(connect)
    with pytest.raises(ConfigError):
        zenoh_config("router", listen=("tcp/0.0.0.0:7447",))  # loopback-ok: a refusal (or its doc), not a use
    assert json.loads(zenoh_config("router", listen=("tcp/0.0.0.0:7447",),  # loopback-ok: testing the switch
                                   allow_non_loopback=True).get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]  # loopback-ok: the explicit opt-in, not a default


def test_zenoh_configs_are_made_only_by_the_factory():
    # Every zenoh configuration must go through the factory, slungload.io.telemetry.session.zenoh_config
    # (scouting off, loopback).
    offenders = []
    for top in ("companion", "sitl", "slungload"):
        for path in (ROOT / top).rglob("*.py"):
            if path == ROOT / "slungload" / "io" / "telemetry" / "session.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Attribute) and node.attr in ("Config", "insert_json5", "from_json5",
                                                                     "from_file", "from_env"):
                    if isinstance(node.value, ast.Name) and node.value.id in ("zenoh", "Config") \
                            or node.attr == "insert_json5":
                        offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not offenders, offenders


# ------------------------------------------------------------------------------------------------------ schema

CMD = Command(u1=6.86, tau=-0.01, s=math.nan, sigma=0.5, e_F=1e-3, e_z=-2e-3, sat_u1=False, sat_tau=True)
STATE = np.array([0.1, 0.2, 2.0, -0.1, 0.01, 0.02, -0.005, math.nan])


def roundtrip(topic, body, t=1.5):
    raw = encode("uav1", topic, "companion", "abcd1234", 7, t, 1.7e9, body)
    return decode(f"slungload/uav1/{topic}", raw)


def test_every_topic_round_trips_through_the_schema():
    d = roundtrip("state", state_body(STATE.tolist()))
    assert (d["v"], d["vehicle"], d["topic"], d["source"], d["run"], d["seq"], d["t"], d["wall"]) == \
           (SCHEMA_VERSION, "uav1", "state", "companion", "abcd1234", 7, 1.5, 1.7e9)
    assert d["x"] == 0.1 and d["alpha"] == -0.005 and d["alphad"] is None  # nan is not JSON: null
    ref = np.arange(REF_SIZE, dtype=float)
    d = roundtrip("reference", reference_body(ref))
    assert d["F_d"] == [0, 1, 2, 3, 4, 5, 6] and d["z_d"] == [7, 8, 9, 10]
    d = roundtrip("control", control_body(CMD))
    assert d["u1"] == 6.86 and d["s"] is None and d["sigma"] == 0.5 and d["sat_tau"] is True
    d = roundtrip("truth", truth_body((STATE.tolist(), [0.5, -1.0, 0.0])))
    assert d["z"] == 2.0 and d["dist_fz"] == -1.0
    assert roundtrip("truth", truth_body((STATE.tolist(), None)))["dist_fx"] is None
    for bad in (lambda: state_body([0.0] * 7), lambda: reference_body([0.0] * 5),
                lambda: truth_body((STATE.tolist(), [1.0]))):
        with pytest.raises(ValueError):
            bad()
    d = roundtrip("status", {"link": "up", "session": None, "mode": "offboard", "armed": True, "battery": 0.8},
                  t=None)
    assert d["t"] is None and d["armed"] is True and d["battery"] == 0.8
    d = roundtrip("events", {"text": "takeoff", "severity": "notice", "origin": "autopilot"})
    assert d["text"] == "takeoff" and d["origin"] == "autopilot"
    # Every documented field of every topic is checked by decode.
    assert set(SCHEMA) == {"state", "reference", "control", "timing", "status", "events", "truth"}


# A 3D step (publish_step3d): roll 0.05, pitch -0.1, yaw 0.3; the payload north-east of the vehicle.
ROLL, PITCH, YAW, ALPHA_N, ALPHA_E = 0.05, -0.1, 0.3, 0.04, -0.02
NORTH8 = (0.5, 0.1, 2.0, 0.0, 0.1, 0.0, -0.04, 0.01)
EAST8 = (-0.3, 0.2, 2.0, 0.0, 0.05, 0.0, 0.02, -0.01)
REF3D = {"F_n": np.arange(6.0), "F_e": (0.5, 0.1), "z": (2.0, 0.0, 0.0), "yaw": 0.25}
CMD3D = {"thrust": 6.9, "q_sp": frames.quaternion_from_euler(0.01, -0.02, 0.25), "rates": np.array([0.1, 0.2, 0.3]),
         "theta_n_sp": 0.02, "theta_e_sp": -0.01, "sat_thrust": False, "sat_tilt": True}
ERR3D = {"e_Fn": 3e-3, "e_Fe": -4e-3, "e_z": 1e-4}
EST3D = {"alpha_n": 0.041, "alpha_e": -0.021, "alpha_n_sigma": 0.002, "alpha_e_sigma": 0.003, "m_c": 0.21,
         "f_n": 0.1, "f_e": -0.2}


def state3d():
    """The 19-vector of a 3D step (slungload.plant3d layout)."""
    (c_n, c_e, c_d), cd = frames.cable_from_angles(ALPHA_N, ALPHA_E, 0.1, -0.1)
    return np.array([0.5, -0.3, -2.0, 0.1, 0.2, 0.0, *frames.quaternion_from_euler(ROLL, PITCH, YAW),
                     0.01, 0.02, 0.03, c_n, c_e, c_d, *cd])


def check_3d_samples(state, reference, control):
    """The decoded 3D samples of (state3d(), NORTH8, EAST8, YAW, yawd 0.01, EST3D, REF3D, CMD3D, ERR3D)."""
    s3 = state3d()
    assert [state[f] for f in ("x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad")] == list(NORTH8)
    assert [state[f] for f in ("p_n", "p_e", "p_d", "v_n", "v_e", "v_d")] == s3[:6].tolist()
    assert state["q"] == s3[6:10].tolist() and state["w"] == s3[10:13].tolist() and state["c"] == s3[13:16].tolist()
    assert (state["roll"], state["pitch"], state["yaw"]) == pytest.approx((ROLL, PITCH, YAW), abs=1e-12)
    assert (state["alpha_n"], state["alpha_e"]) == pytest.approx((ALPHA_N, ALPHA_E), abs=1e-12)
    assert state["east"] == list(EAST8) and state["yawd"] == 0.01
    assert {k: state[k] for k in ("alpha_n_est", "alpha_e_est", "alpha_n_sigma", "alpha_e_sigma", "m_c_est",
                                  "f_n_est", "f_e_est")} == \
        {"alpha_n_est": 0.041, "alpha_e_est": -0.021, "alpha_n_sigma": 0.002, "alpha_e_sigma": 0.003,
         "m_c_est": 0.21, "f_n_est": 0.1, "f_e_est": -0.2}
    assert reference["F_d"] == [0, 1, 2, 3, 4, 5, None] and reference["F_e_d"] == [0.5, 0.1] + [None] * 5
    assert reference["z_d"] == [2.0, 0.0, 0.0, None] and reference["yaw_d"] == [0.25, None]
    assert (control["u1"], control["tau"], control["s"], control["sigma"]) == (6.9, None, None, None)
    assert (control["e_F"], control["e_Fe"], control["e_z"]) == (3e-3, -4e-3, 1e-4)
    assert control["e_h"] == pytest.approx(5e-3, abs=1e-15)
    assert (control["roll_sp"], control["pitch_sp"], control["yaw_sp"]) == pytest.approx((0.01, -0.02, 0.25),
                                                                                           abs=1e-12)
    assert control["rates_sp"] == [0.1, 0.2, 0.3] and control["q_sp"] == list(CMD3D["q_sp"])
    assert (control["theta_n_sp"], control["theta_e_sp"]) == (0.02, -0.01)
    assert (control["sat_u1"], control["sat_tau"], control["sat_tilt"]) == (False, False, True)


def test_a_3d_step_round_trips_through_the_schema_and_planar_payloads_lack_its_fields():
    from companion.telemetry import control3d_body, reference3d_body, state3d_body

    state = roundtrip("state", state3d_body(state3d().tolist(), NORTH8, EAST8, YAW, 0.01, EST3D))
    reference = roundtrip("reference", reference3d_body(REF3D))
    control = roundtrip("control", control3d_body(CMD3D, ERR3D))
    check_3d_samples(state, reference, control)
    # No estimator: its fields are null; a planar payload decodes with every 3D field null.
    assert roundtrip("state", state3d_body(state3d().tolist(), NORTH8, EAST8, YAW, 0.0, None))["m_c_est"] is None
    planar = roundtrip("state", state_body(STATE.tolist()))
    assert planar["p_e"] is None and planar["q"] is None and planar["x"] == 0.1
    assert "p_e" not in json.loads(encode("uav1", "state", "companion", "r", 0, 0.0, 1.0, state_body(STATE.tolist())))
    assert roundtrip("control", control_body(CMD))["e_Fe"] is None


@pytest.mark.parametrize("call, words", [
    (lambda b: b.reference3d_body({"F_n": 0.0, "Fe": 1.0}), "reference: unknown key(s) Fe"),
    (lambda b: b.reference3d_body({"yaw": (0.0, 0.1, 0.2)}), "reference yaw: at most 2 values"),
    (lambda b: b.control3d_body({"thrust": 1.0, "q_sp": (1.0, 0.0, 0.0)}, None), "q_sp has 4 values"),
    (lambda b: b.control3d_body({"thrust": 1.0}, {"e_F": 0.0}), "errors: unknown key(s) e_F"),
    (lambda b: b.state3d_body(state3d().tolist(), NORTH8, EAST8, 0.0, 0.0, {"alpha": 0.0}), "estimate: unknown"),
    (lambda b: b.state3d_body(state3d().tolist()[:13], NORTH8, EAST8, 0.0, 0.0, None), "19 values"),
])
def test_a_3d_step_with_a_wrong_key_or_length_is_refused_naming_it(call, words):
    import companion.telemetry as b

    with pytest.raises(ValueError, match=re.escape(words)):
        call(b)


def good(topic="state", **over):
    d = json.loads(encode("uav1", topic, "companion", "r", 0, 0.0, 1.0, state_body(STATE.tolist())))
    d.update(over)
    return d


@pytest.mark.parametrize("key, payload, words", [
    ("slungload/uav1/state", b"\x00\xffnot json", "not JSON"),
    ("slungload/uav1/state", b"[1, 2]", "JSON object"),
    ("slungload/uav1/state", json.dumps(good(v=2)).encode(), "schema version 2"),
    ("slungload/uav1/state", json.dumps(good(v=True)).encode(), "schema version"),
    ("slungload/uav1/state", json.dumps({k: v for k, v in good().items() if k != "seq"}).encode(), "seq"),
    ("slungload/uav1/state", json.dumps(good(x="1.0")).encode(), "state.x"),
    ("slungload/uav2/state", json.dumps(good()).encode(), "header says uav1/state"),
    ("slungload/uav1/state/extra", json.dumps(good()).encode(), "not slungload/<vehicle>/<topic>"),
    ("slungload/uav1/weather", json.dumps(good(topic="weather")).encode(), "unknown topic"),
    ("slungload/uav1/reference", json.dumps({**good(topic="reference"), "F_d": [0.0] * 6,
                                             "z_d": [0.0] * 4}).encode(), "reference.F_d"),
    ("slungload/uav1/events", json.dumps({**good(topic="events"), "text": "x", "severity": "loud"}).encode(),
     "severity"),
])
def test_malformed_payloads_are_refused_with_a_reason(key, payload, words):
    with pytest.raises(PayloadError) as exc:
        decode(key, payload)
    assert words in str(exc.value)


def test_the_decimator_keeps_the_average_rate_and_passes_every_step_at_the_loop_rate():
    d = Decimator(250.0)
    assert sum(d.due(k * 1e-3) for k in range(1000)) == 250  # 1 kHz loop, 250 Hz topic
    rng = np.random.default_rng(0)
    d = Decimator(250.0)
    ts = np.arange(1000) * 0.004 + rng.uniform(-0.00066, 0.00066, 1000)  # up to a sixth of a period
    assert all(d.due(t) for t in ts)  # a jittery 250 Hz loop loses nothing at 250 Hz
    d = Decimator(10.0)
    assert sum(d.due(k * 0.004) for k in range(250)) == 10
    assert d.due(0.0)  # the clock went back (a new run): publish again at once
    assert not any(Decimator(0.0).due(k * 0.004) for k in range(10))


def test_a_disabled_publisher_does_nothing():
    pub = TelemetryPublisher(TelemetryConfig(enabled=False))
    pub.publish_step(0.0, STATE, np.zeros(REF_SIZE), CMD, LoopTiming(0.004, 1e-4, 0))
    pub.status(link="up")
    pub.event("x")
    pub.close()
    assert pub.stats() == {"enabled": False}


# ------------------------------------------------------------------------------------------------------ the monitor

def payload(topic, seq, t, run="run1", vehicle="uav1", source="companion", **fields):
    body = {"state": lambda: state_body(STATE.tolist()), "control": lambda: control_body(CMD),
            "truth": lambda: truth_body((STATE.tolist(), None)),
            "status": lambda: {"link": "up", "session": "active", "mode": "offboard", "armed": True},
            "events": lambda: {"text": "hello", "severity": "warning"}}[topic]()
    body.update(fields)
    return f"slungload/{vehicle}/{topic}", encode(vehicle, topic, source, run, seq, t, 1.7e9, body)


def test_the_board_counts_losses_restarts_staleness_and_malformed_payloads():
    b = Board(stale_after=1.0)
    for seq in (0, 1, 2, 5, 6):  # 3 and 4 lost
        assert b.ingest(*payload("state", seq, seq * 0.004), now=10.0 + seq * 0.004) is not None
    v = b.vehicles["uav1"]
    first = v.stream("companion")
    assert first.run == "run1" and first.topics["state"].count == 5 and first.topics["state"].lost == 2
    assert v.source_state("companion", 10.5, 1.0) == "live"
    assert v.source_state("companion", 11.5, 1.0) == "stale"
    assert v.source_state("sitl", 11.5, 1.0) == "absent"
    # A restart: a new run after the shown one fell silent; its sequence numbers start again, in a stream of its own.
    b.ingest(*payload("state", 0, 0.0, run="run2"), now=20.0)
    b.ingest(*payload("state", 1, 0.004, run="run2"), now=20.004)
    second = v.stream("companion")
    assert v.restarts["companion"] == 1 and second.run == "run2" and second.topics["state"].lost == 0
    assert v.source_state("companion", 20.1, 1.0) == "live" and not v.conflicts(20.1, 1.0)
    assert ("companion", "run1") not in v.streams  # the silent run is forgotten
    # Malformed payloads are skipped and counted; the good ones keep flowing.
    assert b.ingest("slungload/uav1/state", b"{broken", now=20.01) is None
    assert b.ingest("slungload/uav1/state", json.dumps(good(v=99)).encode(), now=20.01) is None
    assert b.malformed == 2 and "schema version 99" in b.last_malformed
    assert b.ingest(*payload("state", 2, 0.008, run="run2"), now=20.008) is not None
    assert b.samples == 8 and second.topics["state"].count == 3
    # A repeated sample is not news.
    assert b.ingest(*payload("state", 2, 0.008, run="run2"), now=20.009) is None and b.samples == 8
    # Several vehicles at once.
    b.ingest(*payload("truth", 0, 0.0, vehicle="uav2", source="sitl"), now=20.0)
    assert sorted(b.vehicles) == ["uav1", "uav2"]


def test_a_run_that_starts_as_the_shown_one_stops_is_a_restart_not_a_conflict():
    # The companion restarts within the stale window: the new run is heard while the old one still looks live.
    b = Board(stale_after=1.0)
    for k in range(10):
        b.ingest(*payload("state", k, k * 0.004, run="old"), now=10.0 + k * 0.01)
    for k in range(200):  # the old run said nothing after its last sample at 10.09
        b.ingest(*payload("state", k, k * 0.004, run="new"), now=10.5 + k * 0.01)
        assert not b.vehicles["uav1"].conflicts(10.5 + k * 0.01, 1.0)
    v = b.vehicles["uav1"]
    assert v.stream("companion").run == "new" and v.restarts["companion"] == 1


def test_two_live_runs_under_one_vehicle_id_are_a_conflict_with_their_data_kept_apart():
    # Two companions (and two SITLs) publish as uav1 at once: the board keeps one stream per run, shows the one
    # heard first and a conflict naming both runs; nothing is mixed and nothing counts as a restart.
    b = Board(stale_after=1.0)
    for k in range(500):
        now = 10.0 + k * 0.004
        for run, x, src, topic in (("aaaa1111", 0.0, "companion", "state"), ("bbbb2222", 1.037, "companion", "state"),
                                   ("s1", 0.0, "sitl", "truth"), ("s2", 1.037, "sitl", "truth")):
            b.ingest(*payload(topic, k, k * 0.004, run=run, source=src, x=x), now=now)
    v = b.vehicles["uav1"]
    now = 10.0 + 499 * 0.004
    assert v.restarts == {"companion": 0, "sitl": 0}
    conflicts = v.conflicts(now, 1.0)
    assert [s.run for s in conflicts["companion"]] == ["aaaa1111", "bbbb2222"]
    assert [s.run for s in conflicts["sitl"]] == ["s1", "s2"]
    shown = v.stream("companion")
    assert shown.run == "aaaa1111" and shown.topics["state"].count == 500 and shown.topics["state"].lost == 0
    assert v.latest("state")["x"] == 0.0 and v.streams[("companion", "bbbb2222")].latest("state")["x"] == 1.037
    text = render(b, now, "x", True, Style(False, False), 300)
    assert "CONFLICT: 2 live companion runs publish as uav1: aaaa1111 (shown), bbbb2222" in text
    assert "CONFLICT: 2 live sitl runs publish as uav1: s1 (shown), s2" in text
    assert "restarts" not in text and "estimate - truth   not compared" in text and "-1037" not in text
    # The shown run stops; the other goes on: it is shown once the first is stale, still no restart, no conflict.
    for k in range(500, 800):
        b.ingest(*payload("state", k, k * 0.004, run="bbbb2222"), now=10.0 + k * 0.004)
    now = 10.0 + 799 * 0.004
    assert v.stream("companion").run == "bbbb2222" and v.restarts["companion"] == 0
    assert "companion" not in v.conflicts(now, 1.0)


def event(seq, text, wall, run="run1", source="companion", origin=None, severity="info"):
    body = {"text": text, "severity": severity, "origin": origin or source}
    return "slungload/uav1/events", encode("uav1", "events", source, run, seq, 1.0, wall, body)


@pytest.mark.parametrize("sitl_first", [True, False])
def test_each_event_is_shown_once_with_who_said_it(sitl_first):
    b = Board()
    sitl = event(0, "Mode OFFBOARD", 1.7e9, run="s1", source="sitl")
    relayed = event(0, "Mode OFFBOARD", 1.7e9 + 0.05, origin="autopilot")  # the companion relays its STATUSTEXT
    for key, raw in (sitl, relayed) if sitl_first else (relayed, sitl):
        assert b.ingest(key, raw, now=1.0) is not None
    assert b.ingest(*relayed, now=1.1) is None and b.ingest(*sitl, now=1.1) is None  # repeats (a query's answer)
    b.ingest(*event(1, "flying", 1.7e9 + 0.1), now=1.2)
    b.ingest(*event(2, "PreArm: throttle not low", 1.7e9 + 0.2, origin="autopilot", severity="warning"), now=1.3)
    b.ingest(*event(1, "Mode OFFBOARD", 1.7e9 + 30, run="s1", source="sitl"), now=1.4)  # later: another event
    text = render(b, 1.5, "x", True, Style(False, False), 300)
    lines = [line for line in text.splitlines() if "] " in line]
    assert [line.split("] ", 1)[1] for line in lines] == [
        "sitl s1: Mode OFFBOARD (also via companion run1)",
        "companion run1: flying",
        "autopilot via companion run1: PreArm: throttle not low",
        "sitl s1: Mode OFFBOARD",
    ]
    assert "sitl: sitl:" not in text and text.count("Mode OFFBOARD") == 2


def test_events_from_a_query_fill_the_gap_and_land_in_order():
    b = Board()
    b.ingest(*event(0, "a", 100.0), now=1.0)
    b.ingest(*event(3, "d", 103.0), now=1.0)
    tv = b.vehicles["uav1"].stream("companion").topics["events"]
    assert tv.lost == 2
    for seq in (2, 1):  # the publisher's answer to a query
        assert b.ingest(*event(seq, {1: "b", 2: "c"}[seq], 100.0 + seq), now=1.1) is not None
    assert tv.lost == 0 and [e.sample["text"] for e in b.vehicles["uav1"].events] == ["a", "b", "c", "d"]


def test_the_status_line_follows_the_newest_status_of_its_run():
    b = Board()
    b.ingest(*payload("status", 5, 1.0, mode="OFFBOARD"), now=1.0)
    assert "mode OFFBOARD" in render(b, 1.0, "x", True, Style(False, False))
    b.ingest(*payload("status", 6, 1.2, mode="LOITER", armed=True), now=1.2)
    assert "mode LOITER" in render(b, 1.2, "x", True, Style(False, False))  # the next redraw
    # An older status (a query's answer that crossed the live one) does not bring OFFBOARD back.
    assert b.ingest(*payload("status", 4, 0.8, mode="OFFBOARD"), now=1.3) is None
    text = render(b, 1.3, "x", True, Style(False, False))
    assert "mode LOITER" in text and "OFFBOARD" not in text


def test_an_event_without_origin_decodes_as_said_by_its_source_and_a_bad_origin_is_refused():
    raw = encode("uav1", "events", "sitl", "r", 0, 0.0, 1.0, {"text": "x", "severity": "info"})
    assert decode("slungload/uav1/events", raw)["origin"] is None  # a publisher from before the field
    b = Board()
    b.ingest("slungload/uav1/events", raw, now=1.0)
    assert "sitl r: x" in render(b, 1.0, "x", True, Style(False, False))
    with pytest.raises(PayloadError, match="events.origin"):
        decode("slungload/uav1/events", encode("uav1", "events", "sitl", "r", 0, 0.0, 1.0,
                                               {"text": "x", "severity": "info", "origin": "ground"}))
    with pytest.raises(ValueError, match="origin"):
        TelemetryPublisher(TelemetryConfig(enabled=False)).event("x", origin="ground")


def test_render_shows_values_rates_staleness_and_works_without_a_terminal():
    b = Board(stale_after=1.0)
    for k in range(100):
        now = 5.0 + k * 0.004
        b.ingest(*payload("state", k, k * 0.004), now=now)
        b.ingest(*payload("control", k, k * 0.004), now=now)
        b.ingest(*payload("truth", k, k * 0.004, source="sitl", run="s1"), now=now)
        if k % 10 == 0:
            b.sample_history()
    b.ingest(*payload("status", 0, 0.396), now=5.4)
    b.ingest(*payload("events", 0, 0.396), now=5.4)
    b.ingest("slungload/uav1/state", b"garbage", now=5.4)
    plain = render(b, 5.41, "tcp/127.0.0.1:7447 (client)", True, Style(color=False, unicode=False), 200)
    assert "\x1b[" not in plain and all(ord(c) < 128 for c in plain)
    assert "uav1" in plain and "companion LIVE" in plain and "sitl LIVE" in plain and "malformed 1" in plain
    assert "mode offboard" in plain and "armed yes" in plain and "[warning] companion run1: hello" in plain
    assert "+1.000 mm" in plain  # e_F = 1e-3 m
    assert "6.860" in plain and "SAT" in plain  # u1, and the torque's saturation flag
    assert "truth -0.0050" in plain  # alpha from the SITL next to the estimate
    rows = {line.split()[1]: line.split() for line in plain.splitlines() if line.startswith("  companion  state ")}
    assert float(rows["state"][2]) > 100  # about 250 samples/s
    stale = render(b, 9.0, "x", False, Style(color=False, unicode=True), 200)
    assert "companion STALE (silent" in stale and "not connected" in stale
    ansi = render(b, 5.41, "x", True, Style(color=True, unicode=True), 200)
    assert "\x1b[32;1mLIVE" in ansi
    assert "waiting for telemetry" in render(Board(), 0.0, "x", False, Style(False, False))


def test_the_dashboard_shows_a_3d_flight_and_a_planar_one_as_before():
    from companion.telemetry import control3d_body, reference3d_body, state3d_body

    b = Board()
    bodies = {"state": state3d_body(state3d().tolist(), NORTH8, EAST8, YAW, 0.01, EST3D),
              "reference": reference3d_body(REF3D), "control": control3d_body(CMD3D, ERR3D)}
    for seq in range(3):
        for topic, body in bodies.items():
            b.ingest(f"slungload/uav1/{topic}", encode("uav1", topic, "companion", "r3", seq, seq * 0.004, 1.7e9, body),
                     now=1.0 + 0.004 * seq)
        b.sample_history()
    text = render(b, 1.05, "x", True, Style(False, False), 200)
    lines = {line.split()[0]: line for line in text.splitlines() if line.strip()}
    assert lines["pos"].split() == "pos N +0.500 E -0.300 D -2.000 m v N +0.100 E +0.200 D +0.000 m/s".split()
    assert lines["yaw"].split()[:4] == ["yaw", "+0.3000", "rad", "ref"] and "+0.2500" in lines["yaw"]
    assert lines["e_Fe"].split()[:3] == ["e_Fe", "-4.000", "mm"]
    assert lines["e_h"].split()[:3] == ["e_h", "5.000", "mm"]
    assert lines["alpha_n"].split()[:6] == ["alpha_n", "+0.0400", "rad", "est", "+0.0410", "+/-"]
    assert lines["alpha_e"].split()[:7] == ["alpha_e", "-0.0200", "rad", "est", "-0.0210", "+/-", "0.0030"]
    assert lines["theta_e"].split()[:2] == ["theta_e", "+0.0500"]
    assert "m_c 0.210 kg" in lines["estimate"] and "E -0.200 N" in lines["estimate"]
    assert lines["e_F"].split()[:2] == ["e_F", "+3.000"]  # the North channel in the planar rows
    # A planar flight: none of it.
    p = Board()
    for topic, body in (("state", state_body(STATE.tolist())), ("control", control_body(CMD))):
        p.ingest(f"slungload/uav1/{topic}", encode("uav1", topic, "companion", "r", 0, 0.0, 1.7e9, body), now=1.0)
    p.sample_history()
    plain = render(p, 1.05, "x", True, Style(False, False), 200)
    assert not {line.split()[0] for line in plain.splitlines() if line.strip()} & \
        {"pos", "yaw", "e_Fe", "e_h", "alpha_n", "alpha_e", "theta_e", "estimate"}


def test_sparklines_and_bars():
    assert sparkline([0, 1, 2, 3, 4, 5, 6, 7]) == "▁▂▃▄▅▆▇█"
    assert sparkline([1.0, None, 1.0], unicode=False) == "= ="
    assert sparkline([]) == ""
    assert bar(5.0, 0.0, 10.0, 10, unicode=False) == "[#####-----]"
    assert bar(-1.0, -2.0, 2.0, 8, unicode=False) == "[--##|---]"  # from the centre mark to the left
    assert bar(2.0, -2.0, 2.0, 8, unicode=False) == "[----####]"
    assert bar(None, 0, 1, 4, unicode=False) == "[    ]"


# ------------------------------------------------------------------------------------------------------ recordings

def test_a_recording_converts_to_a_run_directory_that_companion_report_renders(tmp_path):
    from companion.ground import report

    rec = tmp_path / "flight.jsonl"
    lines = [header_line("slungload/*/*", ["tcp/127.0.0.1:7447"])]
    dt = 0.004
    for k in range(300):
        t = k * dt
        st = np.array([0.5 * t, 0.5, 2.0 + 0.1 * t, 0.1, 0.01, 0.0, 0.02 * math.sin(t), 0.0])
        ref = np.zeros(REF_SIZE)
        ref[0], ref[7] = 0.5 * t - 0.001, 2.0 + 0.1 * t
        cmd = Command(u1=6.86 + 0.01 * k, tau=0.001 * k, s=0.1, sigma=math.nan, e_F=1e-3, e_z=0.0,
                      sat_u1=False, sat_tau=k % 2 == 0)
        for topic, body in (("state", state_body(st)), ("reference", reference_body(ref)),
                            ("control", control_body(cmd))):
            lines.append(encode("uav1", topic, "companion", "r1", k, t, 1.7e9 + t, body).decode())
    lines.append('{"v": 1, "vehicle": "uav1", "topic": "state", "cut sh')  # the monitor was killed mid-line
    rec.write_text("\n".join(lines) + "\n")
    (run_dir,) = convert(rec)
    assert run_dir == tmp_path / "flight" / "uav1"
    log = report.read_log(run_dir / "log.csv")
    assert log["t"].size == 300
    np.testing.assert_allclose(log["u1"], 6.86 + 0.01 * np.arange(300))
    np.testing.assert_allclose(log["F"], log["F_d"] + log["e_F"])
    np.testing.assert_allclose(log["z_d"], 2.0 + 0.1 * log["t"])
    assert np.isnan(log["sigma"]).all() and np.isnan(log["dist_fx"]).all()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["unreadable_lines"] == 1 and summary["received"]["state"] == 300 and summary["lost"]["state"] == 0
    written = report.render(rec, animation=False)  # companion report FILE
    assert (run_dir / "figures" / "fig08_alpha.png") in written and all(p.exists() for p in written)


def test_a_recording_pairs_each_companion_run_with_its_own_sitl_and_never_mixes_two(tmp_path):
    # Two flights under one vehicle id, one after the other (a SITL each), then two SITLs at once.
    def flight(run, sitl_runs, wall0, x):
        out = []
        for k in range(50):
            t, wall = k * 0.004, wall0 + k * 0.004
            st = np.array([x, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            out.append(encode("uav1", "state", "companion", run, k, t, wall, state_body(st)).decode())
            out.append(encode("uav1", "control", "companion", run, k, t, wall, control_body(CMD)).decode())
            for s_run in sitl_runs:
                out.append(encode("uav1", "truth", "sitl", s_run, k, t, wall, truth_body((st.tolist(), None))).decode())
        return out

    rec = tmp_path / "two.jsonl"
    lines = [header_line("slungload/*/*", ["tcp/127.0.0.1:7447"])]
    lines += flight("c1", ["s1"], 1000.0, 1.0) + flight("c2", ["s2"], 2000.0, 2.0) + flight("c3", ["s3", "s4"], 3000.0, 3.0)
    rec.write_text("\n".join(lines) + "\n")
    dirs = {d.name: d for d in convert(rec)}
    assert sorted(dirs) == ["uav1-c1", "uav1-c2", "uav1-c3"]
    for run, truth_run, x in (("c1", "s1", 1.0), ("c2", "s2", 2.0)):
        truth = np.genfromtxt(dirs[f"uav1-{run}"] / "truth.csv", delimiter=",", names=True)
        assert truth.size == 50 and set(truth["x"]) == {x}  # its own SITL only
        assert json.loads((dirs[f"uav1-{run}"] / "summary.json").read_text())["truth_run"] == truth_run
    assert not (dirs["uav1-c3"] / "truth.csv").exists()
    summary = json.loads((dirs["uav1-c3"] / "summary.json").read_text())
    assert summary["truth_run"] is None and summary["truth_conflict"] == ["s3", "s4"]


def test_a_file_that_is_not_a_recording_is_refused(tmp_path):
    from slungload.errors import CompanionError

    bad = tmp_path / "notes.txt"
    bad.write_text("hello\n")
    with pytest.raises(CompanionError, match="neither a run directory nor a telemetry recording"):
        convert(bad)


def test_docs_list_every_schema_field_and_config_key():
    text = (ROOT / "docs" / "telemetry.md").read_text()
    sections = re.split(r"^### ", text, flags=re.M)

    def rows(section):
        return set(re.findall(r"^\| `([A-Za-z_0-9.]+)` \|", section, flags=re.M))

    by_topic = {s.split()[0].strip("`:"): rows(s.split("\n## ")[0]) for s in sections[1:]}
    assert {f.name for f in HEADER} <= by_topic["Every"]
    for topic, spec in SCHEMA.items():
        assert {f.name for f in spec} == by_topic[topic], topic
    keys = rows(text.split("## Configuration")[1].split("\n## ")[0])
    expected = {f.name for f in fields(TelemetryConfig) if f.name != "rates"} | \
        {f"rates.{t}" for t in TelemetryConfig().rates}
    assert keys == expected


def test_the_3d_truth_carries_the_north_channel_and_the_3d_fields():
    # A 3D truth sample: the vehicle 1 m north, 2 m up, pitched nose down by 0.1 rad (thrust toward North), the
    # payload swung 0.05 rad toward the South; 0.2 N on the body toward the East, a 0.01 N m yaw torque.
    planar = np.array([1.0, 0.5, 2.0, 0.0, 0.1, 0.0, 0.05, 0.0])
    s3 = frames.state3d_from_planar(planar)
    d = roundtrip("truth", truth_body((s3.tolist(), [0.0, 0.2, 0.0, 0.0, 0.0, 0.01])))
    assert (d["x"], d["z"], d["theta"]) == pytest.approx((1.0, 2.0, 0.1))
    assert d["alpha"] == pytest.approx(0.05) and d["alpha_n"] == pytest.approx(-0.05)  # asin c_n, c_n = -sin alpha
    assert (d["p_n"], d["p_d"], d["pitch"]) == pytest.approx((1.0, -2.0, -0.1))
    assert d["dist_e"] == 0.2 and d["dist_fx"] == 0.0 and d["dist_tau_frd"] == [0.0, 0.0, 0.01]
    with pytest.raises(ValueError):
        truth_body((s3.tolist(), [0.0, 0.2, 0.0]))  # a planar disturbance with a 3D state
