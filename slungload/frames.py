"""Paper frame <-> MAVLink NED/FRD: the one module where the two sign conventions meet.

Paper frame (all the math): x forward, z **up**, theta positive when it tilts
the thrust toward +x (nose **down**), alpha the cable angle from the downward
vertical, positive when the payload trails toward -x.

MAVLink: local NED (x North = the paper's x, y East, z Down) and body FRD
(x Forward, y Right, z Down); Euler pitch positive nose **up**; the pitch rate
and pitch moment are about body +y (Right).  The payload angle of the
`PAYLOAD` message is the rotation of the cable (vehicle to payload) from +Down
about +East, right-handed, so positive when the payload is toward +North
(docs/mavlink.md).  Hence, planar flight (roll = yaw = 0, y = 0)::

    x_N = x        vx_N = xd         z_D = -z       vz_D = -zd
    pitch = -theta           pitch rate q = -thetad        pitch moment = -tau
    payload angle = -alpha   payload rate = -alphad

A sign error here crashes real vehicles: tests/test_frames.py checks each
line by hand-worked cases.

The 3D world's state (`slungload.plant3d`, NED/FRD, attitude quaternion body
FRD to NED, unit cable vector c from vehicle to payload) restricted to the
North-Down plane is the planar state (`state3d_from_planar` and back)::

    p = (x, 0, -z)      v = (xd, 0, -zd)       q = (cos(-theta/2), 0, sin(-theta/2), 0)
    w = (0, -thetad, 0)  c = (-sin alpha, 0, cos alpha)   cd = -alphad (cos alpha, 0, sin alpha)
    tau_frd = (0, -tau, 0)   f_ext = (fx, 0, -fz)

Quaternions are (w, x, y, z), Hamilton, as MAVLink's: `dcm_from_quaternion`
maps body vectors to NED.

Geodetic positions (GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, HOME_POSITION) and local NED meet in
`geodetic_from_ned` and `ned_from_geodetic`: a flat-earth map about the local origin, scaled by the WGS-84
equatorial radius (ArduPilot's Location::offset / get_distance_NED; within a kilometre of the origin it differs
from PX4's azimuthal projection by less than a millimetre), used by the SITL to send and by the companion to read.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit


def state_from_mavlink(x_n: float, vx_n: float, z_d: float, vz_d: float, pitch: float, pitch_rate: float,
                       payload_angle: float, payload_rate: float) -> np.ndarray:
    """Paper-frame state from LOCAL_POSITION_NED, ATTITUDE and the PAYLOAD message."""
    return np.array([x_n, vx_n, -z_d, -vz_d, -pitch, -pitch_rate, -payload_angle, -payload_rate], dtype=np.float64)


def mavlink_from_state(s) -> dict:
    """The MAVLink quantities of a paper-frame state (inverse of `state_from_mavlink`)."""
    x, xd, z, zd, th, thd, al, ald = (float(v) for v in s)
    return {"x": x, "vx": xd, "z": -z, "vz": -zd, "pitch": -th, "pitch_rate": -thd,
            "payload_angle": payload_angle_from_alpha(al), "payload_rate": payload_angle_from_alpha(ald)}


def alpha_north(alpha: float) -> float:
    """asin of the cable vector's north component (vehicle to payload, NED) for a paper-frame alpha: positive
    with the payload north of the vehicle (the cable vector is (-sin alpha, 0, cos alpha))."""
    return math.asin(-math.sin(alpha))


def payload_angle_from_alpha(alpha: float) -> float:
    """The PAYLOAD contract's cable angle (positive: payload toward +North) of a paper-frame alpha (or a rate)."""
    return -alpha


def pitch_from_theta(theta: float) -> float:
    return -theta


def theta_from_pitch(pitch: float) -> float:
    return -pitch


def body_rate_from_thetad(thetad: float) -> float:
    """FRD pitch rate q [rad/s] for a paper pitch rate."""
    return -thetad


def thetad_from_body_rate(q: float) -> float:
    return -q


def body_moment_from_tau(tau: float) -> float:
    """FRD pitch moment (about body +y) [N m] of a paper pitch torque."""
    return -tau


def tau_from_body_moment(m_y: float) -> float:
    return -m_y


def quaternion_from_pitch(pitch: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the NED-to-FRD rotation with only a pitch, as ATTITUDE_QUATERNION and SET_ATTITUDE_TARGET take it."""
    return (math.cos(pitch / 2.0), 0.0, math.sin(pitch / 2.0), 0.0)


def pitch_from_quaternion(q) -> float:
    """Euler pitch [rad] of a (w, x, y, z) quaternion (ZYX convention)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError("quaternion has no direction")
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))


def ned_to_frd(v_n: float, v_d: float, pitch: float) -> tuple[float, float]:
    """Body (forward, down) components of a NED vector (north, down) for a pitched body."""
    c, s = math.cos(pitch), math.sin(pitch)
    return c * v_n - s * v_d, s * v_n + c * v_d


def specific_force_frd(xdd: float, zdd: float, theta: float, g: float) -> tuple[float, float, float]:
    """What an accelerometer reads (FRD, m/s^2): acceleration minus gravity, in the body frame.

    At rest it reads (0, 0, -g).  `xdd`, `zdd` are paper-frame accelerations (z up).
    """
    f_n = xdd
    f_d = -zdd - g  # NED acceleration -zdd minus gravity (+g down)
    fx, fz = ned_to_frd(f_n, f_d, pitch_from_theta(theta))
    return fx, 0.0, fz


def z_from_down(z_d: float) -> float:
    """Paper altitude z (up) of a NED Down coordinate (LOCAL_POSITION_NED.z)."""
    return -z_d


# ------------------------------------------------------------------------------ quaternions and the 3D state

def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a (x) b of (w, x, y, z) quaternions: the rotation b, then a."""
    aw, av = float(a[0]), np.asarray(a[1:4], dtype=np.float64)
    bw, bv = float(b[0]), np.asarray(b[1:4], dtype=np.float64)
    return np.concatenate(([aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)))


def dcm_from_quaternion(q) -> np.ndarray:
    """The rotation matrix R of a (w, x, y, z) quaternion (normalized first): v_ned = R v_frd for body-to-NED q."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / _norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_axis_angle(axis, angle: float) -> np.ndarray:
    """The (w, x, y, z) quaternion of a right-handed rotation by `angle` [rad] about `axis` (normalized first)."""
    a = np.asarray(axis, dtype=np.float64) / _norm(axis)
    return np.concatenate(([math.cos(angle / 2.0)], math.sin(angle / 2.0) * a))


def _norm(v) -> float:
    n = float(np.linalg.norm(np.asarray(v, dtype=np.float64)))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError("vector has no direction")
    return n


def state3d_from_planar(s) -> np.ndarray:
    """The 3D state (`slungload.plant3d` layout) of a planar state, in the North-Down plane."""
    x, xd, z, zd, th, thd, al, ald = (float(v) for v in s)
    return np.array([x, 0.0, -z, xd, 0.0, -zd,
                     math.cos(-th / 2.0), 0.0, math.sin(-th / 2.0), 0.0,
                     0.0, -thd, 0.0,
                     -math.sin(al), 0.0, math.cos(al),
                     -math.cos(al) * ald, 0.0, -math.sin(al) * ald])


def planar_from_state3d(s3, tol: float = 1e-9) -> np.ndarray:
    """The planar state of a 3D state in the North-Down plane; ValueError if it is farther than `tol` from it.

    The pitch is read from the rotation matrix (atan2, any angle), the cable angle from c (atan2).
    """
    s3 = np.asarray(s3, dtype=np.float64)
    q = s3[6:10] / _norm(s3[6:10])
    out_of_plane = np.abs([s3[1], s3[4], q[1], q[3], s3[10], s3[12], s3[14], s3[17]])
    if out_of_plane.max() > tol:
        raise ValueError(f"the state is not in the North-Down plane (off by {out_of_plane.max():.3g})")
    R = dcm_from_quaternion(q)
    theta = -math.atan2(R[0, 2], R[2, 2])
    c_n, c_d = s3[13], s3[15]
    alpha = math.atan2(-c_n, c_d)
    alphad = -(math.cos(alpha) * s3[16] + math.sin(alpha) * s3[18])
    return np.array([s3[0], s3[3], -s3[2], -s3[5], theta, -s3[11], alpha, alphad])


def rate3d_from_planar(s, ds) -> np.ndarray:
    """d/dt of `state3d_from_planar(s)` when the planar state moves at `ds` (the map's tangent)."""
    x, xd, z, zd, th, thd, al, ald = (float(v) for v in s)
    dx, dxd, dz, dzd, dth, dthd, dal, dald = (float(v) for v in ds)
    ca, sa = math.cos(al), math.sin(al)
    return np.array([dx, 0.0, -dz, dxd, 0.0, -dzd,
                     -0.5 * math.sin(-th / 2.0) * -dth, 0.0, 0.5 * math.cos(-th / 2.0) * -dth, 0.0,
                     0.0, -dthd, 0.0,
                     -ca * dal, 0.0, -sa * dal,
                     sa * dal * ald - ca * dald, 0.0, -ca * dal * ald - sa * dald])


def planar_rate_from_3d(s3, ds3) -> np.ndarray:
    """The planar state's rate of a 3D state `s3` in the plane moving at `ds3` (inverse of `rate3d_from_planar`)."""
    s = planar_from_state3d(s3)
    ca, sa = math.cos(s[6]), math.sin(s[6])
    s3, ds3 = np.asarray(s3, dtype=np.float64), np.asarray(ds3, dtype=np.float64)
    # theta = -2 atan2(qy, qw) in the plane, so theta' = -2 (qw qy' - qy qw') / (qw^2 + qy^2).
    qw, qy = s3[6], s3[8]
    thetad = -2.0 * (qw * ds3[8] - qy * ds3[6]) / (qw * qw + qy * qy)
    # alpha' = -(cos alpha cd_n + sin alpha cd_d); differentiated, the terms in alpha' cancel (c' is along the
    # tangent (-cos alpha, -sin alpha)), leaving the tangent component of c''.
    return np.array([ds3[0], ds3[3], -ds3[2], -ds3[5], thetad, -ds3[11],
                     -(ca * ds3[13] + sa * ds3[15]), -(ca * ds3[16] + sa * ds3[18])])


def inputs3d_from_planar(u1: float, tau: float, fx: float = 0.0, fz: float = 0.0,
                         tq: float = 0.0) -> tuple[float, tuple, tuple]:
    """(thrust [N], body torques FRD [N m], force on the vehicle NED [N]) of the planar inputs.

    The planar torque and its disturbance act together about body y: tau_y = -(tau + tq).
    """
    return float(u1), (0.0, -(tau + tq), 0.0), (fx, 0.0, -fz)


# ------------------------------------------------------------------------------ 3D: tilts, attitude, channels
#
# The thrust direction t = R(q) (0, 0, -1) (NED) is described per horizontal axis by its tilts
#
#     theta_n = atan2(t_n, -t_d)   (toward North: the planar theta)
#     theta_e = atan2(t_e, -t_d)   (toward East: +roll at yaw 0)
#
# so t is along (tan theta_n, tan theta_e, -1): the horizontal thrust on each axis is the vertical thrust times
# the tangent of that axis' tilt, the planar law's structure on each axis.  The attitude of a thrust direction
# and a heading is the ZYX one (yaw, then pitch, then roll; PX4's and ArduPilot's setpoint convention): the
# Euler yaw is the heading of the body x axis' horizontal projection.  With w = Rz(-yaw) (-t) scaled to
# w_d = 1, i.e. w = (-u, -v, 1) with
#
#     u = cos(yaw) tan theta_n + sin(yaw) tan theta_e      v = cos(yaw) tan theta_e - sin(yaw) tan theta_n
#
# the body z axis Ry(pitch) Rx(roll) e3 = (cos roll sin pitch, -sin roll, cos roll cos pitch) gives
#
#     pitch = -atan(u)      roll = atan(v / sqrt(1 + u^2))
#
# and in the plane (theta_e = 0, yaw = 0) pitch = -theta_n, roll = 0.  The body rates follow from the Euler
# rates (ZYX kinematics) with roll' and pitch' by the chain rule through u, v (`body_rates_from_tilt`).
# The scalar functions are numba-compiled for the controller kernels.

@njit
def euler_from_tilt(theta_n, theta_e, yaw):
    """(roll, pitch) [rad] of the ZYX attitude whose thrust tilts are (theta_n, theta_e) at Euler yaw `yaw`."""
    a = math.tan(theta_n)
    b = math.tan(theta_e)
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    u = cy * a + sy * b
    v = cy * b - sy * a
    return math.atan(v / math.sqrt(1.0 + u * u)), -math.atan(u)


@njit
def quaternion_from_euler(roll, pitch, yaw):
    """(w, x, y, z) of the ZYX Euler angles (body FRD to NED: R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


@njit
def euler_from_quaternion(qw, qx, qy, qz):
    """(roll, pitch, yaw) [rad], ZYX, of a (w, x, y, z) body-to-NED quaternion (normalized first)."""
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    roll = math.atan2(2.0 * (qw * qx + qy * qz), n2 - 2.0 * (qx * qx + qy * qy))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx) / n2)))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), n2 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


@njit
def attitude_from_tilt_q(theta_n, theta_e, yaw):
    """(w, x, y, z) of the attitude with thrust tilts (theta_n, theta_e) and heading `yaw` (see above)."""
    roll, pitch = euler_from_tilt(theta_n, theta_e, yaw)
    return quaternion_from_euler(roll, pitch, yaw)


def attitude_from_tilt(theta_n: float, theta_e: float, yaw: float) -> np.ndarray:
    """The body-to-NED quaternion (w, x, y, z) whose body -z is along (tan theta_n, tan theta_e, -1), heading `yaw`."""
    return np.array(attitude_from_tilt_q(float(theta_n), float(theta_e), float(yaw)))


@njit
def body_rates_from_tilt(theta_n, theta_e, yaw, thetad_n, thetad_e, yawd):
    """FRD body rates (p, q, r) [rad/s] of `attitude_from_tilt` moving with the tilts' and yaw's rates.

    Exact: u' and v' by the chain rule (tan' = 1 + tan^2), then pitch' = -u' / (1 + u^2), roll' of
    atan(v / h) with h = sqrt(1 + u^2), then the ZYX kinematics
    p = roll' - yaw' sin pitch, q = pitch' cos roll + yaw' sin roll cos pitch,
    r = -pitch' sin roll + yaw' cos roll cos pitch.
    """
    a = math.tan(theta_n)
    b = math.tan(theta_e)
    ad = thetad_n * (1.0 + a * a)
    bd = thetad_e * (1.0 + b * b)
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    u = cy * a + sy * b
    v = cy * b - sy * a
    ud = cy * ad + sy * bd + yawd * v
    vd = cy * bd - sy * ad - yawd * u
    h = math.sqrt(1.0 + u * u)
    hd = u * ud / h
    roll = math.atan(v / h)
    pitch = -math.atan(u)
    rolld = (vd * h - v * hd) / (h * h + v * v)
    pitchd = -ud / (1.0 + u * u)
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return (rolld - yawd * sp, pitchd * cr + yawd * sr * cp, -pitchd * sr + yawd * cr * cp)


@njit
def thrust_direction(qw, qx, qy, qz):
    """t = R(q) (0, 0, -1), NED: minus the third column of R(q / |q|)."""
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    return (-2.0 * (qx * qz + qw * qy) / n2, -2.0 * (qy * qz - qw * qx) / n2,
            -(qw * qw - qx * qx - qy * qy + qz * qz) / n2)


@njit
def tilts_from_quaternion(qw, qx, qy, qz, wx, wy, wz):
    """(theta_n, theta_e, thetad_n, thetad_e) of an attitude and its FRD body rates.

    t = R (0, 0, -1) moves as t' = R (w x (0, 0, -1)) = R (-wy, wx, 0); each tilt is an atan2 of two of its
    components, differentiated.
    """
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    tn, te, td = thrust_direction(qw, qx, qy, qz)
    # R's first two columns: the body x and y axes in NED.
    xn = (n2 - 2.0 * (qy * qy + qz * qz)) / n2
    xe = 2.0 * (qx * qy + qw * qz) / n2
    xd = 2.0 * (qx * qz - qw * qy) / n2
    yn = 2.0 * (qx * qy - qw * qz) / n2
    ye = (n2 - 2.0 * (qx * qx + qz * qz)) / n2
    yd = 2.0 * (qy * qz + qw * qx) / n2
    dn = -wy * xn + wx * yn
    de = -wy * xe + wx * ye
    dd = -wy * xd + wx * yd
    return (math.atan2(tn, -td), math.atan2(te, -td),
            (-td * dn + tn * dd) / (tn * tn + td * td), (-td * de + te * dd) / (te * te + td * td))


@njit
def yaw_rate_from_body(roll, pitch, wy, wz):
    """d/dt of the ZYX yaw [rad/s] from the FRD body rates: (q sin roll + r cos roll) / cos pitch."""
    return (wy * math.sin(roll) + wz * math.cos(roll)) / math.cos(pitch)


@njit
def channels_into(s3, north, east):
    """Write the North and East planar channels of the 3D state `s3` into `north`, `east` (8 each);
    return (yaw, yawd).  Layout of a channel: [p, v, z, zd, theta, thetad, alpha, alphad] (`channels_from_state3d`).
    """
    qw, qx, qy, qz = s3[6], s3[7], s3[8], s3[9]
    th_n, th_e, thd_n, thd_e = tilts_from_quaternion(qw, qx, qy, qz, s3[10], s3[11], s3[12])
    c_n, c_e, c_d = s3[13], s3[14], s3[15]
    cd_n, cd_e, cd_d = s3[16], s3[17], s3[18]
    north[0], north[1], north[2], north[3] = s3[0], s3[3], -s3[2], -s3[5]
    east[0], east[1], east[2], east[3] = s3[1], s3[4], -s3[2], -s3[5]
    north[4], north[5], east[4], east[5] = th_n, thd_n, th_e, thd_e
    # alpha_p = atan2(-c_h, c_d): its rate is (c_h c_d' - c_h' c_d) / (c_h^2 + c_d^2).
    north[6] = math.atan2(-c_n, c_d)
    north[7] = (c_n * cd_d - cd_n * c_d) / (c_n * c_n + c_d * c_d)
    east[6] = math.atan2(-c_e, c_d)
    east[7] = (c_e * cd_d - cd_e * c_d) / (c_e * c_e + c_d * c_d)
    roll, pitch, yaw = euler_from_quaternion(qw, qx, qy, qz)
    return yaw, yaw_rate_from_body(roll, pitch, s3[11], s3[12])


def channels_from_state3d(s3) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(north8, east8, yaw, yawd) of a 3D state: each horizontal axis as a planar state (SPEC3D).

    north8 = [p_n, v_n, -p_d, -v_d, theta_n, theta_n', alpha_pn, alpha_pn'] with alpha_pn = atan2(-c_n, c_d), east8
    the same with e; yaw the ZYX yaw, yawd its rate.  In the North-Down plane north8 is `planar_from_state3d`.
    """
    north, east = np.zeros(8), np.zeros(8)
    yaw, yawd = channels_into(np.asarray(s3, dtype=np.float64), north, east)
    return north, east, float(yaw), float(yawd)


def state3d_from_channels(north8, east8, yaw: float, yawd: float) -> np.ndarray:
    """The 3D state of two planar channels and a yaw (the inverse of `channels_from_state3d`).

    The altitude is the North channel's (the channels are consistent when both carry the same z, zd).  The
    cable is along (-tan alpha_pn, -tan alpha_pe, 1), its rate that unit vector's derivative; the attitude is
    `attitude_from_tilt`, the body rates `body_rates_from_tilt`.
    """
    pn, vn, z, zd, th_n, thd_n, al_n, ald_n = (float(v) for v in north8)
    pe, ve, _, _, th_e, thd_e, al_e, ald_e = (float(v) for v in east8)
    q = attitude_from_tilt_q(th_n, th_e, yaw)
    w = body_rates_from_tilt(th_n, th_e, yaw, thd_n, thd_e, yawd)
    a, b = math.tan(al_n), math.tan(al_e)
    cable = np.array([-a, -b, 1.0])
    norm = math.sqrt(1.0 + a * a + b * b)
    c = cable / norm
    dcable = np.array([-ald_n * (1.0 + a * a), -ald_e * (1.0 + b * b), 0.0])
    cd = (dcable - c * (c @ dcable)) / norm
    return np.array([pn, pe, -z, vn, ve, -zd, *q, *w, *c, *cd])


# ------------------------------------------------------------------------------ the companion's 3D state from MAVLink

def quaternion_advanced(q, w, dt: float) -> tuple[float, float, float, float]:
    """The attitude `q` (FRD to NED) after `dt` at constant body rates `w` (FRD) [rad/s]: q * exp(w dt / 2)."""
    wx, wy, wz = w
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * n * dt
    k = math.sin(half) / n if n > 0.0 else 0.5 * dt
    r = (math.cos(half), wx * k, wy * k, wz * k)
    out = quaternion_multiply(q, r)
    return tuple(float(v) for v in out)


def cable_from_angles(alpha_n: float, alpha_e: float, rate_n: float, rate_e: float) -> tuple[tuple, tuple]:
    """The unit cable vector c (vehicle to payload, NED) and its rate of the PAYLOAD contract's two angles
    (alpha_n = asin c_n, alpha_e = asin c_e, the payload below the vehicle) and their rates."""
    c_n, c_e = math.sin(alpha_n), math.sin(alpha_e)
    c_d = math.sqrt(max(0.0, 1.0 - c_n * c_n - c_e * c_e))
    cd_n, cd_e = math.cos(alpha_n) * rate_n, math.cos(alpha_e) * rate_e
    cd_d = -(c_n * cd_n + c_e * cd_e) / c_d if c_d > 0.0 else 0.0
    return (c_n, c_e, c_d), (cd_n, cd_e, cd_d)


EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, the flat-earth map's scale


def geodetic_from_ned(origin_lat: float, origin_lon: float, origin_alt: float, n: float, e: float,
                      d: float) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt AMSL [m]) of the local NED position (n, e, d) [m] about the origin
    (origin_lat, origin_lon [deg], origin_alt AMSL [m]), flat-earth."""
    lat = origin_lat + math.degrees(n / EARTH_RADIUS_M)
    lon = origin_lon + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat))))
    return lat, lon, origin_alt - d


def ned_from_geodetic(origin_lat: float, origin_lon: float, origin_alt: float, lat: float, lon: float,
                      alt: float) -> tuple[float, float, float]:
    """The local NED position [m] of (lat, lon [deg], alt AMSL [m]) about the origin: `geodetic_from_ned`'s
    inverse."""
    n = math.radians(lat - origin_lat) * EARTH_RADIUS_M
    e = math.radians(lon - origin_lon) * EARTH_RADIUS_M * math.cos(math.radians(origin_lat))
    return n, e, origin_alt - alt


def takeoff_param7(autopilot: str, z_up: float, home_alt_amsl: float, home_d: float) -> float:
    """MAV_CMD_NAV_TAKEOFF's param7 (altitude [m]) for a climb to `z_up`, up from the local origin [m], given
    HOME_POSITION's altitude AMSL [m] and local down [m].  ArduCopter reads a height above home
    (ModeGuided::do_user_takeoff_start: Location::AltFrame::ABOVE_HOME); PX4, and the MAVLink default for a
    COMMAND_LONG without a frame, an altitude AMSL (Navigator's takeoff triplet; FlightTaskTakeoff: "for command
    long without frame the takeoff altitude is currently AMSL").  Home's AMSL altitude is the origin's minus its
    down coordinate."""
    if autopilot == "ardupilot":
        return z_up + home_d
    return home_alt_amsl + home_d + z_up


def takeoff_z_up(autopilot: str, param7: float, origin_alt_amsl: float, home_d: float) -> float:
    """The local altitude [m, up from the origin] that MAV_CMD_NAV_TAKEOFF's param7 asks for (`takeoff_param7`'s
    inverse): above home (ArduCopter) or AMSL (PX4) about the origin's AMSL altitude and home's down [m]."""
    if autopilot == "ardupilot":
        return param7 - home_d
    return param7 - origin_alt_amsl
