"""Controllers: the paper's laws as published (corrected), the improved options, LQR, gains, closed loop."""

import numpy as np
import pytest

from companion import config
from slungload import model
from companion.studies import simulate
from slungload import flatness
from companion.controllers import Channel, LqrController, LqrSettings, SlidingModeController, SlidingModeSettings
from companion.controllers.gains import coefficients_from_poles, check_hurwitz
from companion.controllers.lqr import augmented_linearization
from slungload.errors import ConfigError
from companion.metrics import COL
from slungload.references import REF_F, REF_SIZE, REF_Z, Reference, Sinusoid
from slungload.params import TABLE_I
from slungload.plant import Plant

P = TABLE_I
K, K6, a = flatness.flat_gains(P.as_array())
ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def load(name, **override):
    return config.load(name, overrides={path.replace("__", "."): value for path, value in override.items()})


def test_poles_give_the_paper_gains():
    np.testing.assert_allclose(coefficients_from_poles([-2] * 5, "k"), [10, 40, 80, 80, 32])
    np.testing.assert_allclose(coefficients_from_poles(["-1+2j", "-1-2j"], "k"), [2, 5])


@pytest.mark.parametrize("gains", [[1.0, -2.0], [0.0, 1.0], [1.0, 1.0, 5.0]])
def test_non_hurwitz_gains_are_refused(gains):
    with pytest.raises(ConfigError, match="my.key.*not Hurwitz"):
        check_hurwitz(gains, "my.key")


def test_unpaired_complex_pole_is_refused():
    with pytest.raises(ConfigError, match="conjugate"):
        coefficients_from_poles(["-1+2j", -3], "k")


def reference_sample(t=1.3):
    return Reference(F=Sinusoid(0.0, 1.0, 20.0), z=Sinusoid(2.0, 0.5, 20.0)).sample(t)


def test_paper_controller_is_eqs_47_and_56_with_corrected_coefficients():
    ctrl = load("paper").build_controller()
    s = np.array([0.1, 0.05, 2.01, -0.02, 0.012, 0.03, 0.01, -0.02])
    ref = reference_sample()
    cmd = ctrl.update(0.0, s, ref)
    lam, rho, rho1 = 5.0, 50.0, 1.0
    gam = [10.0, 40.0, 80.0, 80.0, 32.0]  # gamma_4 .. gamma_0 from (s + 2)^5
    ez, ezd = s[2] - ref[REF_Z], s[3] - ref[REF_Z + 1]
    sz = ezd + lam * ez
    u1 = (-lam * ezd - rho * np.sign(sz) + ref[REF_Z + 2]) / model.g_z(s[4], s[6], P.as_array())
    e = flatness.flag(s, P) - ref[REF_F:REF_F + 6]
    sigma = e[5] + gam[0] * e[4] + gam[1] * e[3] + gam[2] * e[2] + gam[3] * e[1] + gam[4] * e[0]
    u2 = ref[REF_F + 6] - (gam[0] * e[5] + gam[1] * e[4] + gam[2] * e[3] + gam[3] * e[2] + gam[4] * e[1]) \
        - rho1 * np.sign(sigma)
    tau = u2 / K6
    assert cmd.s == pytest.approx(sz) and cmd.sigma == pytest.approx(sigma)
    assert cmd.u1 == pytest.approx(min(max(u1, 0.0), 20.0))
    assert cmd.tau == pytest.approx(tau, rel=1e-12)
    assert cmd.e_F == pytest.approx(e[0]) and cmd.e_z == pytest.approx(ez)


def test_improved_with_everything_off_is_the_paper():
    paper = load("paper").build_controller()
    gam = tuple(coefficients_from_poles([-2] * 5, "k"))
    off = SlidingModeSettings(altitude=Channel(surface=(5.0,), switching="sign", rho=50.0),
                              flat=Channel(surface=gam, switching="sign", rho=1.0))
    improved = SlidingModeController(off, P, 1000.0, 20.0, 1.0)
    rng = np.random.default_rng(3)
    for k in range(20):
        s = rng.normal(scale=0.02, size=8) + np.array([0, 0, 2, 0, 0, 0, 0, 0])
        ref = reference_sample(0.1 * k)
        assert improved.update(0.001 * k, s, ref) == paper.update(0.001 * k, s, ref)


def test_compensation_of_the_known_term_changes_the_torque_by_a_F4():
    gam = tuple(coefficients_from_poles([-2] * 5, "k"))
    mk = lambda comp: SlidingModeController(
        SlidingModeSettings(altitude=Channel(surface=(5.0,), switching="boundary", rho=1.0, phi=1.0),
                            flat=Channel(surface=gam, switching="boundary", rho=1.0, phi=1.0, compensate=comp)),
        P, 1000.0, 20.0, 1.0)
    s = np.array([0.0, 0.0, 2.0, 0.0, 0.004, 0.0, 0.001, 0.0])
    ref = np.zeros(REF_SIZE)
    ref[REF_Z] = 2.0
    d_tau = mk(True).update(0, s, ref).tau - mk(False).update(0, s, ref).tau
    F4 = K * (s[4] - s[6])
    assert d_tau == pytest.approx(a * F4 / K6, rel=1e-9)


def test_commands_are_clipped_and_flagged():
    ctrl = load("improved").build_controller()
    s = np.array([0.0, 0.0, -5.0, -3.0, 0.0, 0.0, 0.0, 0.0])  # far below the reference: full thrust
    cmd = ctrl.update(0.0, s, reference_sample())
    assert cmd.u1 == 20.0 and cmd.sat_u1
    s = np.array([0.0, 0.0, 50.0, 3.0, 0.0, 0.0, 0.0, 0.0])  # far above: no thrust, never negative
    cmd = ctrl.update(0.001, s, reference_sample())
    assert cmd.u1 == 0.0 and cmd.sat_u1


def test_lqr_closed_loop_is_hurwitz_and_bad_weights_are_refused():
    ctrl = load("lqr").build_controller()
    A, B = augmented_linearization(P)
    assert np.linalg.eigvals(A - B @ ctrl.K).real.max() < 0
    with pytest.raises(ConfigError, match="controller.lqr.r"):
        LqrController(LqrSettings(q=(1.0,) * 10, r=(1.0, 0.0)), P, 1000, 20, 1)
    with pytest.raises(ConfigError, match="controller.lqr.q"):
        LqrController(LqrSettings(q=(1.0,) * 9, r=(1.0, 1.0)), P, 1000, 20, 1)


def test_update_api_reproduces_the_simulator_log():
    """Controller.update with a zero-order hold on Plant.step gives the simulator's rows exactly."""
    scn = load("improved", simulation__duration=0.5)
    res = simulate.run(scn)
    ctrl = scn.build_controller()
    plant = Plant(scn.plant, scn.plant_rate_hz, scn.plant_limits.u1_max, scn.plant_limits.tau_max,
                  state=scn.initial_state())
    for k in range(200):
        t = k / 1000.0
        row = res.log[k]
        np.testing.assert_allclose(plant.state, row[COL["x"]:COL["alphad"] + 1], rtol=1e-12, atol=1e-15)
        cmd = ctrl.update(t, plant.state, scn.reference.sample(t))
        u1, tau = plant.step(cmd.u1, cmd.tau, duration=1e-3)
        assert (u1, tau) == pytest.approx((row[COL["u1"]], row[COL["tau"]]), rel=1e-12)


def test_improved_meets_the_targets_on_the_paper_scenario():
    s = simulate.run(load("improved")).summary
    hover = P.hover_thrust
    assert s["e_F_rms_before_m"] <= 1e-3
    assert s["e_F_rms_after_m"] <= 5e-3
    assert s["e_z_rms_m"] <= 1e-3
    assert s["alpha_max_abs_rad"] <= 0.015
    assert 0.5 * hover <= s["u1_min_N"] and s["u1_max_N"] <= 2 * hover
    assert s["u1_total_variation_N_per_s"] <= 50.0


def test_paper_controller_tracks_before_the_disturbances():
    s = simulate.run(load("paper", simulation__duration=40.0)).summary
    assert s["e_F_rms_before_m"] < 5e-3 and s["e_z_rms_before_m"] < 5e-3
    assert s["u1_total_variation_N_per_s"] > 1e3  # the sign law chatters between the thrust limits


@pytest.mark.parametrize("integral,observer", [(True, 0.0), (False, 30.0), (True, 30.0), (False, 0.0)])
def test_integral_action_or_the_observer_rejects_steady_wind(integral, observer):
    scn = load("wind", controller__improved__flat__integral=integral, controller__improved__flat__observer=observer,
               controller__improved__flat__poles=[-3.0] * (6 if integral else 5))
    res = simulate.run(scn)
    last = np.abs(res.log[-5000:, COL["e_F"]])  # the last 5 s, long after the gust
    if integral or observer:
        assert last.max() < 2e-3
    else:
        assert last.mean() > 0.1  # without either, the steady 0.3 N force leaves an offset of about a metre


def test_swing_observer_is_what_rejects_body_forces():
    on = simulate.run(load("wind")).summary
    off = simulate.run(load("wind", controller__improved__flat__observer=0.0)).summary
    assert on["e_F_rms_after_m"] < 0.5 * off["e_F_rms_after_m"]


def test_lqr_without_scipy_names_the_extra(monkeypatch):
    import sys

    from slungload.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "scipy.linalg", None)  # `from scipy.linalg import ...` now raises
    with pytest.raises(MissingExtraError, match=r"slungload\[lqr\]"):
        load("lqr").build_controller()
