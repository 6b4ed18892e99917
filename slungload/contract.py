"""The MAVLink contract between the companion and an autopilot (the SITL or a real one).

Documented in docs/mavlink.md.  Two parts:

* **Payload angle.**  No standard message carries a slung-load angle.  The
  vehicle (SITL, or a real payload-angle sensor) sends ``DEBUG_VECT``
  ``name = "PAYLOAD"``, ``time_usec`` the sample time, ``z`` the cable
  tension [N] or NaN when unknown, and, by the world:

  - planar: ``x`` the cable angle [rad] (rotation of the cable from +Down
    about +East, NED: positive when the payload is toward +North), ``y`` its
    rate [rad/s];
  - 3D: ``x = alpha_n = asin(c_n)``, ``y = alpha_e = asin(c_e)`` [rad] (c the
    unit cable vector vehicle to payload, NED: positive with the payload north
    or east of the vehicle), and a second ``DEBUG_VECT`` ``name =
    "PAYLOAD_R"`` (sent just before PAYLOAD, the same ``time_usec``) with ``x,
    y`` their rates [rad/s], ``z`` NaN.

  Without the sensor (``[sitl.payload_sensor] enabled = false``, and every
  real autopilot) neither is sent.
* **Setpoint normalization.** Thrust is normalized linearly (PX4 with
  THR_MDL_FAC = 0; ArduPilot with GUID_OPTIONS thrust): ``throttle = u1 /
  u1_max`` in [0, 1], where ``u1_max = hover_thrust / hover_throttle`` (PX4
  MPC_THR_HOVER, ArduPilot MOT_THST_HOVER).  The normalized pitch control of
  SET_ACTUATOR_CONTROL_TARGET group 0 is ``m_y / tau_max`` in [-1, 1] with
  ``m_y`` the FRD pitch moment (= -tau).
"""

from __future__ import annotations

from dataclasses import dataclass

from slungload.frames import body_moment_from_tau, tau_from_body_moment

PAYLOAD_NAME = "PAYLOAD"
PAYLOAD_RATE_NAME = "PAYLOAD_R"  # 3D: the rates of the two angles

# The setpoint interfaces a companion can fly an autopilot through (docs/mavlink.md, "Setpoints").
SETPOINTS = ("actuator", "rates", "attitude")

# SET_ACTUATOR_CONTROL_TARGET group 0 (PX4 "flight control" group) channels.
ACTUATOR_GROUP = 0
CH_ROLL, CH_PITCH, CH_YAW, CH_THROTTLE = 0, 1, 2, 3


@dataclass(frozen=True)
class Normalization:
    """Map physical thrust and torque to the normalized setpoints MAVLink carries."""

    u1_max: float  # thrust at throttle 1 [N]
    tau_max: float  # pitch moment at pitch control +-1 [N m]

    @classmethod
    def from_hover(cls, hover_thrust: float, hover_throttle: float, tau_max: float) -> "Normalization":
        """From the autopilot's hover throttle (MPC_THR_HOVER / MOT_THST_HOVER) and the vehicle's hover thrust."""
        if not (0.0 < hover_throttle < 1.0):
            raise ValueError(f"hover throttle must be in (0, 1), got {hover_throttle}")
        return cls(u1_max=hover_thrust / hover_throttle, tau_max=tau_max)

    def hover_throttle(self, hover_thrust: float) -> float:
        return hover_thrust / self.u1_max

    def throttle(self, u1: float) -> float:
        """Normalized thrust in [0, 1] for a thrust [N] (clipped)."""
        return min(1.0, max(0.0, u1 / self.u1_max))

    def thrust(self, throttle: float) -> float:
        """Thrust [N] for a normalized thrust (clipped to [0, 1])."""
        return min(1.0, max(0.0, throttle)) * self.u1_max

    def pitch_control(self, tau: float) -> float:
        """Normalized FRD pitch control in [-1, 1] for a paper-frame torque [N m] (clipped)."""
        return min(1.0, max(-1.0, body_moment_from_tau(tau) / self.tau_max))

    def torque(self, pitch_control: float) -> float:
        """Paper-frame torque [N m] for a normalized FRD pitch control (clipped to [-1, 1])."""
        return tau_from_body_moment(min(1.0, max(-1.0, pitch_control)) * self.tau_max)
