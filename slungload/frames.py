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
"""

from __future__ import annotations

import math

import numpy as np


def state_from_mavlink(x_n: float, vx_n: float, z_d: float, vz_d: float, pitch: float, pitch_rate: float,
                       payload_angle: float, payload_rate: float) -> np.ndarray:
    """Paper-frame state from LOCAL_POSITION_NED, ATTITUDE and the PAYLOAD message."""
    return np.array([x_n, vx_n, -z_d, -vz_d, -pitch, -pitch_rate, -payload_angle, -payload_rate], dtype=np.float64)


def mavlink_from_state(s) -> dict:
    """The MAVLink quantities of a paper-frame state (inverse of `state_from_mavlink`)."""
    x, xd, z, zd, th, thd, al, ald = (float(v) for v in s)
    return {"x": x, "vx": xd, "z": -z, "vz": -zd, "pitch": -th, "pitch_rate": -thd,
            "payload_angle": payload_angle_from_alpha(al), "payload_rate": payload_angle_from_alpha(ald)}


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
