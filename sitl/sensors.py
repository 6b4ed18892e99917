"""The SITL's sensor model: from the vehicle's true state to what each MAVLink message reports.  No I/O.

`Sensors` samples the true state after each step into a `Measurement` in
NED/FRD: the paper-frame state of a planar world (`sample`, the
planar SITL's arithmetic: its messages are the same floats as before the 3D world) or the 3D state
(`sample3d`), with white noise from ``[sitl.noise]``, the IMU's bias (a
constant plus a seeded random walk), the payload sensor's own sample rate
(``[sitl.payload_sensor]``) and each source's latency (position, attitude,
payload).  `StateMessages` writes a measurement into the state-set messages,
every sign flip through `slungload.frames`.  `PayloadSystem` is the payload's
position as a second MAVLink system (``[sitl.payload_position]``, as
ArduPilot's SITL slung payload).  The status messages (HEARTBEAT,
SYS_STATUS, SYSTEM_TIME, AUTOPILOT_VERSION) and the status a standard client needs
(GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION, EXTENDED_SYS_STATE,
BATTERY_STATUS, FLIGHT_INFORMATION) are built by the functions at the end
from the vehicle, the measured local position and heading and the autopilot's
counters.
docs/mavlink.md has the message contract.

Geodetic positions are the local NED position mapped flat-earth onto
``[sitl.home]`` (the local origin, on the ground): lat = lat0 + n / R,
lon = lon0 + e / (R cos lat0), alt = alt0 - d, R = 6378137 m (WGS-84's
equatorial radius).  Within a few kilometres of the origin that is within
centimetres of the ellipsoid's local tangent plane, which is what the
autopilots' own map projections (PX4 MapProjection, ArduPilot Location) do
near their origin.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from slungload import frames
from slungload.contract import PAYLOAD_NAME, PAYLOAD_RATE_NAME
from slungload.io.dialect import mavlink
from pymavlink.quaternion import QuaternionBase  # after the dialect, which sets MAVLINK20 for pymavlink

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
EARTH_RADIUS_M = frames.EARTH_RADIUS_M  # the flat-earth map's scale (slungload/frames.py)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS)


@dataclass(slots=True)
class Measurement:
    """One sample of the sensors in MAVLink's frames (NED, body FRD), each source at its time.

    Three sources, each with its own latency and the boot time [us] it was sampled at: position (`pos`, `vel`
    and the barometer), attitude (`euler`, `q`, the estimator's `rates` and the IMU's `accel`, `gyro`, `mag`),
    payload (`payload`: DEBUG_VECT "PAYLOAD" x, y, z; `payload_rate`: "PAYLOAD_R" x, y in a 3D world, else None).
    """

    t_pos_us: int  # autopilot boot time [us] of the position sample
    t_att_us: int  # ... of the attitude sample
    t_pay_us: int  # ... of the payload sample
    pos: tuple  # (n, e, d) [m] NED
    vel: tuple  # (vn, ve, vd) [m/s]
    euler: tuple  # (roll, pitch, yaw) [rad], ZYX
    q: tuple  # (w, x, y, z), body FRD to NED
    rates: tuple  # (p, q, r) [rad/s] FRD, the estimator's (no gyro bias)
    accel: tuple  # specific force FRD [m/s^2], the IMU's (noise and bias)
    gyro: tuple  # [rad/s] FRD, the IMU's: rates plus the gyro bias
    mag: tuple  # [gauss] FRD
    payload: tuple  # the PAYLOAD contract's (x, y, z): planar angle, rate, tension; 3D asin(c_n), asin(c_e), tension
    payload_rate: tuple | None  # 3D: PAYLOAD_R's (x, y) = the rates of the two angles [rad/s]; planar None


class Sensors:
    """Noise, the IMU's bias and per-source latency between the true state and the measurement; `noise`
    ([sitl.noise]) and `payload` ([sitl.payload_sensor]) are read at every sample (PARAM_SET).

    `sample` reads a paper-frame state (the planar world, with the planar SITL's arithmetic: the messages are
    the same floats as before the 3D world), `sample3d` the 3D state; both then add the bias, hold the payload sensor's sample between its
    own sample times and apply the latencies.
    """

    def __init__(self, noise, payload, rate_hz: float, g: float):
        self.noise = noise
        self.payload = payload
        self.rate_hz = rate_hz
        self.g = g
        self._history: deque[Measurement] = deque()
        self.restart()

    def restart(self) -> None:
        """At the world's start: the noise and the bias walk from their seed again, no history and the payload
        sensor's first sample now, so the flight does not depend on how long the autopilot ran before."""
        self._rng = np.random.default_rng(self.noise.seed)
        self._bias_rng = np.random.default_rng([self.noise.seed, 1])  # its own stream: the white noise stays
        self._walk = np.zeros(6)  # accel (3), gyro (3): the random walk part of the bias
        self._history.clear()
        self._pay_next_us: int | None = None
        self._pay_held = None

    def sample(self, t_us: int, state, xdd: float, zdd: float, tension: float) -> Measurement:
        """The measurement of a paper-frame state, its accelerations `xdd`, `zdd` (z up) and the cable tension:
        white noise on the paper-frame values, then to NED/FRD through `slungload.frames`."""
        x, xd, z, zd, th, thd, al, ald = state.tolist()
        n, ps = self.noise, self.payload
        if n.position or n.velocity or n.attitude or n.rate or n.accel or ps.noise_angle or ps.noise_rate:
            e = self._rng.standard_normal(10)
            x += n.position * e[0]
            z += n.position * e[1]
            xd += n.velocity * e[2]
            zd += n.velocity * e[3]
            th += n.attitude * e[4]
            thd += n.rate * e[5]
            al += ps.noise_angle * e[6]
            ald += ps.noise_rate * e[7]
            xdd += n.accel * e[8]
            zdd += n.accel * e[9]
        ned = frames.mavlink_from_state((x, xd, z, zd, th, thd, al, ald))
        pitch = ned["pitch"]
        rates = (0.0, ned["pitch_rate"], 0.0)
        mag_x, mag_z = frames.ned_to_frd(MAG_NED[0], MAG_NED[2], pitch)
        return self._finish(Measurement(
            t_us, t_us, t_us, (ned["x"], 0.0, ned["z"]), (ned["vx"], 0.0, ned["vz"]), (0.0, pitch, 0.0),
            frames.quaternion_from_pitch(pitch), rates, frames.specific_force_frd(xdd, zdd, th, self.g), rates,
            (mag_x, 0.0, mag_z), (ned["payload_angle"], ned["payload_rate"], tension), None))

    def sample3d(self, t_us: int, s3, f_frd, tension: float) -> Measurement:
        """The measurement of a 3D state (`slungload.plant3d` layout), the specific force FRD [m/s^2] and the
        tension: white noise per NED or body axis, the attitude's as a small rotation about the body axes."""
        s = np.asarray(s3, dtype=np.float64)
        pos, vel, q, w = s[0:3], s[3:6], s[6:10], s[10:13]
        c, cd = s[13:16], s[16:19]
        acc = np.asarray(f_frd, dtype=np.float64)
        # The PAYLOAD contract: alpha_n = asin(c_n), alpha_e = asin(c_e) and their rates.
        cn, ce = (max(-1.0, min(1.0, float(v))) for v in c[:2])
        angles = np.array([math.asin(cn), math.asin(ce)])
        angle_rates = np.array([float(cd[0]) / math.sqrt(max(1e-12, 1.0 - cn * cn)),
                                float(cd[1]) / math.sqrt(max(1e-12, 1.0 - ce * ce))])
        n, ps = self.noise, self.payload
        if n.position or n.velocity or n.attitude or n.rate or n.accel or ps.noise_angle or ps.noise_rate:
            e = self._rng.standard_normal(19)
            pos = pos + n.position * e[0:3]
            vel = vel + n.velocity * e[3:6]
            tilt = n.attitude * e[6:9]
            angle = float(np.linalg.norm(tilt))
            if angle > 0.0:
                q = frames.quaternion_multiply(q, frames.quaternion_from_axis_angle(tilt, angle))
            w = w + n.rate * e[9:12]
            acc = acc + n.accel * e[12:15]
            angles = angles + ps.noise_angle * e[15:17]
            angle_rates = angle_rates + ps.noise_rate * e[17:19]
        att = QuaternionBase([float(v) for v in q])
        rates = tuple(w.tolist())
        return self._finish(Measurement(
            t_us, t_us, t_us, tuple(pos.tolist()), tuple(vel.tolist()), tuple(float(v) for v in att.euler),
            tuple(float(v) for v in q), rates, tuple(acc.tolist()), rates,
            tuple((att.dcm.T @ np.array(MAG_NED)).tolist()), (float(angles[0]), float(angles[1]), tension),
            (float(angle_rates[0]), float(angle_rates[1]))))

    def _finish(self, m: Measurement) -> Measurement:
        """The IMU's bias, the payload sensor's own sample rate, then each source as it was its latency ago
        (whole periods; before that much history, the oldest sample)."""
        n, ps = self.noise, self.payload
        if n.accel_bias_walk or n.gyro_bias_walk:
            self._walk += np.repeat((n.accel_bias_walk, n.gyro_bias_walk), 3) * math.sqrt(1.0 / self.rate_hz) \
                * self._bias_rng.standard_normal(6)
        if any(n.accel_bias) or n.accel_bias_walk:
            m.accel = tuple(a + b + r for a, b, r in zip(m.accel, n.accel_bias, self._walk[:3].tolist()))
        if any(n.gyro_bias) or n.gyro_bias_walk:
            m.gyro = tuple(a + b + r for a, b, r in zip(m.gyro, n.gyro_bias, self._walk[3:].tolist()))
        if ps.rate_hz > 0.0:
            t = m.t_pay_us
            if self._pay_next_us is not None and t < self._pay_next_us:
                m.t_pay_us, m.payload, m.payload_rate = self._pay_held
            else:
                iv = int(round(1e6 / ps.rate_hz))
                nxt = t + iv if self._pay_next_us is None else self._pay_next_us + iv
                self._pay_next_us = nxt if nxt > t else t + iv
                self._pay_held = (t, m.payload, m.payload_rate)
        d_pos, d_att, d_pay = (int(round(d * self.rate_hz)) for d in
                               (n.position_delay_s, n.attitude_delay_s, ps.delay_s))
        h = self._history
        if d_pos == d_att == d_pay == 0 and not h:
            return m
        h.append(m)
        while len(h) > max(d_pos, d_att, d_pay) + 1:
            h.popleft()
        last = len(h) - 1
        p, a, y = h[max(0, last - d_pos)], h[max(0, last - d_att)], h[max(0, last - d_pay)]
        return Measurement(p.t_pos_us, a.t_att_us, y.t_pay_us, p.pos, p.vel, a.euler, a.q, a.rates, a.accel, a.gyro,
                           a.mag, y.payload, y.payload_rate)


class StateMessages:
    """The state-set messages, built once and refilled from each measurement (the streams send these objects).

    `by_stream` maps each state stream key (slungload.io.schema.STATE_STREAMS) to the messages it sends: the
    payload stream is PAYLOAD_R then PAYLOAD in a 3D world (PAYLOAD last: it completes the set), PAYLOAD in the
    plane, and absent without the payload sensor.
    """

    def __init__(self, is_3d: bool = False, payload_sensor: bool = True):
        m = mavlink
        self.local_position_ned = m.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.attitude = m.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.attitude_quaternion = m.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                                          [0.0] * 4)
        self.highres_imu = m.MAVLink_highres_imu_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                         SEA_LEVEL_HPA, 0.0, 0.0, 20.0, IMU_UPDATED, 0)
        self.payload = m.MAVLink_debug_vect_message(PAYLOAD_NAME.encode(), 0, 0.0, 0.0, math.nan)
        self.payload_rate = m.MAVLink_debug_vect_message(PAYLOAD_RATE_NAME.encode(), 0, 0.0, 0.0, math.nan)
        self.by_stream = {"local_position_ned": (self.local_position_ned,), "attitude": (self.attitude,),
                          "attitude_quaternion": (self.attitude_quaternion,), "highres_imu": (self.highres_imu,)}
        if payload_sensor:
            self.by_stream["payload"] = (self.payload_rate, self.payload) if is_3d else (self.payload,)

    def fill(self, meas: Measurement) -> None:
        """Refill the messages; each time field is its source's sample time (PX4: the estimator's timestamp)."""
        t_att_us = meas.t_att_us
        t_att_ms = t_att_us // 1000
        m = self.local_position_ned
        m.time_boot_ms = meas.t_pos_us // 1000
        (m.x, m.y, m.z), (m.vx, m.vy, m.vz) = meas.pos, meas.vel
        m = self.attitude
        m.time_boot_ms = t_att_ms
        (m.roll, m.pitch, m.yaw), (m.rollspeed, m.pitchspeed, m.yawspeed) = meas.euler, meas.rates
        m = self.attitude_quaternion
        m.time_boot_ms = t_att_ms
        (m.q1, m.q2, m.q3, m.q4), (m.rollspeed, m.pitchspeed, m.yawspeed) = meas.q, meas.rates
        m = self.highres_imu
        m.time_usec = t_att_us
        m.xacc, m.yacc, m.zacc = meas.accel
        m.xgyro, m.ygyro, m.zgyro = meas.gyro
        m.xmag, m.ymag, m.zmag = meas.mag
        alt = -meas.pos[2]  # the barometer's altitude is up
        m.pressure_alt = alt
        m.abs_pressure = SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt) ** 5.25588  # standard atmosphere
        m = self.payload
        m.time_usec = meas.t_pay_us
        m.x, m.y, m.z = meas.payload
        if meas.payload_rate is not None:
            m = self.payload_rate
            m.time_usec = meas.t_pay_us
            m.x, m.y = meas.payload_rate


class PayloadSystem:
    """The payload's position as its own MAVLink system, as ArduPilot's SITL slung payload sends it
    (libraries/SITL/SIM_SlungPayload.cpp, `send_report`): at each report ([sitl.payload_position] rate_hz,
    ArduPilot 5 Hz) a HEARTBEAT if a second has passed since the last one (MAV_TYPE_AIRSHIP,
    MAV_AUTOPILOT_INVALID, all else 0), GLOBAL_POSITION_INT of the payload (hdg 0) and an ATTITUDE of zeros, from
    system `system_id`, component MAV_COMP_ID_USER11, with its own sequence numbers; ArduPilot routes them to
    every link.  The position is the vehicle's plus l c (the 3D state's cable vector), its velocity v + l c',
    sampled every period, `delay_s` old (time_boot_ms: the sample time), with white noise `noise` [m] per axis.
    """

    def __init__(self, settings, home, rate_hz: float, l: float, seed: int):
        self.settings = settings
        self.home = home
        self.rate_hz = rate_hz
        self.l = l
        self.seed = seed
        self.mav = mavlink.MAVLink(None, srcSystem=settings.system_id, srcComponent=mavlink.MAV_COMP_ID_USER11)
        self._history: deque = deque()
        self.restart()

    def restart(self) -> None:
        """At the world's start: a report (with a heartbeat) at once, the noise from its seed."""
        self._rng = np.random.default_rng([self.seed, 2])
        self._history.clear()
        self._next_us = None
        self._heartbeat_us = None

    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def frames(self, t_us: int, s3, home_d: float) -> list:
        """The packed frames the payload sends after the step that ended at `t_us` (none when no report is
        due); `s3` the true 3D state, `home_d` home's down coordinate (relative_alt)."""
        cfg = self.settings
        s = np.asarray(s3, dtype=np.float64)
        self._history.append((t_us, s[0:3] + self.l * s[13:16], s[3:6] + self.l * s[16:19]))
        delay = int(round(cfg.delay_s * self.rate_hz))
        while len(self._history) > delay + 1:
            self._history.popleft()
        if self._next_us is not None and t_us < self._next_us:
            return []
        iv = int(round(1e6 / cfg.rate_hz))
        nxt = t_us + iv if self._next_us is None else self._next_us + iv
        self._next_us = nxt if nxt > t_us else t_us + iv
        t_sample, pos, vel = self._history[0]
        if cfg.noise:
            pos = pos + cfg.noise * self._rng.standard_normal(3)
        out = []
        if self._heartbeat_us is None or t_us - self._heartbeat_us >= 1_000_000:
            self._heartbeat_us = t_us
            out.append(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_AIRSHIP, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                         0, 0))
        out.append(global_position(self.home, t_sample // 1000, pos.tolist(), vel.tolist(), home_d, 0.0))
        out.append(mavlink.MAVLink_attitude_message((t_us // 1000) & 0xFFFFFFFF, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        return [self._pack(m) for m in out]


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
    """SYS_STATUS: sensor health, the battery, the link's drop rate and error counts; `link_total(name)` sums a
    link counter.  MAV_SYS_STATUS_PREARM_CHECK is present and enabled, healthy when arming would pass now; the
    GPS (a position) is healthy once the estimator has warmed up."""
    errors = link_total("crc_errors") + link_total("bad_frames")
    rx = link_total("rx_messages") + errors
    drop = min(10000, int(10000 * errors / rx)) if rx else 0
    vc = vehicle.counters
    v = vehicle
    present = SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    health = 0
    if not v.crashed:
        health = SENSORS if v.warmed_up else SENSORS & ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not v.arm_refusal():
            health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
    return mavlink.MAVLink_sys_status_message(
        present, present, health, 100, int(round(v.battery_voltage * 1000)), int(round(v.current_a * 100)),
        int(round(v.battery_remaining * 100)), drop,
        min(errors, 65535), min(vc["setpoints_rejected"], 65535), min(vc["setpoints_ignored_mode"], 65535),
        min(wrong_target, 65535), min(link_total("unknown_messages"), 65535))


def system_time(unix_at_boot_us: int, t_us: int):
    return mavlink.MAVLink_system_time_message(unix_at_boot_us + t_us, (t_us // 1000) & 0xFFFFFFFF)


def autopilot_version(px4: bool):
    return mavlink.MAVLink_autopilot_version_message(
        CAP_PX4 if px4 else CAP_ARDUPILOT, VERSION_PX4 if px4 else VERSION_ARDUPILOT, 0, 0, 0, [0] * 8, [0] * 8,
        [0] * 8, 0, 0, PRODUCT_ID, [0] * 18)


def geodetic(home, n: float, e: float, d: float) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt AMSL [m]) of the local NED position (n, e, d) [m], flat-earth about `home`
    ([sitl.home], the local origin)."""
    return frames.geodetic_from_ned(home.lat, home.lon, home.alt, n, e, d)


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _heading_cdeg(yaw: float) -> int:
    return int(round(math.degrees(yaw) * 100.0)) % 36000


def global_position(home, t_ms: int, pos, vel, home_d: float, yaw: float):
    """GLOBAL_POSITION_INT of the local NED position `pos` [m] and velocity `vel` [m/s] at boot time `t_ms`;
    relative_alt above home, whose down coordinate is `home_d`; hdg the heading `yaw` [rad]."""
    lat, lon, alt = geodetic(home, *pos)
    return mavlink.MAVLink_global_position_int_message(
        t_ms, _e7(lat), _e7(lon), int(round(alt * 1000)), int(round((home_d - pos[2]) * 1000)),
        int(round(vel[0] * 100)), int(round(vel[1] * 100)), int(round(vel[2] * 100)), _heading_cdeg(yaw))


def global_position_int(home, lpos, home_d: float, yaw: float):
    """GLOBAL_POSITION_INT of the measured local position `lpos` (a LOCAL_POSITION_NED, its sample time) and the
    measured heading `yaw` (ATTITUDE's)."""
    return global_position(home, lpos.time_boot_ms, (lpos.x, lpos.y, lpos.z), (lpos.vx, lpos.vy, lpos.vz), home_d,
                           yaw)


def gps_raw_int(home, lpos, fix: bool):
    """GPS_RAW_INT: a 3D fix (12 satellites, HDOP 0.8) at the measured position once the estimator is ready, else
    no fix."""
    lat, lon, alt = geodetic(home, lpos.x, lpos.y, lpos.z)
    speed = math.hypot(lpos.vx, lpos.vy)
    cog = _heading_cdeg(math.atan2(lpos.vy, lpos.vx)) if speed > 0.1 else 0xFFFF
    return mavlink.MAVLink_gps_raw_int_message(
        lpos.time_boot_ms * 1000, mavlink.GPS_FIX_TYPE_3D_FIX if fix else mavlink.GPS_FIX_TYPE_NO_FIX, _e7(lat),
        _e7(lon), int(round(alt * 1000)), 80, 120, int(round(speed * 100)), cog, 12 if fix else 0,
        int(round(alt * 1000)), 300, 500, 100, 0, 0)


def gps_global_origin(home, t_us: int):
    """GPS_GLOBAL_ORIGIN: the local NED frame's geodetic origin ([sitl.home]), as PX4 and ArduPilot send it on
    request: what a client needs to put GLOBAL_POSITION_INT reports (the payload system's) into the local frame."""
    return mavlink.MAVLink_gps_global_origin_message(_e7(home.lat), _e7(home.lon), int(round(home.alt * 1000)),
                                                     t_us)


def home_position(home, vehicle, t_us: int):
    """HOME_POSITION: where the vehicle was armed on the ground (its airborne start: the ground below it)."""
    n, e, d = vehicle.home_ned
    lat, lon, alt = geodetic(home, n, e, d)
    return mavlink.MAVLink_home_position_message(_e7(lat), _e7(lon), int(round(alt * 1000)), n, e, d,
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us)


def extended_sys_state(vehicle):
    """EXTENDED_SYS_STATE: a multicopter (VTOL state MC) and the landed state."""
    v = vehicle
    m = mavlink
    if v.landed or v.crashed:
        landed = m.MAV_LANDED_STATE_ON_GROUND
    elif v.mode.kind == "takeoff" or (v.mode.kind == "guided" and v.guided_sub == "takeoff"):
        landed = m.MAV_LANDED_STATE_TAKEOFF
    elif v.mode.kind == "land" or (v.mode.kind == "rtl" and v.rtl_phase == "land"):
        landed = m.MAV_LANDED_STATE_LANDING
    else:
        landed = m.MAV_LANDED_STATE_IN_AIR
    return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_MC, landed)


def battery_status(vehicle):
    """BATTERY_STATUS of the battery model ([sitl.battery]): cell voltages, current, charge used and left."""
    b = vehicle.settings.battery
    cell_mv = int(round(vehicle.battery_voltage * 1000 / b.cells))
    cells = [cell_mv] * b.cells + [0xFFFF] * (10 - b.cells)
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 0x7FFF, cells,
        int(round(vehicle.current_a * 100)), int(round(vehicle.consumed_mah)), -1,
        int(round(vehicle.battery_remaining * 100)), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK)


def flight_information(vehicle, unix_at_boot_us: int, t_us: int):
    """FLIGHT_INFORMATION: the UTC times [us] of the last arming and lift-off (0: not armed / not flown)."""
    v = vehicle
    armed = unix_at_boot_us + int(round(v.armed_at * 1e6)) if v.armed else 0
    takeoff = unix_at_boot_us + int(round(v.takeoff_at * 1e6)) if v.armed and v.takeoff_at is not None else 0
    return mavlink.MAVLink_flight_information_message((t_us // 1000) & 0xFFFFFFFF, armed, takeoff, 0)
