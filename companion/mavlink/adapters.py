"""Setpoint adapters: turn a controller `Command` into the MAVLink setpoint an autopilot accepts.

One adapter per interface (docs/mavlink.md lists which autopilot versions take which):

* ``actuator`` -- SET_ACTUATOR_CONTROL_TARGET group 0, normalized pitch moment and thrust
  (the SITL; PX4 up to v1.13 in OFFBOARD).
* ``rates``    -- SET_ATTITUDE_TARGET with body rates + thrust (PX4 of any version in OFFBOARD;
  ArduPilot GUIDED with GUID_OPTIONS bit 3, thrust as thrust).  The autopilot turns a rate
  command into torque with its rate loop ``tau = I_theta w_r (q_cmd - q)``; inverting that
  model, the pitch-rate command that asks for the controller's torque is
  ``thetad_cmd = thetad + tau / (I_theta w_r)``.
* ``attitude`` -- SET_ATTITUDE_TARGET with attitude + rate feedforward + thrust.  With the
  autopilot's cascade ``q_cmd = w_a (theta_cmd - theta) + q_ff``, the rate feedforward is the
  flat reference's pitch rate and the attitude is chosen so the cascade asks for the
  controller's torque.

Every adapter refuses to build a setpoint from non-finite or out-of-range values
(`SetpointError`): the loop then sends nothing rather than something wrong
(ArduCopter 4.7.0 treats a NaN thrust as zero: the vehicle falls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from slungload import frames
from slungload.io.dialect import mavlink
from slungload.contract import ACTUATOR_GROUP, CH_PITCH, CH_THROTTLE, Normalization

# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK).
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
IGNORE_THROTTLE, IGNORE_ATTITUDE = 64, 128
MAX_RATE = 10.0  # rad/s: beyond this a rate command is a bug, not a manoeuvre
MAX_TILT = math.radians(60.0)


class SetpointError(ValueError):
    """A setpoint that must not be sent (non-finite or out of range)."""


@dataclass(frozen=True)
class InnerLoopModel:
    """The autopilot's attitude/rate loops as the adapters model them."""

    I_theta: float  # pitch inertia [kg m^2]
    rate_bandwidth: float  # w_r [rad/s]: tau = I_theta w_r (q_cmd - q)
    attitude_bandwidth: float  # w_a [rad/s]: q_cmd = w_a (theta_cmd - theta) + q_ff


def _check(name: str, value: float, lo: float, hi: float) -> float:
    if not math.isfinite(value):
        raise SetpointError(f"{name} is not finite ({value})")
    if not lo <= value <= hi:
        raise SetpointError(f"{name} = {value:.6g} outside [{lo:.6g}, {hi:.6g}]")
    return value


class SetpointAdapter:
    name = "adapter"

    def __init__(self, mav, target_system: int, target_component: int, norm: Normalization,
                 inner: InnerLoopModel | None = None):
        self.mav = mav  # a pymavlink MAVLink instance (encoder)
        self.target_system = target_system
        self.target_component = target_component
        self.norm = norm
        self.inner = inner

    def build(self, t_boot_ms: int, u1: float, tau: float, state, thetad_ff: float = 0.0):
        """The setpoint message for thrust `u1` [N] and torque `tau` [N m] at `state` (paper frame)."""
        raise NotImplementedError

    def _throttle(self, u1: float) -> float:
        _check("thrust u1", u1, 0.0, self.norm.u1_max * (1 + 1e-9))
        return _check("normalized thrust", self.norm.throttle(u1), 0.0, 1.0)


class ActuatorAdapter(SetpointAdapter):
    name = "actuator"

    def build(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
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

    def build(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
        _check("torque tau", tau, -1e3, 1e3)
        thd_cmd = _check("pitch rate command", self.pitch_rate_command(tau, float(state[5])), -MAX_RATE, MAX_RATE)
        q = frames.body_rate_from_thetad(thd_cmd)
        mask = IGNORE_ATTITUDE
        return self.mav.set_attitude_target_encode(int(t_boot_ms), self.target_system, self.target_component, mask,
                                                   [1.0, 0.0, 0.0, 0.0], 0.0, q, 0.0, self._throttle(u1))


class AttitudeAdapter(SetpointAdapter):
    name = "attitude"

    def attitude_command(self, tau: float, theta: float, thetad: float, thetad_ff: float) -> float:
        """Paper-frame pitch command: with rate feedforward `thetad_ff`, the cascade asks for `tau`."""
        q_needed = thetad + tau / (self.inner.I_theta * self.inner.rate_bandwidth)
        return theta + (q_needed - thetad_ff) / self.inner.attitude_bandwidth

    def build(self, t_boot_ms, u1, tau, state, thetad_ff=0.0):
        _check("torque tau", tau, -1e3, 1e3)
        _check("rate feedforward", thetad_ff, -MAX_RATE, MAX_RATE)
        th_cmd = _check("pitch command", self.attitude_command(tau, float(state[4]), float(state[5]), thetad_ff),
                        -MAX_TILT, MAX_TILT)
        q = frames.quaternion_from_pitch(frames.pitch_from_theta(th_cmd))
        return self.mav.set_attitude_target_encode(int(t_boot_ms), self.target_system, self.target_component, 0,
                                                   list(q), 0.0, frames.body_rate_from_thetad(thetad_ff), 0.0,
                                                   self._throttle(u1))


ADAPTERS = {a.name: a for a in (ActuatorAdapter, RatesAdapter, AttitudeAdapter)}
