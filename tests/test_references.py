"""References carry exact derivatives: checked against finite differences, and rest-to-rest for transports; the 3D
reference's layout, its config keys, and the 3D world starting on it."""

import numpy as np
import pytest

from companion import config
from slungload import flatness, frames
from slungload.errors import ConfigError
from slungload.references import (
    F_ORDER, REF3_FE, REF3_FN, REF3_SIZE, REF3_YAW, REF3_Z, REF_F, REF_SIZE, REF_Z, Hold, Reference, Reference3D,
    Sinusoid, Transport,
)


def finite_difference_check(sig, t, order, h=1e-3, rtol=1e-5):
    d = sig.derivatives(t, order + 1)
    for k in range(order):
        # Central difference of the k-th derivative against the (k+1)-th.
        num = (sig.derivatives(t + h, k)[k] - sig.derivatives(t - h, k)[k]) / (2 * h)
        scale = max(1.0, np.max(np.abs(d[k + 1])))
        np.testing.assert_allclose(num, d[k + 1], atol=rtol * scale, err_msg=f"derivative {k + 1}")


def test_sinusoid_derivatives():
    sig = Sinusoid(offset=2.0, amplitude=0.5, period=20.0, phase=0.3)
    t = np.linspace(0, 40, 401)
    finite_difference_check(sig, t, F_ORDER)
    assert sig.derivatives(5.0, 0)[0] == pytest.approx(2.0 + 0.5 * np.sin(2 * np.pi * 5 / 20 + 0.3))


def test_hold_is_constant():
    d = Hold(1.5).derivatives(np.array([0.0, 3.0]), 6)
    assert np.all(d[0] == 1.5) and np.all(d[1:] == 0.0)


def test_transport_derivatives_and_rest_to_rest():
    sig = Transport(start=0.0, end=3.0, t_start=2.0, duration=8.0)
    t = np.linspace(2.05, 9.95, 300)
    finite_difference_check(sig, t, F_ORDER, h=1e-3, rtol=1e-4)
    before, after = sig.derivatives(np.array([0.0, 2.0]), 6), sig.derivatives(np.array([10.0, 15.0]), 6)
    assert np.all(before[0] == 0.0) and np.allclose(after[0], 3.0, atol=1e-12)
    assert np.allclose(before[1:], 0.0) and np.allclose(after[1:], 0.0)
    # F^(6) is continuous at both ends: a 6th-order chain can follow it.
    eps = 1e-6
    edges = sig.derivatives(np.array([2.0 + eps, 10.0 - eps]), 6)
    assert np.all(np.abs(edges[6]) < 1e-4 * np.max(np.abs(sig.derivatives(t, 6)[6])))
    # Monotone rise from A to B.
    assert np.all(np.diff(sig.derivatives(t, 0)[0]) > 0)


def test_reference_sample_layout():
    ref = Reference(F=Sinusoid(0.0, 1.0, 20.0), z=Sinusoid(2.0, 0.5, 20.0))
    s = ref.sample(1.0)
    assert s.shape == (REF_SIZE,)
    assert s[REF_F] == pytest.approx(np.sin(2 * np.pi / 20))
    assert s[REF_Z] == pytest.approx(2.0 + 0.5 * np.sin(2 * np.pi / 20))
    assert s[REF_F + 6] == pytest.approx(-(2 * np.pi / 20) ** 6 * np.sin(2 * np.pi / 20))
    table = ref.table(np.array([0.0, 1.0]))
    np.testing.assert_allclose(table[1], s)


def scenario3d(**reference):
    """The paper's scenario in the 3D world with `reference` tables added (dotted overrides)."""
    overrides = {"world.model": "3d", **{f"reference.{k}": v for k, v in reference.items()}}
    return config.load("paper", overrides=overrides)


def test_reference3d_sample_layout():
    ref = Reference3D(F_n=Sinusoid(0.0, 1.0, 20.0), F_e=Sinusoid(0.0, 0.5, 14.0), z=Sinusoid(2.0, 0.5, 20.0),
                      yaw=Transport(0.0, 0.5, 1.0, 4.0))
    s = ref.sample(2.0)
    assert s.shape == (REF3_SIZE,) == (17,)
    assert (REF3_FN, REF3_FE, REF3_Z, REF3_YAW) == (0, 6, 12, 15)
    for first, sig, n in ((REF3_FN, ref.F_n, 6), (REF3_FE, ref.F_e, 6), (REF3_Z, ref.z, 3), (REF3_YAW, ref.yaw, 2)):
        np.testing.assert_array_equal(s[first:first + n], sig.derivatives(2.0, n - 1))
    np.testing.assert_array_equal(ref.table([0.5, 2.0])[1], s)
    planar = ref.planar().sample(2.0)
    np.testing.assert_array_equal(planar[REF_F:REF_F + 6], s[REF3_FN:REF3_FN + 6])
    np.testing.assert_array_equal(planar[REF_Z:REF_Z + 3], s[REF3_Z:REF3_Z + 3])


def test_a_transport_in_any_direction_is_a_straight_line():
    # North 3 m and East -4 m over the same 8 s: every derivative keeps the direction (3, -4).
    north, east = Transport(0.0, 3.0, 2.0, 8.0), Transport(1.0, -3.0, 2.0, 8.0)
    t = np.linspace(0.0, 12.0, 241)
    dn, de = north.derivatives(t, 6), east.derivatives(t, 6)
    np.testing.assert_allclose(4.0 * (dn[0] - 0.0), -3.0 * (de[0] - 1.0), atol=1e-12)
    np.testing.assert_allclose(4.0 * dn[1:], -3.0 * de[1:], atol=1e-9)


def test_the_3d_reference_from_the_config_and_the_planar_world_refusing_it():
    scn = scenario3d(F_e={"kind": "sinusoid", "amplitude": 0.5, "period": 14.0},
                     yaw={"kind": "hold", "value": 0.5})
    s = scn.reference3d.sample(3.0)
    assert s[REF3_FE] == pytest.approx(0.5 * np.sin(2 * np.pi * 3.0 / 14.0)) and s[REF3_YAW:].tolist() == [0.5, 0.0]
    assert s[REF3_FN] == pytest.approx(np.sin(2 * np.pi * 3.0 / 20.0))  # the planar F is the North one
    # Defaults hold 0, so the planar world's 3D reference is its planar one.
    planar = config.load("paper")
    assert planar.reference3d.F_e == Hold(0.0) and planar.reference3d.yaw == Hold(0.0)
    default = config.load("paper", overrides={"reference.yaw": {"kind": "hold", "value": 0.0}})
    assert default.reference3d.yaw == Hold(0.0)
    for key in ("F_e", "yaw"):
        with pytest.raises(ConfigError, match=rf"^reference\.{key}: .*world\.model = \"3d\""):
            config.load("paper", overrides={f"reference.{key}": {"kind": "hold", "value": 0.1}})


def test_the_3d_initial_state_is_on_the_reference():
    scn = scenario3d(F_e={"kind": "sinusoid", "amplitude": 0.5, "period": 14.0, "phase": 0.4},
                     yaw={"kind": "sinusoid", "offset": 0.2, "amplitude": 0.3, "period": 9.0})
    s3 = scn.initial_state3d()
    north, east, yaw, yawd = frames.channels_from_state3d(s3)
    r = scn.reference3d.sample(0.0)
    np.testing.assert_allclose(flatness.flag(north, scn.plant), r[REF3_FN:REF3_FN + 6], atol=1e-12)
    np.testing.assert_allclose(flatness.flag(east, scn.plant), r[REF3_FE:REF3_FE + 6], atol=1e-12)
    np.testing.assert_allclose([north[2], north[3], yaw, yawd], [*r[REF3_Z:REF3_Z + 2], *r[REF3_YAW:]], atol=1e-12)
    # In a planar world it is the planar initial state in the North-Down plane.
    planar = config.load("paper")
    np.testing.assert_allclose(planar.initial_state3d(), frames.state3d_from_planar(planar.initial_state()),
                               atol=1e-15)
