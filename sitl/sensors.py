"""The SITL's sensor model: from the vehicle's true state to what each MAVLink message reports.  No I/O.

`Sensors` samples the paper-frame state after each step into a `Measurement`
(noise from ``[sitl.noise]``, then each source's latency: position, attitude,
payload);
`StateMessages` writes a measurement into the five state-set messages, every
sign flip through `slungload.frames`.  The status messages (HEARTBEAT,
SYS_STATUS, SYSTEM_TIME, AUTOPILOT_VERSION) and the status a standard client needs
(GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION, EXTENDED_SYS_STATE,
BATTERY_STATUS, FLIGHT_INFORMATION) are built by the functions at the end
from the vehicle, the measured local position and the autopilot's counters.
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
EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, the flat-earth map's scale
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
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
    lat = home.lat + math.degrees(n / EARTH_RADIUS_M)
    lon = home.lon + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home.lat))))
    return lat, lon, home.alt - d


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _heading_cdeg(yaw: float) -> int:
    return int(round(math.degrees(yaw) * 100.0)) % 36000


def global_position_int(home, lpos, home_d: float, yaw: float):
    """GLOBAL_POSITION_INT of the measured local position `lpos` (a LOCAL_POSITION_NED, its sample time);
    relative_alt above home, whose down coordinate is `home_d`."""
    lat, lon, alt = geodetic(home, lpos.x, lpos.y, lpos.z)
    return mavlink.MAVLink_global_position_int_message(
        lpos.time_boot_ms, _e7(lat), _e7(lon), int(round(alt * 1000)), int(round((home_d - lpos.z) * 1000)),
        int(round(lpos.vx * 100)), int(round(lpos.vy * 100)), int(round(lpos.vz * 100)), _heading_cdeg(yaw))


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
