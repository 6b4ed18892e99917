"""The SITL's sensor model: from the vehicle's true state to what each MAVLink message reports.  No I/O.

`Sensors` samples the paper-frame state after each step into a `Measurement`
(noise from ``[sitl.noise]``, then each source's latency: position, attitude,
payload);
`StateMessages` writes a measurement into the five state-set messages, every
sign flip through `slungload.frames`.  The status messages (HEARTBEAT,
SYS_STATUS, SYSTEM_TIME, AUTOPILOT_VERSION) are built by the functions at the
end from the vehicle and the autopilot's counters.  docs/mavlink.md has the
message contract.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from slungload import frames
from slungload.contract import PAYLOAD_NAME
from slungload.io.dialect import mavlink

MAG_NED = (0.21, 0.0, 0.42)  # [gauss] a constant field, rotated into the body for HIGHRES_IMU
SEA_LEVEL_HPA = 1013.25
# HIGHRES_IMU fields this SITL fills (no differential pressure).
IMU_UPDATED = (mavlink.HIGHRES_IMU_UPDATED_XACC | mavlink.HIGHRES_IMU_UPDATED_YACC | mavlink.HIGHRES_IMU_UPDATED_ZACC
               | mavlink.HIGHRES_IMU_UPDATED_XGYRO | mavlink.HIGHRES_IMU_UPDATED_YGYRO
               | mavlink.HIGHRES_IMU_UPDATED_ZGYRO | mavlink.HIGHRES_IMU_UPDATED_XMAG
               | mavlink.HIGHRES_IMU_UPDATED_YMAG | mavlink.HIGHRES_IMU_UPDATED_ZMAG
               | mavlink.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT
               | mavlink.HIGHRES_IMU_UPDATED_TEMPERATURE)

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
CAP_PX4 = CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
# ArduPilot casts integer parameters to float: PARAM_FLOAT, and the newer name of the same, PARAM_ENCODE_C_CAST.
CAP_ARDUPILOT = (CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
# AUTOPILOT_VERSION.flight_sw_version: major << 24 | minor << 16 | patch << 8 | type (255 = release).
VERSION_PX4 = (1 << 24) | (14 << 16) | (0 << 8) | 255
VERSION_ARDUPILOT = (4 << 24) | (7 << 16) | (0 << 8) | 255
PRODUCT_ID = 0x534954  # "SIT"
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS)


@dataclass(slots=True)
class Measurement:
    """One sample of the sensors: the paper-frame state, accelerations and cable tension, each source at its time.

    Three sources, each with its own latency (``[sitl.noise]`` ``*_delay_s``) and the boot time [us] it was
    sampled at: position (x, xd, z, zd), attitude (theta, thetad and the IMU's xdd, zdd), payload (alpha,
    alphad, tension).
    """

    t_pos_us: int  # autopilot boot time [us] of the position sample
    t_att_us: int  # ... of the attitude sample
    t_pay_us: int  # ... of the payload sample
    x: float  # [m] forward
    xd: float  # [m/s]
    z: float  # [m] up
    zd: float  # [m/s]
    theta: float  # [rad] pitch, nose down positive
    thetad: float  # [rad/s]
    alpha: float  # [rad] cable angle
    alphad: float  # [rad/s]
    xdd: float  # [m/s^2] paper-frame acceleration
    zdd: float  # [m/s^2]
    tension: float  # [N] cable tension (NaN on the ground)

    def state(self) -> tuple[float, ...]:
        """The paper-frame state vector (x, xd, z, zd, theta, thetad, alpha, alphad)."""
        return (self.x, self.xd, self.z, self.zd, self.theta, self.thetad, self.alpha, self.alphad)


class Sensors:
    """Noise and per-source latency between the true state and the measurement; `noise` is read at every sample
    (PARAM_SET)."""

    def __init__(self, noise, rate_hz: float):
        self.noise = noise
        self.rate_hz = rate_hz
        self._rng = np.random.default_rng(noise.seed)
        self._history: deque[Measurement] = deque()

    def restart(self) -> None:
        """At the world's start: the noise from its seed again and no history, so the flight does not depend on
        how long the autopilot ran before."""
        self._rng = np.random.default_rng(self.noise.seed)
        self._history.clear()

    def sample(self, t_us: int, state, xdd: float, zdd: float, tension: float) -> Measurement:
        """The measurement the streams report now: the true values at `t_us` plus noise, each source as it was
        its latency ago (whole periods; before that much history, the oldest sample)."""
        x, xd, z, zd, th, thd, al, ald = state.tolist()
        m = Measurement(t_us, t_us, t_us, x, xd, z, zd, th, thd, al, ald, xdd, zdd, tension)
        n = self.noise
        if n.position or n.velocity or n.attitude or n.rate or n.accel or n.payload_angle or n.payload_rate:
            e = self._rng.standard_normal(10)
            m.x += n.position * e[0]
            m.z += n.position * e[1]
            m.xd += n.velocity * e[2]
            m.zd += n.velocity * e[3]
            m.theta += n.attitude * e[4]
            m.thetad += n.rate * e[5]
            m.alpha += n.payload_angle * e[6]
            m.alphad += n.payload_rate * e[7]
            m.xdd += n.accel * e[8]
            m.zdd += n.accel * e[9]
        d_pos, d_att, d_pay = (int(round(d * self.rate_hz)) for d in
                               (n.position_delay_s, n.attitude_delay_s, n.payload_delay_s))
        h = self._history
        if d_pos == d_att == d_pay == 0 and not h:
            return m
        h.append(m)
        while len(h) > max(d_pos, d_att, d_pay) + 1:
            h.popleft()
        last = len(h) - 1
        p, a, y = h[max(0, last - d_pos)], h[max(0, last - d_att)], h[max(0, last - d_pay)]
        return Measurement(p.t_pos_us, a.t_att_us, y.t_pay_us, p.x, p.xd, p.z, p.zd, a.theta, a.thetad, y.alpha,
                           y.alphad, a.xdd, a.zdd, y.tension)


class StateMessages:
    """The state-set messages, built once and refilled from each measurement (the streams send these objects)."""

    def __init__(self, g: float):
        m = mavlink
        self.g = g
        self.local_position_ned = m.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.attitude = m.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.attitude_quaternion = m.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                                          [0.0] * 4)
        self.highres_imu = m.MAVLink_highres_imu_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                         SEA_LEVEL_HPA, 0.0, 0.0, 20.0, IMU_UPDATED, 0)
        self.payload = m.MAVLink_debug_vect_message(PAYLOAD_NAME.encode(), 0, 0.0, 0.0, math.nan)
        # By stream key (slungload.io.schema.STATE_STREAMS).
        self.by_stream = {"local_position_ned": self.local_position_ned, "attitude": self.attitude,
                          "attitude_quaternion": self.attitude_quaternion, "highres_imu": self.highres_imu,
                          "payload": self.payload}

    def fill(self, meas: Measurement) -> None:
        """Refill the messages; each time field is its source's sample time (PX4: the estimator's timestamp)."""
        ned = frames.mavlink_from_state(meas.state())
        t_att_us = meas.t_att_us
        t_att_ms = t_att_us // 1000
        pitch = ned["pitch"]
        q = ned["pitch_rate"]
        m = self.local_position_ned
        m.time_boot_ms = meas.t_pos_us // 1000
        m.x, m.y, m.z, m.vx, m.vy, m.vz = ned["x"], 0.0, ned["z"], ned["vx"], 0.0, ned["vz"]
        m = self.attitude
        m.time_boot_ms = t_att_ms
        m.pitch, m.pitchspeed = pitch, q
        m = self.attitude_quaternion
        m.time_boot_ms = t_att_ms
        m.q1, m.q2, m.q3, m.q4 = frames.quaternion_from_pitch(pitch)
        m.pitchspeed = q
        m = self.highres_imu
        m.time_usec = t_att_us
        m.xacc, m.yacc, m.zacc = frames.specific_force_frd(meas.xdd, meas.zdd, meas.theta, self.g)
        m.ygyro = q
        m.xmag, m.zmag = frames.ned_to_frd(MAG_NED[0], MAG_NED[2], pitch)
        m.pressure_alt = meas.z  # altitude is up, as the paper's z
        m.abs_pressure = SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * meas.z) ** 5.25588  # standard atmosphere
        m = self.payload
        m.time_usec = meas.t_pay_us
        m.x = ned["payload_angle"]
        m.y = ned["payload_rate"]
        m.z = meas.tension


def heartbeat(vehicle, autopilot: int, px4: bool):
    """HEARTBEAT: the mode, armed state and system status of `vehicle`."""
    v = vehicle
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | v.mode.flags
    if v.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if v.crashed:
        status = mavlink.MAV_STATE_EMERGENCY
    elif v.failsafe:
        status = mavlink.MAV_STATE_CRITICAL
    elif v.armed:
        status = mavlink.MAV_STATE_ACTIVE
    elif not v.warmed_up:
        status = mavlink.MAV_STATE_BOOT if px4 else mavlink.MAV_STATE_CALIBRATING
    else:
        status = mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, v.mode.custom_mode, status,
                                             3)


def sys_status(vehicle, link_total, wrong_target: int):
    """SYS_STATUS: sensor health, the link's drop rate and error counts; `link_total(name)` sums a link counter."""
    errors = link_total("crc_errors") + link_total("bad_frames")
    rx = link_total("rx_messages") + errors
    drop = min(10000, int(10000 * errors / rx)) if rx else 0
    vc = vehicle.counters
    return mavlink.MAVLink_sys_status_message(
        SENSORS, SENSORS, SENSORS if not vehicle.crashed else 0, 100, 16800, -1, -1, drop,
        min(errors, 65535), min(vc["setpoints_rejected"], 65535), min(vc["setpoints_ignored_mode"], 65535),
        min(wrong_target, 65535), min(link_total("unknown_messages"), 65535))


def system_time(unix_at_boot_us: int, t_us: int):
    return mavlink.MAVLink_system_time_message(unix_at_boot_us + t_us, (t_us // 1000) & 0xFFFFFFFF)


def autopilot_version(px4: bool):
    return mavlink.MAVLink_autopilot_version_message(
        CAP_PX4 if px4 else CAP_ARDUPILOT, VERSION_PX4 if px4 else VERSION_ARDUPILOT, 0, 0, 0, [0] * 8, [0] * 8,
        [0] * 8, 0, 0, PRODUCT_ID, [0] * 18)
