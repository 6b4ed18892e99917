"""Companion and SITL as real processes on loopback: lockstep flights against the offline simulator,
each setpoint adapter, the serial path over a pty pair, a SITL that dies, a companion that is killed,
stale state, bad arguments.

Tolerances (docs/mavlink.md): in lockstep the flight is the offline simulation with the state quantized to
float32 on the wire, so the improved controller's metrics agree with the offline ones to 1 % and its state
to 1e-5 (the thrust's total variation, a sum of step-to-step jitter, to 30 %); the paper's sign law amplifies those differences into a different chattering sequence, so its
metrics agree to 10 % before the disturbances (after them it loses sliding in both, as docs/results.md shows).
"""

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink import mavutil

from companion.studies import simulate
from companion.config import load as load_scenario
from companion.mission import Outcome
from slungload.io.ports import free_udp_port
from slungload.io.processes import lockstep_placement, stop
from tests.procs import ROOT, companion, pty_pair, sitl

CONFIGS = ROOT / "configs"


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def flight_log(run_dir: Path) -> np.ndarray:
    return np.loadtxt(run_dir / "log.csv", delimiter=",", skiprows=1, ndmin=2)


def config_with(tmp_path: Path, base: str, extra: str = "") -> Path:
    """The shipped scenario `base` with the TOML tables of `extra` on top (through `extends`)."""
    p = tmp_path / f"{base}-test.toml"
    p.write_text(f'extends = "{base}"\nname = "{base}"\n{extra}')
    return p


def fly(config: Path, run_dir: Path, *args: str, clock="lockstep", sitl_extra=(), timeout=300.0, placement=None):
    port = free_udp_port()
    with sitl(config, f"udpin:127.0.0.1:{port}", clock=clock, extra=(*sitl_extra, *placement.sitl_args())
              if placement else sitl_extra):
        flags = ["--lockstep"] if clock == "lockstep" else []
        flags += placement.run_args() if placement else []
        return companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(config), "--log",
                         str(run_dir), *flags, *args, timeout=timeout)


# `improved` flies as `companion demo` does (busy-polling, one CPU each, where there are two CPUs), `paper` with
# both sides blocking: the same numbers either way.
@pytest.mark.parametrize("name,placement", [("improved", lockstep_placement()), ("paper", None)])
def test_lockstep_flight_matches_the_offline_simulator(tmp_path, name, placement):
    # improved: through the disturbances that start at 50 s; paper: its checks are on the undisturbed part
    # and on the chattering, which 20 s show as well as 60.
    duration = 60.0 if name == "improved" else 20.0
    r = fly(CONFIGS / f"{name}.toml", tmp_path, "--duration", str(duration), placement=placement)
    assert r.returncode == 0, r.stderr
    flown = summary(tmp_path)
    assert flown["outcome"] == {"result": "ok", "name": "COMPLETED", "exit_code": 0}
    offline = simulate.run(load_scenario(str(CONFIGS / f"{name}.toml")), duration=duration).summary
    if name == "improved":
        for key in ("e_F_rms_before_m", "e_F_rms_after_m", "e_z_rms_m", "alpha_max_abs_rad", "u1_min_N", "u1_max_N"):
            assert flown[key] == pytest.approx(offline[key], rel=0.01), key
        # Total variation sums step-to-step jitter: float32 altitude (0.24 um at 2 m) through the altitude
        # loop's gain adds about 1e-4 N a step.
        assert flown["u1_total_variation_N_per_s"] == pytest.approx(offline["u1_total_variation_N_per_s"], rel=0.3)
        log = flight_log(tmp_path)
        ref = simulate.run(load_scenario(str(CONFIGS / f"{name}.toml")), duration=duration).log
        n = int(duration * 1000)
        np.testing.assert_allclose(log[:n, 1:9], ref[:n, 1:9], atol=1e-5)
        np.testing.assert_allclose(log[:n, 0], ref[:n, 0], atol=1e-9)  # same control steps, same times
    else:
        for key in ("e_F_rms_before_m", "e_z_rms_before_m", "alpha_max_abs_rad"):
            assert flown[key] == pytest.approx(offline[key], rel=0.1), key
        assert flown["u1_total_variation_N_per_s"] > 1e3  # the sign law chatters through MAVLink too
    assert flown["loop"]["refused_setpoints"] == 0 and flown["loop"]["skipped_stale"] == 0
    assert (tmp_path / "session.tlog").stat().st_size > 1000


ARDUPILOT = '\n[sitl.hold]\nguid_options = 8\n'
# No autopilot reports its rate loop's bandwidth: the companion is told it.  The SITL's rate loops with their
# defaults: P authority / (1 + D authority), PX4 0.15 * 200 / (1 + 0.003 * 200), ArduCopter 0.135 * 200 /
# (1 + 0.0036 * 200) [rad/s].
RATE_LOOP = {"px4": '\n[mavlink]\nrate_loop_bandwidth = 18.75\n', "ardupilot": '\n[mavlink]\nrate_loop_bandwidth = 15.7\n'}


@pytest.mark.parametrize("setpoint,personality", [("actuator", "px4"), ("rates", "px4"), ("attitude", "px4"),
                                                  ("rates", "ardupilot"), ("attitude", "ardupilot")])
def test_each_setpoint_adapter_flies_against_the_personality_that_accepts_it(tmp_path, setpoint, personality):
    cfg = config_with(tmp_path, "demo", f'[sitl]\npersonality = "{personality}"\n'
                      + (ARDUPILOT if personality == "ardupilot" else "") + RATE_LOOP[personality])
    r = fly(cfg, tmp_path / "run", "--setpoint", setpoint, "--duration", "12")
    assert r.returncode == 0, r.stderr
    s = summary(tmp_path / "run")
    assert s["setpoint"] == setpoint and s["autopilot"] == personality
    # Through the autopilot's inner loops the flat output still tracks to the millimetre.
    assert s["e_F_rms_before_m"] < 5e-3, s["e_F_rms_before_m"]
    assert s["e_z_rms_before_m"] < 5e-3
    hold = {"px4": "LOITER", "ardupilot": "BRAKE"}[personality]  # modes that hold altitude without RC
    assert s["outcome"]["name"] == "COMPLETED" and hold in s["left_vehicle"]


def test_ardupilot_without_thrust_option_is_refused(tmp_path):
    cfg = config_with(tmp_path, "demo", '[sitl]\npersonality = "ardupilot"\n' + RATE_LOOP["ardupilot"])
    r = fly(cfg, tmp_path / "run", "--setpoint", "rates", "--duration", "2")
    assert r.returncode == 1
    assert "GUID_OPTIONS" in r.stderr and "Traceback" not in r.stderr


def test_serial_link_over_a_pty_pair(tmp_path):
    cfg = CONFIGS / "demo.toml"
    with pty_pair() as (a, b), sitl(cfg, a, extra=["--baud", "921600"]):
        r = companion("run", "--connect", b, "--baud", "921600", "--config", str(cfg), "--log", str(tmp_path),
                      "--lockstep", "--duration", "4", timeout=120)
    assert r.returncode == 0, r.stderr
    assert "link budget" in r.stderr
    s = summary(tmp_path)
    assert s["e_F_rms_before_m"] < 1e-3 and s["loop"]["steps"] >= 2000


def test_link_budget_refuses_a_slow_serial_link(tmp_path):
    with pty_pair() as (a, b):
        r = companion("run", "--connect", b, "--baud", "57600", "--config", str(CONFIGS / "demo.toml"),
                      "--log", str(tmp_path), "--lockstep", timeout=60)
    assert r.returncode == 2
    assert "link budget" in r.stderr and "at most" in r.stderr and "Traceback" not in r.stderr


def test_a_sitl_that_dies_mid_flight_is_reported(tmp_path):
    cfg = CONFIGS / "demo.toml"
    port = free_udp_port()
    with sitl(cfg, f"udpin:127.0.0.1:{port}", clock="realtime") as proc:
        comp = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(cfg), "--log",
                         str(tmp_path), "--duration", "30", background=True)
        try:
            wait_line(comp, "OFFBOARD: flying", 60)
            time.sleep(1.0)
            proc.kill()  # the SITL dies
            _, err = comp.communicate(timeout=60)
        finally:
            stop(comp)
    assert comp.returncode == Outcome.LINK_LOST.exit_code, err
    assert "link lost" in err and "Traceback" not in err
    assert summary(tmp_path)["outcome"]["result"] == "error"


def wait_line(proc, words: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if words in line:
            return
        if not line and proc.poll() is not None:
            raise AssertionError(f"the companion exited ({proc.returncode}) before {words!r}")
    raise AssertionError(f"{words!r} not seen within {timeout} s")


def gcs(port: int):
    """A ground station on the SITL's second port: says hello so the SITL learns where to send."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    conn.port.bind(("127.0.0.1", 0))
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return conn


def wait_mode(conn, wanted: str, timeout: float) -> float:
    """Read every message (no recv_match) until the heartbeat shows `wanted`; return the wall time."""
    deadline = time.monotonic() + timeout
    last = conn.mav.heartbeat_encode(0, 0, 0, 0, 0)
    while time.monotonic() < deadline:
        m = conn.recv_msg()
        if m is None:
            time.sleep(0.002)
            if time.monotonic() > getattr(wait_mode, "_hb", 0):
                conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                wait_mode._hb = time.monotonic() + 1
            continue
        if m.get_type() == "HEARTBEAT" and m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
            last = m
            if mavutil.mode_string_v10(m) == wanted:
                return time.monotonic()
    raise AssertionError(f"mode {wanted} not seen within {timeout} s (last {mavutil.mode_string_v10(last)})")


@contextmanager
def flying_in_real_time(run_dir: Path, sitl_extra=()):
    """A real-time SITL with a ground station on its second port, and a companion flying in OFFBOARD."""
    cfg = CONFIGS / "demo.toml"
    p1, p2 = free_udp_port(), free_udp_port()
    with sitl(cfg, f"udpin:127.0.0.1:{p1}", f"udpin:127.0.0.1:{p2}", clock="realtime", extra=sitl_extra):
        station = gcs(p2)
        comp = companion("run", "--connect", f"udpout:127.0.0.1:{p1}", "--config", str(cfg), "--log",
                         str(run_dir), "--duration", "60", background=True)
        try:
            wait_mode(station, "OFFBOARD", 60)
            yield station, comp
        finally:
            stop(comp)
            station.close()


def test_a_companion_killed_mid_flight_leaves_the_sitl_in_its_failsafe(tmp_path):
    # The hold lasts 1 s instead of PX4's COM_FAIL_ACT_T = 5 s: what is checked is the order, hold then land.
    with flying_in_real_time(tmp_path, ["--set", "sitl.failsafe.hold_before_land_s=1"]) as (station, comp):
        time.sleep(1.0)
        comp.send_signal(signal.SIGKILL)  # no goodbye: the setpoints just stop
        # The SITL holds after COM_OF_LOSS_T of silence, then lands. When, in autopilot time, is pinned
        # deterministically in lockstep (tests/test_sitl_flight.py::test_px4_offboard_loss_holds_then_lands);
        # measured here on the wall clock it would depend on the machine's load.
        wait_mode(station, "LOITER", 10)
        wait_mode(station, "LAND", 20)


def test_sigterm_leaves_the_vehicle_safe(tmp_path):
    with flying_in_real_time(tmp_path) as (station, comp):
        time.sleep(0.5)
        comp.send_signal(signal.SIGTERM)
        _, err = comp.communicate(timeout=30)
        assert comp.returncode == 130, err
        assert "Traceback" not in err
        wait_mode(station, "LOITER", 5)  # mission.on_error = hold, asked for before it exited
    s = summary(tmp_path)
    assert s["outcome"]["result"] == "interrupted" and "LOITER" in s["left_vehicle"]
    assert s["loop"]["steps"] > 100


def test_stale_state_means_no_commands(tmp_path):
    with flying_in_real_time(tmp_path) as (station, comp):
        time.sleep(1.0)
        # Stop the payload-angle stream on every link (the SITL's default stream rate parameter).
        station.mav.param_set_send(1, 1, b"SIM_SR_PAYLOAD", 0.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        _, err = comp.communicate(timeout=60)
    assert comp.returncode == 1 and "stale state" in err and "Traceback" not in err
    # No setpoint left the companion more than a period after the last payload sample arrived.
    tlog = mavutil.mavlink_connection(str(tmp_path / "session.tlog"))
    last_payload = last_setpoint_after_engage = None
    while True:
        m = tlog.recv_msg()
        if m is None:
            break
        t = getattr(m, "_timestamp", 0.0)
        if m.get_type() == "DEBUG_VECT":
            last_payload = t
        elif m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
            last_setpoint_after_engage = t
    assert last_payload is not None and last_setpoint_after_engage is not None
    assert last_setpoint_after_engage <= last_payload + 0.25  # stale_after_s = 0.2


@pytest.mark.parametrize("args,code,words", [
    (["--connect", "udpbcast:127.0.0.1:14550"], 2, "not supported"),  # loopback-ok: a refusal (or its doc), not a use
    (["--connect", "udpout:10.0.0.1:14550"], 2, "not a loopback address"),
    (["--connect", "udpout:127.0.0.1:notaport"], 2, "port"),
    (["--duration", "-1"], 2, "--duration"),
    (["--setpoint", "torque"], 2, "--setpoint"),
    (["--busy-poll"], 2, "--busy-poll: applies to --lockstep only"),
    (["--lockstep", "--pin-cpu", "100000"], 2, "--pin-cpu: CPU 100000 is not one this process may run on"),
])
def test_bad_arguments_get_clear_errors(tmp_path, args, code, words):
    base = {"--connect": "udpout:127.0.0.1:9", "--config": str(CONFIGS / "demo.toml"), "--log": str(tmp_path)}
    argv = []
    for k, v in base.items():
        if k not in args:
            argv += [k, v]
    r = companion("run", *argv, *args, timeout=60)
    assert r.returncode == code, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


def test_no_autopilot_is_a_timeout_not_a_hang(tmp_path):
    cfg = config_with(tmp_path, "demo", "\n[mavlink]\nheartbeat_timeout_s = 1.0\n")
    r = companion("run", "--connect", f"udpout:127.0.0.1:{free_udp_port()}", "--config", str(cfg), "--log",
                  str(tmp_path / "run"), timeout=60)
    assert r.returncode == 5 and "heartbeat" in r.stderr and "Traceback" not in r.stderr


def test_bad_config_fails_before_connecting(tmp_path):
    cfg = config_with(tmp_path, "demo", "\n[mavlink]\nsetpoint = \"torque\"\n")
    r = companion("run", "--connect", "udpout:127.0.0.1:9", "--config", str(cfg), "--log", str(tmp_path / "r"),
                  timeout=60)
    assert r.returncode == 2 and "mavlink.setpoint" in r.stderr and "Traceback" not in r.stderr


def test_every_way_a_flight_ends_has_an_outcome():
    import companion.mavlink.budget  # noqa: F401  (each module that defines an error class)
    import slungload.io.link  # noqa: F401
    from companion.mavlink.flight import EXIT_INTERRUPTED
    from slungload.errors import CompanionError

    def subclasses(cls):
        for sub in cls.__subclasses__():
            yield sub
            yield from subclasses(sub)

    codes = {cls.exit_code for cls in (CompanionError, *subclasses(CompanionError))}
    assert codes <= {o.exit_code for o in Outcome}, codes
    assert Outcome(EXIT_INTERRUPTED) is Outcome.INTERRUPTED and Outcome(0) is Outcome.COMPLETED


def test_the_run_and_demo_parsers_load_without_the_flight_runtime():
    # `companion run --help` must start at once: the modules that define the parsers import no numpy,
    # pymavlink or controller at load time (fly() does).
    code = ("import sys, companion.mission, companion.studies.demo; "
            "print(sorted(m for m in ('numpy', 'pymavlink', 'companion.controllers', 'zenoh') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_the_cascade_is_refused_with_actuator_setpoints(tmp_path):
    r = companion("run", "--connect", "udpout:127.0.0.1:9", "--config", "cascade", "--setpoint", "actuator",
                  "--log", str(tmp_path / "r"), timeout=60)
    assert r.returncode == 2 and "mavlink.setpoint" in r.stderr and "attitude" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "r").exists()


@pytest.mark.parametrize("setpoint", ["attitude", "rates"])
def test_the_cascade_flies_through_the_autopilots_loops(tmp_path, setpoint):
    r = fly(CONFIGS / "cascade.toml", tmp_path, "--setpoint", setpoint, "--duration", "8")
    assert r.returncode == 0, r.stderr
    s = summary(tmp_path)
    assert s["controller"] == "cascade" and s["outcome"]["name"] == "COMPLETED"
    assert s["e_F_rms_before_m"] < 1e-3, s["e_F_rms_before_m"]
    assert s["tau_max_abs_Nm"] is None  # the torque is the autopilot's
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    assert np.all(np.abs(log["theta_sp"]) < 0.1) and np.all(np.isfinite(log["q_sp"]))


def test_position_at_50_hz_and_attitude_at_250_hz_fly(tmp_path):
    # As PX4 streams them: the EKF's position slower than the attitude; no state set shares a timestamp.
    rates = ["--set", "controller.rate_hz=250", "--set", "sitl.lockstep_rate_hz=250"]
    r = fly(CONFIGS / "cascade.toml", tmp_path, "--setpoint", "attitude", "--duration", "8", *rates,
            "--set", "mavlink.position_rate_hz=50", sitl_extra=rates)
    assert r.returncode == 0, r.stderr
    s = summary(tmp_path)
    assert s["loop"]["steps"] == pytest.approx(8 * 250, abs=2)  # a step per attitude sample, not per position
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    assert np.nanmax(log["age_position_s"]) == pytest.approx(0.016, abs=1e-6)  # up to 4 periods old
    assert np.nanmax(log["age_attitude_s"]) == 0.0
    assert s["e_F_rms_before_m"] < 1e-3, s["e_F_rms_before_m"]

