"""Flights through a real autopilot's link, in lockstep with the SITL's delay injection (issue 10).

Every number is judged on the SITL's truth (truth.csv), not on what the companion believed: the payload's
true horizontal position against the reference the companion flew (companion/studies/bench_link.py).
"""

import json
from pathlib import Path

import numpy as np
import pytest

from companion.config import load as load_scenario
from companion.studies.bench_link import truth_metrics
from slungload.io.config import parse_override
from slungload.io.ports import free_udp_port
from tests.procs import ROOT, companion, sitl

CONFIGS = ROOT / "configs"


def fly(config, run: Path, *sets: str, duration: float = 10.0, setpoint: str | None = None):
    """A lockstep flight with `sets` (KEY=VALUE) on both sides; the SITL logs its truth into run/sitl."""
    args = [a for kv in sets for a in ("--set", kv)]
    port = free_udp_port()
    with sitl(config, f"udpin:127.0.0.1:{port}", extra=args, log_dir=run / "sitl"):
        r = companion("run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(config), "--lockstep",
                      "--log", str(run), "--duration", str(duration), *(("--setpoint", setpoint) if setpoint else ()),
                      *args, timeout=300)
    return r, json.loads((run / "summary.json").read_text())


def truth(run: Path, summary: dict, config, *sets: str) -> dict:
    return truth_metrics(run, summary, load_scenario(str(config), overrides=dict(parse_override(s) for s in sets)))


def test_the_predicted_state_is_the_delayed_truth(tmp_path):
    # Torque commands act 4 ms after they are sent, samples arrive 6 ms after they are taken: the state the
    # controller acts on is the one the truth has when its command acts, to the float32 of the samples.
    sets = ("sitl.link.up_delay_s=0.004", "sitl.link.down_delay_s=0.006", "mavlink.predictor.enabled=true",
            "mavlink.predictor.setpoint_delay_s=0.004")
    r, s = fly(CONFIGS / "demo.toml", tmp_path, *sets, duration=3.0)
    assert r.returncode == 0, r.stderr
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    tr = np.genfromtxt(tmp_path / "sitl" / "truth.csv", delimiter=",", names=True)
    assert np.all(log["age_attitude_s"][5:] == pytest.approx(0.006)) and np.all(log["horizon_s"][5:] == 0.010)
    row_at = {int(round(1e3 * t)): i for i, t in enumerate(tr["t_boot"])}
    names = ("x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad")
    pred, acting, sampled = [], [], []
    for row in log[(log["t"] > 0.1) & (log["t"] <= 3.0)]:
        t_act = int(round(1e3 * (row["t"] + s["t0_autopilot_s"] + 0.004)))
        pred.append([row[n] for n in names])
        acting.append([tr[n][row_at[t_act]] for n in names])
        sampled.append([tr[n][row_at[t_act - 10]] for n in names])
    pred, acting, sampled = np.array(pred), np.array(acting), np.array(sampled)
    assert np.all(np.isnan(log["alpha_sigma"])) and np.all(log["F_e_d"] == 0.0)  # a cable sensor; the plane
    err = np.abs(pred - acting)
    assert np.percentile(err, 99, axis=0).max() < 1e-6, np.percentile(err, 99, axis=0)
    # The newest samples as they are would be 10 ms off: millimetres, and tens of mrad/s.
    assert np.abs(sampled - acting)[:, 0].mean() > 1e-3


def test_the_torque_law_through_5_ms_each_way_needs_the_predictor(tmp_path):
    # `improved` through the actuator adapter, 5 ms each way (what crashed every time before this issue).
    sets = ("sitl.link.up_delay_s=0.005", "sitl.link.down_delay_s=0.005")
    r, s = fly(CONFIGS / "demo.toml", tmp_path / "without", *sets, duration=10.0)
    assert r.returncode != 0 and s["outcome"]["name"] in ("IMPLAUSIBLE_STATE", "CRASHED"), s["outcome"]
    r, s = fly(CONFIGS / "demo.toml", tmp_path / "with", *sets, "mavlink.predictor.enabled=true", duration=10.0)
    assert r.returncode == 0, r.stderr
    m = truth(tmp_path / "with", s, CONFIGS / "demo.toml")
    assert m["e_F_rms_m"] < 1e-3 and 0.5 <= m["u1_lo"] and m["u1_hi"] <= 2.0, m


def test_a_lockstep_flight_through_a_jittered_link_is_reproducible(tmp_path):
    # Jitter, noise, 50 Hz streams and the predictor's TIMESYNC delay: the same flight twice, whatever the wall
    # clock did meanwhile (how fast the companion connected, its 1 Hz heartbeats): the same truth, to the bit.
    for run in ("a", "b"):
        r, _ = fly(CONFIGS / "px4.toml", tmp_path / run, duration=4.0)
        assert r.returncode == 0, r.stderr
    a, b = ((tmp_path / run / "sitl" / "truth.csv").read_bytes() for run in ("a", "b"))
    assert len(a) > 10_000 and a == b


def test_the_cascade_flies_the_px4_link(tmp_path):
    # configs/px4.toml: 10 ms + up to 5 ms each way, 250 Hz state, position at 50 Hz, noise, estimator latency,
    # PX4's inner loops, an uncompensated thrust curve, motor lag; rates setpoints with the predictor.
    r, s = fly(CONFIGS / "px4.toml", tmp_path, duration=15.0)
    assert r.returncode == 0, r.stderr
    m = truth(tmp_path, s, CONFIGS / "px4.toml")
    assert m["e_F_rms_m"] < 5e-3 and m["tv_N_per_s"] < 25.0, m
    assert 0.5 <= m["u1_lo"] and m["u1_hi"] <= 2.0, m
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    assert np.nanmax(log["age_position_s"]) > 0.02  # 50 Hz, delayed and jittered: the fusion carried them
    # The watchdog's attitude response check judged the flight, far inside its bound (0.05 rad rms).
    assert s["watchdog"]["verdict"] is None and s["watchdog"]["attitude_error_rms_max_rad"] < 0.01


@pytest.mark.parametrize("sets", [("sitl.link.up_delay_s=0.03", "sitl.link.down_delay_s=0.03"),
                                  ("sitl.px4.mc_pitch_p=3.25", "sitl.px4.authority=100"),
                                  ("sitl.px4.mc_pitch_p=9.75", "sitl.px4.authority=300")],
                         ids=["30 ms", "inner loops x0.5", "inner loops x1.5"])
def test_the_cascade_survives_a_slow_link_and_inner_loops_off_design(tmp_path, sets):
    r, s = fly(CONFIGS / "px4.toml", tmp_path, *sets, duration=10.0)
    assert r.returncode == 0, r.stderr
    m = truth(tmp_path, s, CONFIGS / "px4.toml", *sets)
    assert m["e_F_rms_m"] < 1e-2 and m["tv_N_per_s"] < 25.0, m


def test_the_ardupilot_vehicle_flies(tmp_path):
    r, s = fly(CONFIGS / "ardupilot.toml", tmp_path, duration=10.0)
    assert r.returncode == 0, r.stderr
    assert s["autopilot"] == "ardupilot" and "BRAKE" in s["left_vehicle"]
    m = truth(tmp_path, s, CONFIGS / "ardupilot.toml")
    assert m["e_F_rms_m"] < 5e-3, m


def test_the_swing_estimated_from_the_imu_flies_without_a_cable_sensor(tmp_path):
    # No DEBUG_VECT at all: the cable angle from HIGHRES_IMU's specific force (companion/estimation/swing.py).
    r, s = fly(CONFIGS / "px4.toml", tmp_path, "estimator.swing=imu", duration=10.0)
    assert r.returncode == 0, r.stderr
    # PX4 streams DEBUG_VECT at boot until the companion turns it off; it is never used.
    assert s["session_counts"].get("DEBUG_VECT", 0) < 50 and s["session_counts"]["HIGHRES_IMU"] > 2000
    # The SITL holds its world still until OFFBOARD, rates and all, which no pendulum does: the estimate
    # takes about a second to settle once the world moves, and that second is most of the error.
    m = truth(tmp_path, s, CONFIGS / "px4.toml")
    assert m["e_F_rms_m"] < 1e-2, m
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    tr = np.genfromtxt(tmp_path / "sitl" / "truth.csv", delimiter=",", names=True)
    ages = np.vstack([log["age_position_s"], log["age_attitude_s"], log["age_payload_s"]]).min(axis=0)
    t_act = log["t"] + s["t0_autopilot_s"] - ages + log["horizon_s"]  # the time the state was carried to
    err = log["alpha"] - np.interp(t_act, tr["t_boot"], tr["alpha"])
    assert np.sqrt(np.mean(err[log["t"] > 2.0] ** 2)) < 2e-3  # issue 11's target: 5e-3 rad
    # The estimate's own uncertainty is logged, and covers its error.
    late = log["t"] > 2.0
    assert np.all(np.isfinite(log["alpha_sigma"])) and np.all(log["alpha_sigma"][late] < 0.02)
    assert np.median(log["alpha_sigma"][late]) > np.sqrt(np.mean(err[late] ** 2))
    np.testing.assert_allclose(log["alpha_n_est"], -log["alpha"], atol=1e-12)  # north of the vehicle: positive
