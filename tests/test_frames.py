"""The frame conversion, checked by hand-worked cases (a sign error here crashes real vehicles)."""

import math

import numpy as np
import pytest

from slungload import frames
from slungload.contract import Normalization


def test_position_and_velocity_are_ned():
    # 2 m forward, 3 m up, climbing at 0.5 m/s, moving forward at 1 m/s.
    m = frames.mavlink_from_state([2.0, 1.0, 3.0, 0.5, 0, 0, 0, 0])
    assert (m["x"], m["vx"], m["z"], m["vz"]) == (2.0, 1.0, -3.0, -0.5)  # NED: up is negative z


def test_nose_down_is_positive_theta_and_negative_pitch():
    # theta > 0 tilts the thrust toward +x: the nose goes down, MAVLink pitch is negative.
    theta = 0.1
    assert frames.pitch_from_theta(theta) == -0.1
    # The thrust (body -z) of a nose-down body points forward: its north component is positive.
    pitch = frames.pitch_from_theta(theta)
    thrust_body_up = (0.0, -1.0)  # (forward, down) components of the thrust direction in FRD
    # FRD -> NED for pitch p: north = c fwd + s down, down = -s fwd + c down
    c, s = math.cos(pitch), math.sin(pitch)
    north = c * thrust_body_up[0] + s * thrust_body_up[1]
    assert north == pytest.approx(math.sin(theta))  # the paper's thrust direction (sin theta, cos theta)


def test_rates_and_moment_flip_with_pitch():
    assert frames.body_rate_from_thetad(0.3) == -0.3
    assert frames.thetad_from_body_rate(-0.3) == 0.3
    assert frames.body_moment_from_tau(0.02) == -0.02  # nose-down torque is a negative FRD pitch moment
    assert frames.tau_from_body_moment(-0.02) == 0.02


def test_payload_angle_sign():
    # alpha > 0: the payload trails toward -x (south), so the cable turned from +Down toward -North: negative.
    m = frames.mavlink_from_state([0, 0, 2, 0, 0, 0, 0.05, -0.2])
    assert m["payload_angle"] == -0.05 and m["payload_rate"] == 0.2
    assert frames.payload_angle_from_alpha(0.05) == m["payload_angle"]  # what the swing estimator reports
    assert frames.alpha_north(0.05) == pytest.approx(-0.05)  # the log's alpha_n_est: the payload south, negative
    # Payload position from the MAVLink angle: north offset l sin(angle) (rotation about +East).
    l, angle = 0.3, m["payload_angle"]
    assert l * math.sin(angle) == pytest.approx(-l * math.sin(0.05))  # = x_p - x = -l sin(alpha)


def test_round_trip():
    s = np.array([1.0, -0.5, 2.5, 0.1, 0.07, -0.3, -0.02, 0.4])
    m = frames.mavlink_from_state(s)
    back = frames.state_from_mavlink(m["x"], m["vx"], m["z"], m["vz"], m["pitch"], m["pitch_rate"],
                                     m["payload_angle"], m["payload_rate"])
    np.testing.assert_array_equal(back, s)


def test_quaternion_of_a_pitch():
    q = frames.quaternion_from_pitch(0.2)
    assert q == pytest.approx((math.cos(0.1), 0.0, math.sin(0.1), 0.0))
    assert frames.pitch_from_quaternion(q) == pytest.approx(0.2)
    # Nose up 90 degrees: body x points up (NED -down): rotating (1, 0, 0) by q gives (0, 0, -1).
    w, x, y, z = frames.quaternion_from_pitch(math.pi / 2)
    R31 = 2 * (x * z - w * y)
    assert R31 == pytest.approx(-1.0)  # down component of body x-axis: up
    assert frames.pitch_from_quaternion((2 * w, 2 * x, 2 * y, 2 * z)) == pytest.approx(math.pi / 2)  # unnormalized
    with pytest.raises(ValueError):
        frames.pitch_from_quaternion((0, 0, 0, 0))


def test_accelerometer_reads_minus_g_at_rest_and_tilts_with_the_body():
    assert frames.specific_force_frd(0.0, 0.0, 0.0, 9.8) == pytest.approx((0.0, 0.0, -9.8))
    # Hovering, tilted nose-down by theta and accelerating forward at g tan(theta): the specific force is the
    # thrust direction only, body -z: (0, 0, -g / cos theta).
    th = 0.2
    f = frames.specific_force_frd(9.8 * math.tan(th), 0.0, th, 9.8)
    assert f == pytest.approx((0.0, 0.0, -9.8 / math.cos(th)), abs=1e-12)
    # Level, accelerating forward: the forward axis reads +a.
    assert frames.specific_force_frd(1.5, 0.0, 0.0, 9.8)[0] == pytest.approx(1.5)


def test_normalization():
    n = Normalization.from_hover(hover_thrust=6.86, hover_throttle=0.343, tau_max=1.0)
    assert n.u1_max == pytest.approx(20.0)
    assert n.throttle(6.86) == pytest.approx(0.343)
    assert n.throttle(-1.0) == 0.0 and n.throttle(100.0) == 1.0
    assert n.thrust(0.5) == pytest.approx(10.0)
    # A nose-down paper torque is a negative FRD pitch control.
    assert n.pitch_control(0.25) == pytest.approx(-0.25)
    assert n.torque(-0.25) == pytest.approx(0.25)
    assert n.pitch_control(5.0) == -1.0
    with pytest.raises(ValueError):
        Normalization.from_hover(6.86, 1.2, 1.0)


# ------------------------------------------------------------------------------ quaternions and the 3D state

def test_quaternion_rotation_matrix_by_hand():
    # Roll right 90 degrees (about +Forward): the body's right wing (+y) points Down.
    q = frames.quaternion_from_axis_angle((1, 0, 0), math.pi / 2)
    np.testing.assert_allclose(frames.dcm_from_quaternion(q) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    # Yaw 90 degrees (about +Down): the nose points East.
    q = frames.quaternion_from_axis_angle((0, 0, 1), math.pi / 2)
    np.testing.assert_allclose(frames.dcm_from_quaternion(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # The pitch quaternion of the MAVLink messages is the body-to-NED one: nose up by 90 degrees, body x is Up.
    np.testing.assert_allclose(frames.dcm_from_quaternion(frames.quaternion_from_pitch(math.pi / 2)) @ [1, 0, 0],
                               [0, 0, -1], atol=1e-15)
    # The product composes rotations: yaw then (in the body) pitch = R(yaw) R(pitch).
    a, b = frames.quaternion_from_axis_angle((0, 0, 1), 0.7), frames.quaternion_from_axis_angle((0, 1, 0), -0.3)
    np.testing.assert_allclose(frames.dcm_from_quaternion(frames.quaternion_multiply(a, b)),
                               frames.dcm_from_quaternion(a) @ frames.dcm_from_quaternion(b), atol=1e-15)
    with pytest.raises(ValueError):
        frames.dcm_from_quaternion((0, 0, 0, 0))


def test_planar_state_in_3d_by_hand():
    # Nose down by theta = 0.2 (thrust toward North), payload trailing south by alpha = 0.1.
    s3 = frames.state3d_from_planar([2.0, 1.0, 3.0, 0.5, 0.2, -0.3, 0.1, 0.4])
    np.testing.assert_array_equal(s3[0:6], [2.0, 0.0, -3.0, 1.0, 0.0, -0.5])  # NED: up is negative Down
    thrust = frames.dcm_from_quaternion(s3[6:10]) @ [0, 0, -1]
    np.testing.assert_allclose(thrust, [math.sin(0.2), 0.0, -math.cos(0.2)], atol=1e-15)  # paper (sin, cos) up
    assert s3[11] == 0.3  # FRD pitch rate = -thetad
    np.testing.assert_allclose(s3[13:16], [-math.sin(0.1), 0.0, math.cos(0.1)])  # payload south and below
    np.testing.assert_allclose(s3[16:19], [-math.cos(0.1) * 0.4, 0.0, -math.sin(0.1) * 0.4])
    assert frames.inputs3d_from_planar(7.0, 0.02, 0.5, -0.1, 0.01) == (7.0, (0.0, -0.03, 0.0), (0.5, 0.0, 0.1))


def test_planar_and_3d_states_round_trip_and_the_plane_is_enforced():
    rng = np.random.default_rng(0)
    for _ in range(100):
        s = rng.uniform(-3.0, 3.0, 8)
        np.testing.assert_allclose(frames.planar_from_state3d(frames.state3d_from_planar(s)), s, atol=1e-14)
    s3 = frames.state3d_from_planar([0, 0, 1, 0, 0.1, 0, 0.2, 0])
    s3[14] = 1e-6  # the payload a micrometre east
    with pytest.raises(ValueError, match="North-Down plane"):
        frames.planar_from_state3d(s3)


def test_the_rate_maps_are_the_tangent_of_the_state_map():
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(20):
        s, ds = rng.uniform(-2.0, 2.0, 8), rng.uniform(-2.0, 2.0, 8)
        numeric = (frames.state3d_from_planar(s + h * ds) - frames.state3d_from_planar(s - h * ds)) / (2 * h)
        np.testing.assert_allclose(frames.rate3d_from_planar(s, ds), numeric, atol=1e-8)
        back = frames.planar_rate_from_3d(frames.state3d_from_planar(s), frames.rate3d_from_planar(s, ds))
        np.testing.assert_allclose(back, ds, atol=1e-12)


# ------------------------------------------------------------------------------ 3D: tilts, attitude, channels

def random_state3d(rng) -> np.ndarray:
    """A 3D state with the thrust up (tilts within 0.8 rad), the payload below, every entry exercised."""
    s3 = np.zeros(19)
    s3[0:6] = rng.uniform(-3.0, 3.0, 6)
    s3[6:10] = frames.attitude_from_tilt(*rng.uniform(-0.8, 0.8, 2), rng.uniform(-3.0, 3.0))
    s3[10:13] = rng.uniform(-2.0, 2.0, 3)
    c = np.array([*rng.uniform(-0.7, 0.7, 2), 1.0])
    s3[13:16] = c / np.linalg.norm(c)
    cd = rng.uniform(-2.0, 2.0, 3)
    s3[16:19] = cd - s3[13:16] * (s3[13:16] @ cd)
    return s3


def body_rates_of(q, dq) -> np.ndarray:
    """FRD body rates of an attitude q moving at q': (0, w) = 2 conj(q) (x) q'."""
    return 2.0 * frames.quaternion_multiply(np.asarray(q) * [1, -1, -1, -1], dq)[1:]


def test_the_attitude_of_a_tilt_points_the_thrust_and_keeps_the_heading():
    rng = np.random.default_rng(2)
    for _ in range(200):
        th_n, th_e = rng.uniform(-1.2, 1.2, 2)
        yaw = rng.uniform(-math.pi, math.pi)
        q = frames.attitude_from_tilt(th_n, th_e, yaw)
        thrust = frames.dcm_from_quaternion(q) @ [0, 0, -1]
        want = np.array([math.tan(th_n), math.tan(th_e), -1.0])
        np.testing.assert_allclose(thrust, want / np.linalg.norm(want), atol=1e-14)
        roll, pitch, yaw_back = frames.euler_from_quaternion(*q)
        assert yaw_back == pytest.approx(yaw, abs=1e-13)
        # The heading is the body x axis' horizontal direction.
        x_axis = frames.dcm_from_quaternion(q)[:, 0]
        assert math.atan2(x_axis[1], x_axis[0]) == pytest.approx(yaw, abs=1e-13)
        np.testing.assert_allclose(frames.quaternion_from_euler(roll, pitch, yaw_back), q, atol=1e-14)
        np.testing.assert_allclose(frames.tilts_from_quaternion(*q, 0.0, 0.0, 0.0), [th_n, th_e, 0.0, 0.0],
                                   atol=1e-13)


def test_tilts_by_hand():
    # Roll right by 0.1 at yaw 0: the thrust leans East, theta_e = +roll.
    q = frames.quaternion_from_euler(0.1, 0.0, 0.0)
    assert frames.tilts_from_quaternion(*q, 0.0, 0.0, 0.0)[:2] == pytest.approx((0.0, 0.1), abs=1e-15)
    # Facing East (yaw pi/2), nose down by 0.1: the thrust leans East.
    q = frames.quaternion_from_euler(0.0, -0.1, math.pi / 2)
    assert frames.tilts_from_quaternion(*q, 0.0, 0.0, 0.0)[:2] == pytest.approx((0.0, 0.1), abs=1e-15)


def test_in_the_plane_the_attitude_is_the_pitch_and_the_rate_the_pitch_rate():
    rng = np.random.default_rng(3)
    for _ in range(100):
        th, thd = rng.uniform(-1.2, 1.2), rng.uniform(-3.0, 3.0)
        np.testing.assert_allclose(frames.attitude_from_tilt(th, 0.0, 0.0),
                                   frames.quaternion_from_pitch(frames.pitch_from_theta(th)), atol=2e-16)
        p, q, r = frames.body_rates_from_tilt(th, 0.0, 0.0, thd, 0.0, 0.0)
        assert (p, r) == (0.0, 0.0)
        assert q == pytest.approx(frames.body_rate_from_thetad(thd), rel=1e-15, abs=1e-15)


def test_the_body_rates_of_a_tilt_are_the_attitude_derivative():
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(100):
        x = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-3.0, 3.0)])
        dx = rng.uniform(-2.0, 2.0, 3)
        q = frames.attitude_from_tilt(*x)
        dq = (frames.attitude_from_tilt(*(x + h * dx)) - frames.attitude_from_tilt(*(x - h * dx))) / (2 * h)
        np.testing.assert_allclose(frames.body_rates_from_tilt(*x, *dx), body_rates_of(q, dq), atol=1e-7)


def test_the_channels_of_a_3d_state_round_trip():
    rng = np.random.default_rng(5)
    for _ in range(200):
        s3 = random_state3d(rng)
        north, east, yaw, yawd = frames.channels_from_state3d(s3)
        assert (north[2], north[3]) == (east[2], east[3]) == (-s3[2], -s3[5])
        np.testing.assert_allclose(frames.state3d_from_channels(north, east, yaw, yawd), s3, atol=1e-12)
        back = frames.channels_from_state3d(frames.state3d_from_channels(north, east, yaw, yawd))
        np.testing.assert_allclose(np.concatenate((back[0], back[1], back[2:])),
                                   np.concatenate((north, east, [yaw, yawd])), atol=1e-12)


def test_the_channels_rates_are_the_derivatives_of_their_angles():
    rng = np.random.default_rng(6)
    h = 1e-6
    for _ in range(100):
        s3 = random_state3d(rng)
        # The state's own motion: q' = q (x) (0, w) / 2, c' = cd (positions move with the velocities).
        ds3 = np.zeros(19)
        ds3[0:3] = s3[3:6]
        ds3[6:10] = 0.5 * frames.quaternion_multiply(s3[6:10], [0.0, *s3[10:13]])
        ds3[13:16] = s3[16:19]
        north, east, yaw, yawd = frames.channels_from_state3d(s3)
        plus, minus = frames.channels_from_state3d(s3 + h * ds3), frames.channels_from_state3d(s3 - h * ds3)
        for i in (0, 1):
            numeric = (plus[i] - minus[i]) / (2 * h)
            assert numeric[0] == pytest.approx((north, east)[i][1], abs=1e-7)  # position -> velocity
            np.testing.assert_allclose(numeric[[4, 6]], (north, east)[i][[5, 7]], atol=1e-7)  # tilt, cable angle
        assert (plus[2] - minus[2]) / (2 * h) == pytest.approx(yawd, abs=1e-7)


def test_in_the_plane_the_channels_are_the_planar_state():
    rng = np.random.default_rng(7)
    for _ in range(100):
        s = rng.uniform(-1.2, 1.2, 8)
        north, east, yaw, yawd = frames.channels_from_state3d(frames.state3d_from_planar(s))
        np.testing.assert_allclose(north, s, atol=1e-15, rtol=1e-15)
        np.testing.assert_array_equal(east[[0, 1, 4, 5, 6, 7]], 0.0)
        assert (yaw, yawd) == (0.0, 0.0)
        rest = np.array([0.0, 0.0, s[2], s[3], 0.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(frames.state3d_from_channels(s, rest, 0.0, 0.0), frames.state3d_from_planar(s),
                                   atol=1e-15, rtol=1e-15)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_takeoff_altitude_is_amsl_on_px4_and_above_home_on_ardupilot(autopilot):
    # The origin at 488 m AMSL; home 0.3 m above it (down -0.3), so at 488.3 m AMSL; a climb to 2 m above the origin.
    p7 = frames.takeoff_param7(autopilot, 2.0, 488.3, -0.3)
    assert p7 == pytest.approx(490.0 if autopilot == "px4" else 1.7)
    assert frames.takeoff_z_up(autopilot, p7, 488.0, -0.3) == pytest.approx(2.0)
