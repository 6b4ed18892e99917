"""The 3D swing estimator: its equations against the 3D plant (and, in the plane, the planar estimator's), and
the filter against the 3D plant's truth in a closed loop that swings the payload in both axes."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.estimation import swing3d as s3
from companion.estimation.swing import SwingEstimator
from slungload import frames, plant3d
from slungload.io.schema import Estimator
from slungload.params import TABLE_I, PhysicalParams3D

P3 = PhysicalParams3D.from_planar(TABLE_I)
PA = TABLE_I.as_array()
P3A = P3.as_array()
# The filter's noises as the flights below make them: a 0.02 m/s^2 accelerometer, a body force that changes
# slowly, 2 mrad sensor angles, 2 mm payload positions.
NOISES = dict(accel_noise=0.02, process_noise=0.01, bias_noise=0.01, mass_noise=1e-3, mass_sigma=0.05,
              accel_bias_noise=1e-3, accel_bias_sigma=0.1, velocity_noise=0.05, sensor_noise=0.002,
              sensor_rate_noise=0.02, position_noise=0.002, thrust_noise=0.05)
BIAS = (0.05, -0.04, 0.08)  # the accelerometer's bias, FRD [m/s^2]


def random_hanging_state(rng):
    s = np.zeros(plant3d.N_STATE)
    s[0:6] = rng.uniform(-3.0, 3.0, 6)
    s[6:10] = rng.normal(size=4)
    c = np.array([*rng.uniform(-0.6, 0.6, 2), 1.0])
    s[13:16] = c
    s[16:19] = rng.uniform(-2.0, 2.0, 3)
    plant3d.renormalize(s)
    return s


def state_of(s, f_ext=(0.0, 0.0), m_c=P3.m_c, f_L=(0.0, 0.0)):
    """The filter's state of a plant state (no accelerometer bias), forces on the body and payload."""
    x = np.zeros(s3.N_X)
    x[s3.X_LN], x[s3.X_LE] = f_L[0] / m_c, f_L[1] / m_c
    x[s3.X_CN], x[s3.X_CE], x[s3.X_CDN], x[s3.X_CDE] = s[13], s[14], s[16], s[17]
    x[s3.X_MC], x[s3.X_BN], x[s3.X_BE] = m_c, f_ext[0] / P3.M, f_ext[1] / P3.M
    x[s3.X_VN:s3.X_VD + 1] = s[3:6]
    return x


def test_the_equations_are_the_3d_plants():
    rng = np.random.default_rng(2)
    d, f, h = np.zeros(plant3d.N_STATE), np.zeros(3), np.zeros(3)
    for _ in range(300):
        s = random_hanging_state(rng)
        fn, fe, ln, le = rng.uniform(-1.0, 1.0, 4)
        f_L = (ln, le) if rng.uniform() < 0.5 else (0.0, 0.0)
        u = plant3d.inputs(rng.uniform(3.0, 15.0), rng.uniform(-0.2, 0.2, 3), (fn, fe, 0.0), (*f_L, 0.0))
        plant3d.derivatives(s, u, P3A, d)
        plant3d.specific_force(s, u, P3A, f)
        R = frames.dcm_from_quaternion(s[6:10])
        # The pendulum under the measured specific force, whatever pushes the vehicle, less the force on the
        # payload over m_c.
        acc = s3.cable_acceleration(s[13], s[14], s[16], s[17], *(R @ f - np.array([*f_L, 0.0]) / P3.m_c), P3.l)
        assert acc == pytest.approx(d[16:18], abs=1e-11)
        # What the accelerometer reads: across the thrust axis with the measured f_z in the tension, and all three
        # from the thrust.
        x = state_of(s, (fn, fe), f_L=f_L)
        s3.imu_measurement(x, R, f[2], math.nan, P3.M, P3.l, h)
        assert h == pytest.approx(f, abs=1e-11)
        s3.imu_measurement(x, R, math.nan, u[plant3d.U_THRUST], P3.M, P3.l, h)
        assert h == pytest.approx(f, abs=1e-11)
        # The accelerometer's bias adds to the reading.
        x[s3.X_AX:s3.X_AZ + 1] = BIAS
        s3.imu_measurement(x, R, f[2] + BIAS[2], math.nan, P3.M, P3.l, h)
        assert h[:2] == pytest.approx(f[:2] + BIAS[:2], abs=1e-11)


def test_restricted_to_the_plane_the_equations_are_the_planar_estimators():
    rng = np.random.default_rng(3)
    planar = SwingEstimator(PA, 0.02, 0.1, 0.05)
    h = np.zeros(3)
    for _ in range(200):
        theta, alpha, alphad = rng.uniform(-0.4, 0.4, 3)
        f_b1, f_b3, b = rng.uniform(-2.0, 2.0), rng.uniform(5.0, 15.0), rng.uniform(-0.5, 0.5)
        s = frames.state3d_from_planar([0.0, 0.0, 2.0, 0.0, theta, 0.0, alpha, alphad])
        R = frames.dcm_from_quaternion(s[6:10])
        f_frd = np.array([f_b1, 0.0, -f_b3])  # the planar thrust axis is up, FRD z down
        # c_n = -sin(alpha): c_n'' = -cos(alpha) alphadd + sin(alpha) alphad^2
        acc_n, acc_e = s3.cable_acceleration(s[13], s[14], s[16], s[17], *(R @ f_frd), P3.l)
        alphadd = planar.acceleration(alpha, theta, f_b1, f_b3)
        assert acc_n == pytest.approx(-math.cos(alpha) * alphadd + math.sin(alpha) * alphad ** 2, abs=1e-12)
        assert acc_e == 0.0
        # The cross-axis reading; the planar b is the body force along b1 over M, here North over M.
        x = state_of(s, (P3.M * b / math.cos(theta), 0.0))
        s3.imu_measurement(x, R, -f_b3, math.nan, P3.M, P3.l, h)
        assert h[0] == pytest.approx(planar.measurement(np.array([alpha, alphad, b]), theta, f_b3), abs=1e-12)
        assert h[1] == pytest.approx(0.0, abs=1e-15)


def attitude(theta_n, theta_e, yaw):
    """The attitude (w, x, y, z) tilting the thrust by (theta_n, theta_e) (SPEC3D's tilts) at heading yaw, and
    -t_d (cos of the tilt)."""
    t = np.array([math.tan(theta_n), math.tan(theta_e), -1.0])
    t /= np.linalg.norm(t)
    yb = np.cross(-t, (math.cos(yaw), math.sin(yaw), 0.0))
    yb /= np.linalg.norm(yb)
    R = np.column_stack([np.cross(yb, -t), yb, -t])
    return Rotation.from_matrix(R).as_quat(scalar_first=True), -t[2]


def fly(T=12.0, force=(0.0, 0.0), force_walk=0.0, step_at=math.inf, thrust=True, m_c=P3.m_c, sensor=False,
        positions=False, wind=(0.0, 0.0, 0.0), cd_L=0.0, seed=0, **noises):
    """A 3D closed loop with an ideal attitude (set before every plant step): tilts that swing the payload in both
    axes over a slow position hold, a turning heading, altitude held by the thrust. The estimator gets a 250 Hz IMU
    (0.02 m/s^2 of noise and `BIAS`, 1 mrad of attitude noise), the velocity at 50 Hz (20 ms late, 0.02 m/s), the
    commanded thrust if `thrust`, the payload sensor at 250 Hz (20 ms late, 2 mrad) if `sensor`, the payload's
    relative position at 10 Hz (50 ms late, stamped on arrival, 2 mm) if `positions`.

    Returns the estimator and rows of (t, truth alpha_n, alpha_e, estimate alpha_n, alpha_e, sigmas, m_c,
    force_n, force_e [N], true force_n, force_e (`force` from `step_at`, plus a random walk), truth alpha_pn,
    alpha_pe, estimates, truth and estimated rates of alpha_n, alpha_e).
    """
    rng = np.random.default_rng(seed)
    mp = PA.copy()
    mp[1] = m_c  # the payload mass the companion believes at the start
    est = s3.Swing3DEstimator(mp, **{**NOISES, **noises}, position_delay_s=0.05)
    world = PhysicalParams3D.from_planar(TABLE_I, cd_L=cd_L)
    plant = plant3d.Plant3D(world, 1000.0, plant3d.hanging_at_rest(p_d=-2.0))
    f, walk, late, rows = np.zeros(3), np.zeros(2), [], []
    for k in range(int(T * 1000)):
        t, s = k * 1e-3, plant.state
        th_n = 0.06 * math.sin(math.pi * t) + 0.03 * math.sin(0.7 * math.pi * t) - 0.1 * s[3] - 0.05 * s[0]
        th_e = 0.05 * math.sin(1.4 * math.pi * t + 1.0) - 0.1 * s[4] - 0.05 * s[1]
        q, cos_tilt = attitude(th_n, th_e, 0.3 * math.sin(0.3 * t))
        s[6:10], s[10:13] = q, 0.0
        u1 = P3.hover_thrust * (1.0 + 0.5 * (s[2] + 2.0) + 0.3 * s[5]) / cos_tilt
        walk += rng.normal(0.0, force_walk * math.sqrt(1e-3), 2)
        on = t >= step_at
        fb = (on * force[0] + walk[0], on * force[1] + walk[1])
        u = plant3d.inputs(u1, f_ext=(*fb, 0.0), wind=wind)
        if k % 4 == 0:
            plant3d.specific_force(s, u, plant._p, f)
            qm = (Rotation.from_quat(q, scalar_first=True)
                  * Rotation.from_rotvec(rng.normal(0.0, 1e-3, 3))).as_quat(scalar_first=True)
            o = est.update(t, qm, f + BIAS + rng.normal(0.0, 0.02, 3), u1 if thrust else math.nan)
            c_n, c_e, c_d = s[13:16]
            rows.append((t, math.asin(c_n), math.asin(c_e), o[s3.E_ALPHA_N], o[s3.E_ALPHA_E], o[s3.E_SIG_ALPHA_N],
                         o[s3.E_SIG_ALPHA_E], o[s3.E_MC], o[s3.E_FORCE_N], o[s3.E_FORCE_E], *fb,
                         math.atan2(-c_n, c_d), math.atan2(-c_e, c_d), o[s3.E_ALPHA_PN], o[s3.E_ALPHA_PE],
                         s[16] / math.sqrt(1 - c_n ** 2), s[17] / math.sqrt(1 - c_e ** 2), o[s3.E_ALPHAD_N],
                         o[s3.E_ALPHAD_E]))
            if sensor:
                late.append((t + 0.02, est.fuse_angles, t, math.asin(c_n) + rng.normal(0.0, 0.002),
                             math.asin(c_e) + rng.normal(0.0, 0.002)))
        if k % 20 == 0:
            late.append((t + 0.02, est.fuse_velocity, t, s[3:6] + rng.normal(0.0, 0.02, 3)))
        if positions and k % 100 == 0:
            late.append((t + 0.05, est.fuse_payload_position, t + 0.05, P3.l * s[13:16] + rng.normal(0.0, 0.002, 3)))
        late.sort(key=lambda m: m[0])
        while late and late[0][0] <= t:
            _, fuse, *args = late.pop(0)
            assert fuse(*args)
        plant.step(u, 1)
    return est, np.array(rows)


def rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


def errors(rows, after=3.0):
    m = rows[:, 0] > after
    return rows[m, 3] - rows[m, 1], rows[m, 4] - rows[m, 2], rows[m]


@pytest.mark.parametrize("force", [0.0, 0.2])
def test_both_angles_are_tracked_and_a_steady_body_force_does_not_bias_them(force):
    est, rows = fly(force=(force, force), step_at=0.0)
    e_n, e_e, r = errors(rows)
    assert max(abs(r[:, 1]).max(), abs(r[:, 2]).max()) > 0.08  # the payload swings in both axes
    assert rms(e_n) < 2e-3 and rms(e_e) < 2e-3  # issue 11's target is 5e-3 rad
    assert abs(np.mean(e_n)) < 5e-4 and abs(np.mean(e_e)) < 5e-4  # the force is not read as cable pull
    assert r[-1, 8] == pytest.approx(force, abs=0.02) and r[-1, 9] == pytest.approx(force, abs=0.02)
    # The controller's per-axis paper angles and the rates.
    assert rms(r[:, 14] - r[:, 12]) < 2e-3 and rms(r[:, 15] - r[:, 13]) < 2e-3
    assert rms(r[:, 18] - r[:, 16]) < 0.02 and rms(r[:, 19] - r[:, 17]) < 0.02
    # The accelerometer's bias, found from the velocity.
    assert est.out[s3.E_BIAS_X:s3.E_BIAS_Z + 1] == pytest.approx(BIAS, abs=5e-3)


def test_a_step_of_the_body_force_is_taken_by_the_force_not_read_as_swing():
    # A 0.2 N gust on both axes at t = 6 s reads across the thrust axis as 0.1 rad of cable pull.
    _, rows = fly(force=(0.2, 0.2), step_at=6.0)
    e_n, e_e, r = errors(rows)
    after = (r[:, 0] >= 6.0) & (r[:, 0] < 7.0)
    assert abs(e_n[after]).max() < 5e-3 and abs(e_e[after]).max() < 5e-3
    assert rms(e_n) < 2e-3 and rms(e_e) < 2e-3
    assert r[after, 8][-1] == pytest.approx(0.2, abs=0.02)
    # Without the gate the random walk takes a second to follow, the step read as swing meanwhile.
    _, rows = fly(force=(0.2, 0.2), step_at=6.0, force_gate=0.0)
    e_n, _, r = errors(rows)
    assert abs(e_n[(r[:, 0] >= 6.0) & (r[:, 0] < 7.0)]).max() > 0.02


def test_the_one_sigma_covers_about_68_percent_of_the_error():
    # The body force a random walk as the filter assumes (bias_noise 0.01 m/s^2/sqrt(s) over M).
    _, rows = fly(T=20.0, force=(0.2, -0.1), step_at=0.0, force_walk=0.01 * P3.M, seed=1)
    e_n, e_e, r = errors(rows, after=5.0)
    for e, sigma in ((e_n, r[:, 5]), (e_e, r[:, 6])):
        assert 0.5 < np.mean(np.abs(e) < sigma) < 0.85
        assert np.mean(np.abs(e) < 3 * sigma) > 0.97


def test_the_mass_converges_with_the_thrust_known():
    _, rows = fly(m_c=0.15)  # 25 % off at the start
    late = rows[rows[:, 0] > 1.0, 7]
    assert np.all(np.abs(late - P3.m_c) < 0.02 * P3.m_c)  # within 2 % after 1 s (issue 11 asks for 10 %)


def time_within(rows, tol):
    """The time after which the mass estimate stays within tol (relative) of the truth."""
    off = np.nonzero(np.abs(rows[:, 7] - P3.m_c) > tol * P3.m_c)[0]
    return rows[off[-1] + 1, 0] if len(off) and off[-1] + 1 < len(rows) else (math.inf if len(off) else 0.0)


def test_without_the_thrust_the_mass_is_learned_from_the_swing_and_faster_with_positions():
    _, alone = fly(m_c=0.15, thrust=False)
    _, with_positions = fly(m_c=0.15, thrust=False, positions=True)
    # Alone: weakly, through how the cable's pull answers the swing (6 s here); with the positions: at once.
    t_alone, t_positions = time_within(alone, 0.1), time_within(with_positions, 0.1)
    assert t_positions < 1.0 < t_alone < 10.0
    # The 10 Hz positions, 50 ms late, keep the angles as good.
    e_n, e_e, _ = errors(with_positions, after=6.0)
    assert rms(e_n) < 2e-3 and rms(e_e) < 2e-3


def test_the_payload_sensor_brings_the_error_below_its_noise():
    # Without the thrust and a wrong mass, the IMU alone errs most at the start; the 2 mrad sensor fixes both.
    _, imu = fly(m_c=0.15, thrust=False)
    est, fused = fly(m_c=0.15, thrust=False, sensor=True)
    e_n, e_e, r = errors(fused, after=1.0)
    assert rms(e_n) < 1e-3 and rms(e_e) < 1e-3  # the sensor's 1-sigma is 2e-3
    assert rms(e_n) < 0.5 * rms(errors(imu, after=1.0)[0])
    assert time_within(fused, 0.1) < 0.5
    assert np.mean(r[:, 5]) < 1e-3  # it knows


def test_a_payload_in_the_wind_is_seen_only_by_the_sensor_or_the_positions():
    # 2 m/s North, 1 m/s East on a payload with 0.02 kg/m of drag: it trails by the drag angle D / (m_c g).
    wind, cd_L = (2.0, 1.0, 0.0), 0.02
    drag_angle = cd_L * math.hypot(2.0, 1.0) * np.array([2.0, 1.0]) / (P3.m_c * P3.g)  # 46, 23 mrad
    # The IMU alone reads it as a force on the body with the payload below the vehicle: off by the drag angle.
    _, rows = fly(wind=wind, cd_L=cd_L)
    e_n, e_e, _ = errors(rows, after=4.0)
    assert np.mean(e_n) == pytest.approx(-drag_angle[0], rel=0.2)
    assert np.mean(e_e) == pytest.approx(-drag_angle[1], rel=0.2)
    # The sensor, with a state for the force on the payload, finds the drag and the angles.
    est, rows = fly(wind=wind, cd_L=cd_L, sensor=True, payload_force_noise=0.02)
    e_n, e_e, _ = errors(rows, after=4.0)
    assert rms(e_n) < 1.5e-3 and rms(e_e) < 1.5e-3
    assert est.out[s3.E_PFORCE_N] > 0.07 and est.out[s3.E_PFORCE_E] > 0.03  # downwind
    # So do the 10 Hz positions, less sharply.
    _, rows = fly(wind=wind, cd_L=cd_L, positions=True, payload_force_noise=0.02)
    e_n, e_e, _ = errors(rows, after=4.0)
    assert rms(e_n) < 4e-3 and rms(e_e) < 4e-3


def test_a_measurement_older_than_the_history_is_dropped():
    est = s3.Swing3DEstimator(PA, **NOISES, history_s=0.1, max_rate_hz=250.0)
    assert not est.fuse_velocity(0.0, (0.0, 0.0, 0.0)) and est.dropped == 1  # nothing to fuse it with yet
    for k in range(100):
        est.update(k * 0.004, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -P3.g), P3.hover_thrust)
    assert not est.fuse_angles(0.2, 0.0, 0.0) and est.dropped == 2  # 0.196 s before the newest step
    assert est.fuse_angles(0.35, 0.0, 0.0) and est.dropped == 2
    out = est.out
    assert est.update(0.4, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -P3.g), P3.hover_thrust) is out  # no new array


def test_the_delays_must_fit_in_the_history():
    with pytest.raises(ValueError, match="history_s"):
        Estimator(position_delay_s=0.5, history_s=0.5)
    assert Estimator(position_delay_s=0.05).position_delay_s == 0.05


def test_the_config_builds_the_estimator_and_its_switches_hold():
    est = s3.Swing3DEstimator.from_config(PA, Estimator(use_thrust=False, fuse_sensor=False, position_delay_s=0.05))
    assert est.position_delay_s == 0.05 and est._par[s3.Q_SF] == 0.02
    est.update(0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -P3.g), P3.hover_thrust)
    assert math.isnan(est._U[0, s3.U_THRUST])
    assert not est.fuse_angles(0.0, 0.0, 0.0) and est.dropped == 0
    assert est.fuse_payload_position(0.05, (0.0, 0.0, P3.l))
