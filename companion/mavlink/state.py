"""Fuse the paper-frame state from MAVLink messages that come at their own rates, and say when to step.

Sources (the SITL's documented contract, docs/mavlink.md):

* position:  LOCAL_POSITION_NED (x, vx, z, vz)
* attitude:  ATTITUDE (pitch, pitchspeed) or ATTITUDE_QUATERNION (q, pitchspeed)
* payload:   DEBUG_VECT named "PAYLOAD" (cable angle, rate) from a cable sensor, or (`swing` set,
             `[estimator] swing = "imu"`) the swing estimated from HIGHRES_IMU's specific force and the
             attitude (companion/estimation/swing.py): no real autopilot reports a cable angle

In a 3D world (`world3d`) the same sources carry the whole state and `take` fuses the 19-vector of
`slungload.plant3d`: position LOCAL_POSITION_NED (x, y, z, vx, vy, vz); attitude ATTITUDE_QUATERNION (q, body
rates) or ATTITUDE (Euler angles, body rates); payload DEBUG_VECT "PAYLOAD" (asin of the cable vector's north and
east components) with "PAYLOAD_R" (their rates), the contract of slungload/contract.py, or the 3D swing estimator,
which also fuses the payload's own position reports when a payload system sends them (GLOBAL_POSITION_INT from
`[estimator] payload_system_id`, as ArduPilot's SITL slung payload does), put in the local frame through the
autopilot's GPS_GLOBAL_ORIGIN and taken relative to the vehicle's position at the report's time.

Each source keeps its newest sample with its autopilot timestamp [s] and the local receive time (monotonic).
Real autopilots stream them at different rates and phases (PX4: position from the EKF at 30-100 Hz, attitude
up to 250 Hz), so nothing here waits for samples that share a timestamp: the state is *fused* from the
newest sample of each source, each carried to the newest sample's time along its own rates
(``x + vx age``, ``theta + thetad age``, ``alpha + alphad age``), and every step reports the age of each.

When to step: in lockstep on each new SYSTEM_TIME (`has_new_step`), the SITL's clock that ends every one of
its steps (its one setpoint per period is the answer); in real time on the companion's own clock, once per
control period (`companion.mavlink.session`), at the autopilot's time then (TIMESYNC): a link's jitter
bunches samples, and a loop run per sample would run late, or twice, or not at all.  A state is *complete* when every source has a finite sample; *fresh* when no source is older than
the allowed age (receive time, real time).  The loop never commands on a stale, incomplete or non-finite
state.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from slungload import frames
from slungload.contract import PAYLOAD_NAME, PAYLOAD_RATE_NAME

SOURCES = ("position", "attitude", "payload")
# A sample at most this much older than the one its source holds came late (overtaken on a link that reorders,
# as UDP may): dropped, as the newest is kept.  Older still, it is taken and the watchdog judges the clock.
LATE_MAX_S = 0.5
# The vehicle's positions kept to take a payload report against (LOCAL_POSITION_NED at 30-100 Hz: 0.6-2 s), and
# how far from the report's time the nearest may be.
POSITION_HISTORY = 64
POSITION_MATCH_S = 0.1


@dataclass
class Sample:
    values: tuple  # source-specific, MAVLink frame
    t_ap: float  # autopilot time [s]
    t_rx: float  # local receive time (monotonic) [s]


@dataclass
class StateAssembler:
    """Feed it every message (`on_message`); when `has_new_step`, `take` the fused state."""

    max_age_s: float = 0.2  # a source older than this (receive time) is stale in real time
    lockstep: bool = False  # step on the SITL's SYSTEM_TIME clock (lockstep) or when told (`take` at a time)
    samples: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=lambda: {"nonfinite": 0, "quaternion": 0, "late": 0})
    tick: Sample | None = None  # lockstep: the newest SYSTEM_TIME (its time is the autopilot's now)
    swing: object = None  # a companion.estimation.swing.SwingEstimator: the payload from the IMU, not a sensor
    swing_estimate: object = None  # its newest SwingEstimate
    world3d: bool = False  # fuse the 3D state (19-vector, NED) instead of the paper-frame one
    _used_t: float = -math.inf
    _payload_rates: tuple = (math.nan, math.nan, -math.inf)  # 3D: the newest PAYLOAD_R (rate n, rate e, time)
    thrust: float = math.nan  # 3D: the thrust last commanded [N], the swing estimator's input (NaN: unknown)
    # 3D payload position reports: the local origin (lat, lon [deg], alt AMSL [m]) from GPS_GLOBAL_ORIGIN, the
    # vehicle's recent positions to take them against, and what became of the reports.
    origin: tuple | None = None
    _positions: deque = field(default_factory=lambda: deque(maxlen=POSITION_HISTORY))
    payload_reports: dict = field(default_factory=lambda: {"fused": 0, "dropped": 0})

    def on_message(self, msg, t_rx: float) -> str | None:
        """Take a message if it is a state source (or the lockstep clock); return the source name it updated."""
        mtype = msg.get_type()
        if mtype == "SYSTEM_TIME":
            self.tick = Sample((), msg.time_boot_ms * 1e-3, t_rx)
            return None
        if mtype == "GPS_GLOBAL_ORIGIN":
            origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            if abs(origin[0]) <= 90.0 and abs(origin[1]) <= 180.0 and math.isfinite(origin[2]):
                self.origin = origin
            return None
        if mtype == "HIGHRES_IMU" and self.swing is not None:
            if self._late("payload", msg.time_usec * 1e-6):
                return None
            return self._swing3d_from_imu(msg, t_rx) if self.world3d else self._swing_from_imu(msg, t_rx)
        got = self._sample3d(msg, mtype) if self.world3d else self._sample(msg, mtype)
        if got is None:
            return None
        src, vals, t_ap = got
        if not all(math.isfinite(v) for v in vals):
            self.rejected["nonfinite"] += 1
            return None
        if self._late(src, t_ap):
            return None
        self.samples[src] = Sample(vals, t_ap, t_rx)
        return src

    def _sample(self, msg, mtype: str) -> tuple | None:
        """(source, values, autopilot time) of a planar state message, or None."""
        if mtype == "LOCAL_POSITION_NED":
            return "position", (msg.x, msg.vx, msg.z, msg.vz), msg.time_boot_ms * 1e-3
        if mtype == "ATTITUDE":
            return "attitude", (msg.pitch, msg.pitchspeed), msg.time_boot_ms * 1e-3
        if mtype == "ATTITUDE_QUATERNION":
            try:
                pitch = frames.pitch_from_quaternion((msg.q1, msg.q2, msg.q3, msg.q4))
            except ValueError:
                self.rejected["quaternion"] += 1
                return None
            return "attitude", (pitch, msg.pitchspeed), msg.time_boot_ms * 1e-3
        if mtype == "DEBUG_VECT" and _name(msg.name) == PAYLOAD_NAME and self.swing is None:
            return "payload", (msg.x, msg.y), msg.time_usec * 1e-6
        return None

    def _sample3d(self, msg, mtype: str) -> tuple | None:
        """(source, values, autopilot time) of a 3D state message, or None."""
        if mtype == "LOCAL_POSITION_NED":
            t_ap = msg.time_boot_ms * 1e-3
            if self.swing is not None and all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz)):
                self.swing.fuse_velocity(t_ap, (msg.vx, msg.vy, msg.vz))  # the IMU's bias shows in the velocity
                if self.origin is not None:
                    self._positions.append((t_ap, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
            return "position", (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz), t_ap
        if mtype == "ATTITUDE_QUATERNION" or mtype == "ATTITUDE":
            if mtype == "ATTITUDE":
                q = frames.quaternion_from_euler(msg.roll, msg.pitch, msg.yaw)
            else:
                q = (msg.q1, msg.q2, msg.q3, msg.q4)
                n = math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan
                if not abs(n - 1.0) < 0.1:
                    self.rejected["quaternion"] += 1
                    return None
                q = tuple(v / n for v in q)
            return "attitude", (*q, msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_boot_ms * 1e-3
        if mtype == "DEBUG_VECT":
            name = _name(msg.name)
            t_ap = msg.time_usec * 1e-6
            if name == PAYLOAD_RATE_NAME:
                if math.isfinite(msg.x) and math.isfinite(msg.y):
                    self._payload_rates = (msg.x, msg.y, t_ap)
                else:
                    self.rejected["nonfinite"] += 1
                return None
            rn, re, t_r = self._payload_rates
            # The rates come in their own message of the same sample time: until they have, an angle is no sample.
            if name != PAYLOAD_NAME or t_r != t_ap:
                return None
            if self.swing is not None:  # a cable sensor besides the estimator: fused into it
                if math.isfinite(msg.x) and math.isfinite(msg.y):
                    self.swing.fuse_angles(t_ap, msg.x, msg.y, rn, re)
                return None
            return "payload", (msg.x, msg.y, rn, re), t_ap
        return None

    def _swing3d_from_imu(self, msg, t_rx: float) -> str | None:
        """The payload sample of the 3D swing estimator (companion/estimation/swing3d.py), updated with an IMU
        sample, the attitude carried to its time, and the thrust last commanded."""
        att = self.samples.get("attitude")
        f = (msg.xacc, msg.yacc, msg.zacc)
        if att is None or not all(math.isfinite(v) for v in f):
            if att is not None:
                self.rejected["nonfinite"] += 1
            return None
        t = msg.time_usec * 1e-6
        q = frames.quaternion_advanced(att.values[:4], att.values[4:7], t - att.t_ap)
        self.swing.update(t, q, f, self.thrust)
        e = self.swing_estimate = self.swing.estimate()
        self.samples["payload"] = Sample((e.alpha_n, e.alpha_e, e.alphad_n, e.alphad_e), t, t_rx)
        return "payload"

    def on_payload_position(self, msg) -> bool:
        """A payload system's GLOBAL_POSITION_INT: its position relative to the vehicle's at the report's time,
        fused into the 3D swing estimator; False (counted as dropped) without an estimator, the local origin,
        a vehicle position within POSITION_MATCH_S of it, or a finite position."""
        r = self._payload_offset(msg)
        ok = r is not None and self.swing.fuse_payload_position(msg.time_boot_ms * 1e-3, r)
        self.payload_reports["fused" if ok else "dropped"] += 1
        return ok

    def _payload_offset(self, msg) -> tuple | None:
        if self.swing is None or not self.world3d or self.origin is None or not self._positions:
            return None
        t = msg.time_boot_ms * 1e-3
        near = min(self._positions, key=lambda p: abs(p[0] - t))
        dt = t - near[0]
        if abs(dt) > POSITION_MATCH_S:
            return None
        pay = frames.ned_from_geodetic(*self.origin, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        r = tuple(pay[i] - (near[1 + i] + near[4 + i] * dt) for i in range(3))
        return r if all(math.isfinite(v) for v in r) else None

    def _late(self, src: str, t_ap: float) -> bool:
        """A sample of `src` at `t_ap` came after a newer one (`LATE_MAX_S`): counted, to be dropped."""
        held = self.samples.get(src)
        if held is not None and 0.0 < held.t_ap - t_ap <= LATE_MAX_S:
            self.rejected["late"] += 1
            return True
        return False

    def _swing_from_imu(self, msg, t_rx: float) -> str | None:
        """The payload sample of the swing estimator, updated with an IMU sample (paper frame inside)."""
        att = self.samples.get("attitude")
        f = (msg.xacc, msg.zacc)
        if att is None or not all(math.isfinite(v) for v in f):
            if att is not None:
                self.rejected["nonfinite"] += 1
            return None
        t = msg.time_usec * 1e-6
        pitch = att.values[0] + att.values[1] * (t - att.t_ap)  # the attitude carried to the IMU's time
        e = self.swing.update(t, frames.theta_from_pitch(pitch), msg.xacc, -msg.zacc)  # FRD z down: thrust axis up
        self.swing_estimate = e
        self.samples["payload"] = Sample((frames.payload_angle_from_alpha(e.alpha),
                                          frames.payload_angle_from_alpha(e.alphad)), t, t_rx)
        return "payload"

    def vertical(self) -> tuple[float, float] | None:
        """(down [m], down velocity [m/s]) of the newest position sample (LOCAL_POSITION_NED), or None."""
        pos = self.samples.get("position")
        if pos is None:
            return None
        v = pos.values
        return (v[2], v[5]) if self.world3d else (v[2], v[3])

    def complete(self) -> bool:
        return all(s in self.samples for s in SOURCES)

    def stale_sources(self, now: float) -> list[str]:
        """Sources missing or older than `max_age_s` at local time `now`."""
        return [s for s in SOURCES if s not in self.samples or now - self.samples[s].t_rx > self.max_age_s]

    def has_new_step(self) -> bool:
        """Lockstep: a tick newer than the last one used (at 1 ms, the resolution of time_boot_ms)."""
        return self.tick is not None and self.tick.t_ap > self._used_t + 0.5e-3

    def take(self, t_ap: float | None = None, t_rx: float | None = None) -> tuple[float, float, np.ndarray | None,
                                                                             tuple]:
        """(step time, its receive time, fused state or None if incomplete, ages); in lockstep marks the tick
        used, in real time the step is at autopilot time `t_ap`, local time `t_rx`.

        The state is at the newest sample's time ``t_f``; `ages` are (t_f, age of position, attitude,
        payload at the step time) [s].
        """
        ev = self.tick if self.lockstep else Sample((), t_ap, t_rx)
        self._used_t = ev.t_ap
        if not self.complete():
            return ev.t_ap, ev.t_rx, None, ()
        if self.world3d:
            return self._take3d(ev)
        pos = self.samples["position"]
        att = self.samples["attitude"]
        pay = self.samples["payload"]
        t_f = max(pos.t_ap, att.t_ap, pay.t_ap)
        # Each source carried to t_f along its own rate; exact (no arithmetic) for a sample taken at t_f.
        x, vx, zd, vz = pos.values
        dp = t_f - pos.t_ap
        if dp:
            x, zd = x + vx * dp, zd + vz * dp
        pitch, pitch_rate = att.values
        da = t_f - att.t_ap
        if da:
            pitch = pitch + pitch_rate * da
        ang, rate = pay.values
        dl = t_f - pay.t_ap
        if dl:
            ang = ang + rate * dl
        state = frames.state_from_mavlink(x, vx, zd, vz, pitch, pitch_rate, ang, rate)
        ages = (t_f, ev.t_ap - pos.t_ap, ev.t_ap - att.t_ap, ev.t_ap - pay.t_ap)
        return ev.t_ap, ev.t_rx, state, ages


    def _take3d(self, ev: Sample) -> tuple:
        pos = self.samples["position"]
        att = self.samples["attitude"]
        pay = self.samples["payload"]
        t_f = max(pos.t_ap, att.t_ap, pay.t_ap)
        x, y, z, vx, vy, vz = pos.values
        dp = t_f - pos.t_ap
        if dp:
            x, y, z = x + vx * dp, y + vy * dp, z + vz * dp
        qw, qx, qy, qz, wx, wy, wz = att.values
        da = t_f - att.t_ap
        if da:
            qw, qx, qy, qz = frames.quaternion_advanced((qw, qx, qy, qz), (wx, wy, wz), da)
        an, ae, rn, re = pay.values
        dl = t_f - pay.t_ap
        if dl:
            an, ae = an + rn * dl, ae + re * dl
        c, cd = frames.cable_from_angles(an, ae, rn, re)
        state = np.array([x, y, z, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, *c, *cd])
        ages = (t_f, ev.t_ap - pos.t_ap, ev.t_ap - att.t_ap, ev.t_ap - pay.t_ap)
        return ev.t_ap, ev.t_rx, state, ages


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00")
