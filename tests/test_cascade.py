"""The cascade through PX4's inner loops and a delayed link: it flies the paper scenario; the design tool's numbers."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from companion import config
from companion.studies import analyze, simulate
from slungload import autopilot_loops as ap
from slungload.errors import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASCADE = os.path.join(ROOT, "configs", "cascade.toml")


def fly(**overrides):
    scn = config.load(CASCADE, overrides={f"simulation.{k}": v for k, v in overrides.items()})
    return scn, simulate.run(scn)


SNIPPET = """
import json, sys
from companion import config
from companion.studies import simulate
scn = config.load(sys.argv[1], overrides={"simulation.jitter_s": 0.005})
r = simulate.run(scn, duration=3.0)
print(json.dumps(r.log[::25].tolist()))
"""


def test_kernel_and_loops_compiled_equal_plain_python():
    logs = []
    for jit in ("1", "0"):
        env = dict(os.environ, SLUNGLOAD_JIT=jit)
        out = subprocess.run([sys.executable, "-c", SNIPPET, CASCADE], cwd=ROOT, env=env, capture_output=True,
                             text=True, check=True, timeout=300)
        logs.append(np.array(json.loads(out.stdout)))
    assert logs[0].shape[0] == 120
    np.testing.assert_allclose(logs[0], logs[1], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("case, overrides, e_F_max", [
    ("10 ms + 5 ms jitter", {"delay_s": 0.010, "jitter_s": 0.005}, 0.005),
    ("30 ms", {"delay_s": 0.030}, 0.005),
    ("bandwidth x0.5", {"delay_s": 0.010, "px4.bandwidth_scale": 0.5}, 0.01),
    ("bandwidth x1.5", {"delay_s": 0.010, "px4.bandwidth_scale": 1.5}, 0.01),
])
def test_cascade_flies_the_paper_scenario_through_px4_loops(case, overrides, e_F_max):
    scn, r = fly(**overrides)
    s = r.summary
    hover = scn.plant.total_mass * scn.plant.g
    assert r.diverged_at is None and s["simulated_s"] == pytest.approx(100.0), case
    assert s["e_F_rms_m"] <= e_F_max, (case, s["e_F_rms_m"])
    assert s["e_z_rms_m"] <= 0.02, (case, s["e_z_rms_m"])
    assert s["theta_max_abs_rad"] < 0.1, case
    assert 0.5 * hover <= s["u1_min_N"] and s["u1_max_N"] <= 2.0 * hover, case
    assert s["u1_total_variation_N_per_s"] <= 25.0, case
    assert s["u1_saturated_fraction"] == 0.0, case


def test_beyond_the_delay_analyze_reports_it_crashes_and_within_it_flies():
    scn = config.load(CASCADE, overrides={"simulation.px4.bandwidth_scale": 0.5})
    limit = analyze.largest_delay(scn, bandwidth_scale=0.5)
    assert 0.03 < limit < 0.1
    _, inside = fly(delay_s=round(0.8 * limit, 4), **{"px4.bandwidth_scale": 0.5})
    _, beyond = fly(delay_s=round(1.3 * limit, 4), **{"px4.bandwidth_scale": 0.5})
    assert inside.summary["e_F_rms_m"] < 0.01 and inside.summary["theta_max_abs_rad"] < 0.1
    assert beyond.diverged_at is not None or beyond.summary["theta_max_abs_rad"] > 1.0


@pytest.mark.parametrize("k, T", [(2.0, 0.05), (10.0, 0.02)])
def test_margins_of_an_integrator_with_delay(k, T):
    w = np.logspace(-2, 3, 20000)
    m = analyze.margins(w, k * np.exp(-1j * w * T) / (1j * w))
    assert m.gain_crossover == pytest.approx(k, rel=1e-3)
    assert m.phase_margin == pytest.approx(90.0 - math.degrees(k * T), abs=0.05)
    assert m.delay_margin == pytest.approx(math.pi / (2 * k) - T, rel=1e-3)
    assert m.phase_crossover == pytest.approx(math.pi / (2 * T), rel=1e-3)
    assert m.gain_margin == pytest.approx(math.pi / (2 * T * k), rel=1e-3)


def test_margins_of_a_first_order_lag_with_delay():
    k, tau, T = 5.0, 0.2, 0.03
    w = np.logspace(-2, 3, 20000)
    m = analyze.margins(w, k * np.exp(-1j * w * T) / (1 + 1j * w * tau))
    wc = math.sqrt(k * k - 1) / tau
    pm = math.pi - math.atan(wc * tau) - wc * T
    assert m.gain_crossover == pytest.approx(wc, rel=1e-3)
    assert m.phase_margin == pytest.approx(math.degrees(pm), abs=0.05)
    assert m.delay_margin == pytest.approx(pm / wc, rel=1e-3)


def test_largest_delay_by_eigenvalues_matches_the_frequency_response_margins():
    # lqr at hover: thrust and torque loops are decoupled, so a delay on both destabilizes at the smaller margin.
    scn = config.load(os.path.join(ROOT, "configs", "lqr.toml"))
    loop = analyze.Loop(scn, 0)
    dm = min(analyze.loop_margins(loop, ch).delay_margin for ch in analyze.CHANNELS.values())
    step = 1.0 / scn.plant_rate_hz
    assert analyze.largest_delay(scn) == pytest.approx(dm, abs=step)


def test_analyze_reports_the_cascade_tolerates_realistic_links():
    r = analyze.analyze(config.load(CASCADE))
    assert r["stable"]
    assert r["largest_delay_s"] >= 0.03
    lo, hi = r["bandwidth_range"]
    assert lo <= 0.5 and hi >= 1.5
    assert r["margins"]["thrust"].phase_margin > 45.0


def test_analyze_through_rates_puts_the_attitude_loop_across_the_link():
    # Through rates setpoints the companion closes the attitude loop the autopilot would have closed: its
    # delay is then inside that loop, and less of it is tolerated than through attitude setpoints.
    scn = config.load(CASCADE)
    att, rates = analyze.analyze(scn, "attitude"), analyze.analyze(scn, "rates")
    assert att["setpoint"] == "attitude" and rates["setpoint"] == "rates"
    assert 0.0 < rates["largest_delay_s"] < 0.75 * att["largest_delay_s"]
    # A torque-level law through rates inverts a model of the rate loop, whose bandwidth it must be told.
    with pytest.raises(ConfigError, match="mavlink.rate_loop_bandwidth"):
        analyze.analyze(config.load(os.path.join(ROOT, "configs", "lqr.toml")), "rates")
    with pytest.raises(ConfigError, match="--setpoint"):
        analyze.analyze(scn, "actuator")


def test_link_is_a_pure_delay_in_plant_steps():
    arrive = ap.arrivals(6, 2, 3)  # a command every 2 plant steps, 3 steps of delay
    np.testing.assert_array_equal(arrive, [3, 5, 7, 9, 11, 13])
    buf = np.zeros((4, ap.LINK_WIDTH))
    held = np.full(3, -1.0)
    head, count, seen = 0, 0, []
    for step in range(12):
        if step % 2 == 0:
            head, count = ap.link_send(buf, head, count, arrive[step // 2], step // 2, 0.0, 0.0)
        head, count = ap.link_receive(buf, head, count, step, held)
        seen.append(held[0])
    assert seen == [-1, -1, -1, 0, 0, 1, 1, 2, 2, 3, 3, 4]


def test_jitter_keeps_order_and_bounds():
    arrive = ap.arrivals(1000, 2, 20, 10, seed=3)
    sent = np.arange(1000) * 2
    assert np.all(np.diff(arrive) >= 0)
    assert np.all(arrive - sent >= 20) and np.all(arrive - sent <= 30)


def test_px4_loops_settle_on_an_attitude_setpoint():
    from slungload.params import PhysicalParams

    p = PhysicalParams(M=0.5, m_c=0.2, l=0.3, g=9.8, I_theta=0.1).as_array()
    gains = ap.px4_gains(0.1)
    s = np.array([0, 0, 2.0, 0, 0, 0, 0, 0])
    mem = np.zeros(ap.AM_SIZE)
    out = np.zeros(2)
    ap.advance(s, ap.ATTITUDE, 0.05, 0.0, 6.86, 0.0, 0.0, 0.0, p, 0.0005, 400, 20.0, 1.0, gains, mem, out)
    # After 0.2 s (1.3 attitude time constants) it is on its way, after 1 s it is there.
    assert 0.02 < s[4] < 0.05
    ap.advance(s, ap.ATTITUDE, 0.05, 0.0, 6.86, 0.0, 0.0, 0.0, p, 0.0005, 1600, 20.0, 1.0, gains, mem, out)
    assert s[4] == pytest.approx(0.05, abs=1e-3)


def test_the_cascade_needs_an_inner_loop_and_torque_laws_refuse_one():
    with pytest.raises(ConfigError, match="simulation.inner_loop"):
        simulate.run(config.load(CASCADE, overrides={"simulation.inner_loop": "none"}), duration=0.1)
    with pytest.raises(ConfigError, match="simulation.inner_loop"):
        simulate.run(config.load(CASCADE, "improved"), duration=0.1)


def test_cascade_table_is_validated():
    with pytest.raises(ConfigError, match="controller.cascade.poles"):
        config.load(CASCADE, overrides={"controller.cascade.poles": [-2.0, -2.0, 2.0, -2.0, -2.0]})
    with pytest.raises(ConfigError, match="controller.cascade.altitude_poles"):
        config.load(CASCADE, overrides={"controller.cascade.altitude_poles": [-3.0, -3.0]})


def test_analyze_command_prints_the_margins_and_refuses_a_switching_law_in_one_line():
    run = [sys.executable, "-m", "companion.cli", "analyze", "--config"]
    ok = subprocess.run(run + ["lqr"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "loop broken at the plant torque" in ok.stdout and "largest command delay it tolerates: 9.0 ms" in ok.stdout
    bad = subprocess.run(run + ["paper"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().count("\n") == 0 and "controller.type: paper" in bad.stderr
