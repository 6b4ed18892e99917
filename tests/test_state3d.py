"""The companion's 3D state from MAVLink: every source to its place in the 19-vector, carried to one time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slungload.io.dialect import mavlink
from slungload import frames
from slungload.plant3d import N_STATE, S_C, S_CD, S_Q
from companion.mavlink.state import StateAssembler

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
RNG = np.random.default_rng(7)


def roundtrip(msg):
    return mavlink.MAVLink(None).parse_buffer(msg.pack(MAV))[0]


def random_state():
    s = np.zeros(N_STATE)
    s[0:6] = RNG.normal(0.0, 1.0, 6)
    q = RNG.normal(0.0, 1.0, 4) * np.array([1.0, 0.1, 0.1, 1.0])
    s[S_Q:S_Q + 4] = q / np.linalg.norm(q)
    s[10:13] = RNG.normal(0.0, 0.3, 3)
    an, ae = RNG.uniform(-0.3, 0.3, 2)
    rn, re = RNG.normal(0.0, 0.5, 2)
    c, cd = frames.cable_from_angles(an, ae, rn, re)
    s[S_C:S_C + 3], s[S_CD:S_CD + 3] = c, cd
    return s, (an, ae, rn, re)


def messages(s, angles, t_ms):
    q = s[S_Q:S_Q + 4]
    an, ae, rn, re = angles
    return [MAV.local_position_ned_encode(t_ms, *s[0:6]),
            MAV.attitude_quaternion_encode(t_ms, *q, *s[10:13]),
            MAV.debug_vect_encode(b"PAYLOAD_R", t_ms * 1000, rn, re, math.nan),
            MAV.debug_vect_encode(b"PAYLOAD", t_ms * 1000, an, ae, 9.81)]


def test_cable_from_angles_is_a_unit_vector_and_its_rate_is_tangent():
    for _ in range(50):
        an, ae = RNG.uniform(-0.6, 0.6, 2)
        rn, re = RNG.normal(0.0, 1.0, 2)
        c, cd = frames.cable_from_angles(an, ae, rn, re)
        assert np.linalg.norm(c) == pytest.approx(1.0, abs=1e-12)
        assert np.dot(c, cd) == pytest.approx(0.0, abs=1e-12)
        assert (math.asin(c[0]), math.asin(c[1])) == pytest.approx((an, ae), abs=1e-12)
        # The rate is the derivative of the vector along the angles' rates (central difference).
        h = 1e-6
        cp, _ = frames.cable_from_angles(an + rn * h, ae + re * h, rn, re)
        cm, _ = frames.cable_from_angles(an - rn * h, ae - re * h, rn, re)
        np.testing.assert_allclose(cd, (np.array(cp) - np.array(cm)) / (2 * h), atol=1e-7)


def test_quaternion_from_euler_matches_the_rotation_matrix():
    for _ in range(20):
        r, p, y = RNG.uniform(-1.0, 1.0, 3)
        R = frames.dcm_from_quaternion(frames.quaternion_from_euler(r, p, y))
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-12)


def test_quaternion_advanced_integrates_constant_body_rates():
    q0 = frames.quaternion_from_euler(0.1, -0.2, 0.3)
    w = (0.4, -0.3, 0.8)
    # Many small steps of the kinematics q' = q (x) (0, w) / 2 against one exact step.
    q = np.array(q0)
    n = 20000
    for _ in range(n):
        q = q + 0.5 * frames.quaternion_multiply(q, (0.0, *w)) * (0.5 / n)
        q /= np.linalg.norm(q)
    np.testing.assert_allclose(frames.quaternion_advanced(q0, w, 0.5), q, atol=1e-8)


def test_assembler3d_fuses_the_19_vector_at_the_newest_sample_time():
    s, angles = random_state()
    a = StateAssembler(lockstep=True, world3d=True)
    for m in messages(s, angles, 2000):
        a.on_message(roundtrip(m), 1.0)
    assert a.complete()
    a.on_message(roundtrip(MAV.system_time_encode(0, 2004)), 1.1)
    t, _, state, ages = a.take()
    assert t == pytest.approx(2.004) and ages == pytest.approx((2.0, 0.004, 0.004, 0.004))
    np.testing.assert_allclose(state, s, atol=2e-6)  # float32 on the wire
    assert a.vertical() == pytest.approx((s[2], s[5]), abs=1e-6)  # down and its rate, not the North velocity

    # A newer position alone: the attitude and the payload are carried to its time along their rates.
    s2 = s.copy()
    s2[0:3] += s[3:6] * 0.01
    a.on_message(roundtrip(MAV.local_position_ned_encode(2010, *s2[0:6])), 1.2)
    a.on_message(roundtrip(MAV.system_time_encode(0, 2012)), 1.3)
    _, _, state, ages = a.take()
    assert ages == pytest.approx((2.010, 0.002, 0.012, 0.012))
    np.testing.assert_allclose(state[S_Q:S_Q + 4], frames.quaternion_advanced(s[S_Q:S_Q + 4], s[10:13], 0.01),
                               atol=2e-6)
    an, ae, rn, re = angles
    c, cd = frames.cable_from_angles(an + 0.01 * rn, ae + 0.01 * re, rn, re)
    np.testing.assert_allclose(state[S_C:S_C + 3], c, atol=2e-6)
    np.testing.assert_allclose(state[S_CD:S_CD + 3], cd, atol=2e-6)


def test_assembler3d_wants_the_rates_of_the_same_sample_and_refuses_bad_ones():
    s, angles = random_state()
    a = StateAssembler(world3d=True)
    pos, att, rates, pay = (roundtrip(m) for m in messages(s, angles, 1000))
    a.on_message(pos, 1.0)
    a.on_message(att, 1.0)
    a.on_message(pay, 1.0)  # no PAYLOAD_R of that time yet
    assert "payload" not in a.samples
    a.on_message(rates, 1.0)
    a.on_message(pay, 1.0)
    assert a.complete()
    a.on_message(roundtrip(MAV.debug_vect_encode(b"PAYLOAD_R", 1_002_000, math.nan, 0.0, 0.0)), 1.0)
    assert a.rejected["nonfinite"] == 1
    a.on_message(roundtrip(MAV.attitude_quaternion_encode(1002, 0, 0, 0, 0, 0, 0, 0)), 1.0)
    assert a.rejected["quaternion"] == 1
    # ATTITUDE (Euler angles) serves as well.
    r, p, y = 0.1, -0.05, 1.2
    a.on_message(roundtrip(MAV.attitude_encode(1003, r, p, y, 0.0, 0.0, 0.0)), 1.0)
    np.testing.assert_allclose(a.samples["attitude"].values[:4], frames.quaternion_from_euler(r, p, y), atol=1e-6)
