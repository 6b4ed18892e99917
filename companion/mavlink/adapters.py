"""Setpoint adapters: turn a controller `Command` into the MAVLink setpoint an autopilot accepts.

One adapter per interface (docs/mavlink.md lists which autopilot versions take which):

A controller's output is either torque-level (``OUT_U1``, ``OUT_TAU``: paper, improved, lqr) or
attitude-level (``OUT_U1``, ``OUT_THETA_SP``, ``OUT_Q_SP``: the cascade, which real autopilots' loops
carry, docs/control-design.md).  An adapter is built for one of the two (`attitude_level`):

* ``actuator`` -- SET_ACTUATOR_CONTROL_TARGET group 0, normalized pitch moment and thrust
  (the SITL; PX4 up to v1.13 in OFFBOARD).  Torque-level only.
* ``rates``    -- SET_ATTITUDE_TARGET with body rates + thrust (PX4 of any version in OFFBOARD;
  ArduPilot GUIDED with GUID_OPTIONS bit 3, thrust as thrust).  The autopilot turns a rate
  command into torque with its rate loop ``tau = I_theta w_r (q_cmd - q)``; inverting that
  model, the pitch-rate command that asks for the controller's torque is
  ``thetad_cmd = thetad + tau / (I_theta w_r)``.
* ``attitude`` -- SET_ATTITUDE_TARGET with attitude + rate feedforward + thrust.  With the
  autopilot's cascade ``q_cmd = w_a (theta_cmd - theta) + q_ff``, the rate feedforward is the
  flat reference's pitch rate and the attitude is chosen so the cascade asks for the
  controller's torque.

Attitude-level commands are sent as they are, nothing inverted: ``attitude`` sends the pitch setpoint with
its rate feedforward; ``rates`` closes the attitude loop the autopilot would have closed, ``q_cmd = w_a
(theta_sp - theta) + q_ff`` with the autopilot's own attitude gain ``w_a``.

In the 3D world the cascade's output (`companion.controllers.cascade3d`, OUT3_*) goes out the same two ways
(`SetpointAdapter.target3d`, `build3d`): ``attitude`` sends the attitude setpoint q_sp with its body-rate
feedforward; ``rates`` closes the attitude loop per axis as the autopilot would, on the quaternion error,
``w_cmd = P (.) rotvec(conj(q) (x) q_sp) + w_ff`` with the autopilot's attitude gains P = (roll, pitch, yaw)
(PX4 MC_ROLL_P/MC_PITCH_P/MC_YAW_P, ArduPilot ATC_ANG_RLL_P/PIT_P/YAW_P: `ATTITUDE_GAIN_PARAMS_3D`).  The
error is the rotation vector (ArduPilot's; PX4's 2 sign(w) (x, y, z) equals it to second order), so in the
plane the pitch rate is the planar ``w_a (theta_sp - theta) + q_ff`` exactly.

Every adapter refuses to build a setpoint from non-finite or out-of-range values
(`SetpointError`): the loop then sends nothing rather than something wrong
(ArduCopter 4.7.0 treats a NaN thrust as zero: the vehicle falls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload import frames
from slungload.io.dialect import mavlink
from slungload.contract import ACTUATOR_GROUP, CH_PITCH, CH_THROTTLE, Normalization

from companion.controllers.base import OUT_Q_SP, OUT_TAU, OUT_THETA_SP, OUT_U1
from companion.controllers.cascade3d import OUT3_Q_SP, OUT3_RATE_FF, OUT3_U1

# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK).
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
IGNORE_THROTTLE, IGNORE_ATTITUDE = 64, 128
MAX_RATE = 10.0  # rad/s: beyond this a rate command is a bug, not a manoeuvre
MAX_TILT = math.radians(60.0)
# The autopilots' attitude P gains (roll, pitch, yaw) [1/s], which the 3D rates adapter closes the loop with.
ATTITUDE_GAIN_PARAMS_3D = {"px4": ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P"),
                           "ardupilot": ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P")}


class SetpointError(ValueError):
    """A setpoint that must not be sent (non-finite or out of range)."""


@dataclass(frozen=True)
class InnerLoopModel:
    """The autopilot's attitude/rate loops as the adapters model them."""

    I_theta: float  # pitch inertia [kg m^2]
    rate_bandwidth: float  # w_r [rad/s]: tau = I_theta w_r (q_cmd - q)
    attitude_bandwidth: float  # w_a [rad/s]: q_cmd = w_a (theta_cmd - theta) + q_ff
    attitude_gains: tuple[float, float, float] | None = None  # 3D: (roll, pitch, yaw) P [1/s] (rates adapter)


@dataclass(frozen=True)
class AttitudeTarget:
    """The fields of a 3D SET_ATTITUDE_TARGET: attitude (w, x, y, z), body FRD to NED; FRD body rates [rad/s];
    normalized thrust; which of them the autopilot ignores."""

    q: tuple[float, float, float, float]
    body_roll_rate: float
    body_pitch_rate: float
    body_yaw_rate: float
    thrust: float
    type_mask: int


def attitude_error(q, q_sp) -> np.ndarray:
    """The rotation vector (FRD, [rad]) that turns the attitude `q` into `q_sp`, the shorter way round:
    of the body-frame error conj(q) (x) q_sp."""
    e = frames.quaternion_multiply(np.asarray(q, dtype=np.float64) * (1.0, -1.0, -1.0, -1.0), q_sp)
    if e[0] < 0.0:
        e = -e
    v = e[1:4]
    n = float(np.linalg.norm(v))
    return 2.0 * math.atan2(n, e[0]) / n * v if n > 0.0 else np.zeros(3)


def _check(name: str, value: float, lo: float, hi: float) -> float:
    if not math.isfinite(value):
        raise SetpointError(f"{name} is not finite ({value})")
    if not lo <= value <= hi:
        raise SetpointError(f"{name} = {value:.6g} outside [{lo:.6g}, {hi:.6g}]")
    return value


class SetpointAdapter:
    name = "adapter"
    carries_attitude = True  # can send attitude-level commands

    def __init__(self, mav, target_system: int, target_component: int, norm: Normalization,
                 inner: InnerLoopModel | None = None, attitude_level: bool = False,
                 controller_u1_max: float | None = None):
        self.mav = mav  # a pymavlink MAVLink instance (encoder)
        self.target_system = target_system
        self.target_component = target_component
        self.norm = norm
        self.inner = inner
        self.attitude_level = attitude_level
        self.controller_u1_max = controller_u1_max if controller_u1_max is not None else norm.u1_max
        self.thrust_saturated = 0  # setpoints whose thrust was beyond the autopilot's full scale
        if attitude_level and not self.carries_attitude:
            raise ValueError(f"the {self.name} setpoint carries torque, not an attitude")

    def build(self, t_boot_ms: int, out, state, thetad_ff: float = 0.0):
        """The setpoint message for the controller output `out` (OUT_* layout) at `state` (paper frame)."""
        if self.attitude_level:
            return self.build_attitude(t_boot_ms, float(out[OUT_U1]), float(out[OUT_THETA_SP]),
                                       float(out[OUT_Q_SP]), state)
        return self.build_torque(t_boot_ms, float(out[OUT_U1]), float(out[OUT_TAU]), state, thetad_ff)

    def build_torque(self, t_boot_ms: int, u1: float, tau: float, state, thetad_ff: float = 0.0):
        """Thrust `u1` [N] and torque `tau` [N m]; `thetad_ff` the reference's pitch rate [rad/s]."""
        raise NotImplementedError

    def build_attitude(self, t_boot_ms: int, u1: float, theta_sp: float, q_ff: float, state):
        """Thrust `u1` [N], pitch setpoint `theta_sp` [rad] and its rate feedforward `q_ff` [rad/s]."""
        raise NotImplementedError

    def target3d(self, out3, s3) -> AttitudeTarget:
        """The SET_ATTITUDE_TARGET fields of the 3D cascade's output `out3` (OUT3_*) at the 3D state `s3`."""
        raise ValueError(f"the {self.name} setpoint carries torque, not an attitude")

    def build3d(self, t_boot_ms: int, out3, s3):
        """The SET_ATTITUDE_TARGET message of `target3d`."""
        return self.encode3d(t_boot_ms, self.target3d(out3, s3))

    def encode3d(self, t_boot_ms: int, f: AttitudeTarget):
        """The SET_ATTITUDE_TARGET message of the fields `f`."""
        return self.mav.set_attitude_target_encode(int(t_boot_ms), self.target_system, self.target_component,
                                                   f.type_mask, list(f.q), f.body_roll_rate, f.body_pitch_rate,
                                                   f.body_yaw_rate, f.thrust)

    def _setpoint3d(self, out3) -> tuple[np.ndarray, np.ndarray]:
        """(q_sp, body-rate feedforward) of `out3`, checked: finite, q_sp within MAX_TILT, rates within MAX_RATE."""
        q_sp = np.asarray(out3[OUT3_Q_SP:OUT3_Q_SP + 4], dtype=np.float64)
        w_ff = np.asarray(out3[OUT3_RATE_FF:OUT3_RATE_FF + 3], dtype=np.float64)
        if not np.all(np.isfinite(q_sp)):
            raise SetpointError(f"attitude setpoint is not finite ({q_sp})")
        _check("attitude setpoint tilt", math.acos(min(1.0, -frames.thrust_direction(*q_sp)[2])), 0.0, MAX_TILT)
        for axis, w in zip(("roll", "pitch", "yaw"), w_ff):
            _check(f"{axis} rate feedforward", float(w), -MAX_RATE, MAX_RATE)
        return q_sp, w_ff

    def _throttle(self, u1: float) -> float:
        # The controller's thrust limit is its model's; the autopilot's full scale (its hover throttle through
        # its thrust curve) may be lower: there the command saturates, as the autopilot's own would.
        _check("thrust u1", u1, 0.0, max(self.controller_u1_max, self.norm.u1_max) * (1 + 1e-9))
        if u1 > self.norm.u1_max:
            self.thrust_saturated += 1
            u1 = self.norm.u1_max
        return _check("normalized thrust", self.norm.throttle(u1), 0.0, 1.0)


class ActuatorAdapter(SetpointAdapter):
    name = "actuator"
    carries_attitude = False

    def build_torque(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
        _check("torque tau", tau, -self.norm.tau_max * (1 + 1e-9), self.norm.tau_max * (1 + 1e-9))
        controls = [0.0] * 8
        controls[CH_PITCH] = _check("pitch control", self.norm.pitch_control(tau), -1.0, 1.0)
        controls[CH_THROTTLE] = self._throttle(u1)
        return mavlink.MAVLink_set_actuator_control_target_message(int(t_boot_ms) * 1000, ACTUATOR_GROUP,
                                                                   self.target_system, self.target_component,
                                                                   controls)


class RatesAdapter(SetpointAdapter):
    name = "rates"

    def pitch_rate_command(self, tau: float, thetad: float) -> float:
        """Paper-frame pitch-rate command that makes the modelled rate loop produce `tau`."""
        return thetad + tau / (self.inner.I_theta * self.inner.rate_bandwidth)

    def build_torque(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
        _check("torque tau", tau, -1e3, 1e3)
        return self._rate(t_boot_ms, u1, self.pitch_rate_command(tau, float(state[5])))

    def build_attitude(self, t_boot_ms, u1, theta_sp, q_ff, state):
        _check("pitch setpoint", theta_sp, -MAX_TILT, MAX_TILT)
        _check("rate feedforward", q_ff, -MAX_RATE, MAX_RATE)
        return self._rate(t_boot_ms, u1, self.inner.attitude_bandwidth * (theta_sp - float(state[4])) + q_ff)

    def _rate(self, t_boot_ms, u1, thd_cmd):
        q = frames.body_rate_from_thetad(_check("pitch rate command", thd_cmd, -MAX_RATE, MAX_RATE))
        return self.mav.set_attitude_target_encode(int(t_boot_ms), self.target_system, self.target_component,
                                                   IGNORE_ATTITUDE, [1.0, 0.0, 0.0, 0.0], 0.0, q, 0.0,
                                                   self._throttle(u1))


    def target3d(self, out3, s3):
        q_sp, w_ff = self._setpoint3d(out3)
        gains = self.inner.attitude_gains if self.inner is not None else None
        if gains is None:
            raise ValueError("the 3D rates setpoint needs the autopilot's attitude gains "
                             "(InnerLoopModel.attitude_gains)")
        w = np.asarray(gains, dtype=np.float64) * attitude_error(s3[6:10], q_sp) + w_ff
        p, q, r = (_check(f"{axis} rate command", float(v), -MAX_RATE, MAX_RATE)
                   for axis, v in zip(("roll", "pitch", "yaw"), w))
        return AttitudeTarget((1.0, 0.0, 0.0, 0.0), p, q, r, self._throttle(float(out3[OUT3_U1])), IGNORE_ATTITUDE)


class AttitudeAdapter(SetpointAdapter):
    name = "attitude"

    def target3d(self, out3, s3):
        q_sp, w_ff = self._setpoint3d(out3)
        return AttitudeTarget(tuple(float(v) for v in q_sp), *(float(v) for v in w_ff),
                              self._throttle(float(out3[OUT3_U1])), 0)

    def attitude_command(self, tau: float, theta: float, thetad: float, thetad_ff: float) -> float:
        """Paper-frame pitch command: with rate feedforward `thetad_ff`, the cascade asks for `tau`."""
        q_needed = thetad + tau / (self.inner.I_theta * self.inner.rate_bandwidth)
        return theta + (q_needed - thetad_ff) / self.inner.attitude_bandwidth

    def build_torque(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
        _check("torque tau", tau, -1e3, 1e3)
        th_cmd = self.attitude_command(tau, float(state[4]), float(state[5]), thetad_ff)
        return self.build_attitude(t_boot_ms, u1, th_cmd, thetad_ff, state)

    def build_attitude(self, t_boot_ms, u1, theta_sp, q_ff, state):
        _check("rate feedforward", q_ff, -MAX_RATE, MAX_RATE)
        q = frames.quaternion_from_pitch(frames.pitch_from_theta(_check("pitch command", theta_sp, -MAX_TILT,
                                                                        MAX_TILT)))
        return self.mav.set_attitude_target_encode(int(t_boot_ms), self.target_system, self.target_component, 0,
                                                   list(q), 0.0, frames.body_rate_from_thetad(q_ff), 0.0,
                                                   self._throttle(u1))


ADAPTERS = {a.name: a for a in (ActuatorAdapter, RatesAdapter, AttitudeAdapter)}
