"""The autopilot stand-in's own flight control: its inner loops' gains, and a cascaded position controller.

Paper frame (x forward, z up, theta nose-down positive) for the planar world; the 3D world's position
controller (`PositionController.command3d`) flies north and east with the same per-axis loops and gives an
attitude quaternion (NED / FRD) at a held yaw.  The
inner loops are `slungload.autopilot_loops` (the same kernel the offline
simulator flies), with the personality's gains from ``[sitl.px4]`` or
``[sitl.ardupilot]`` and the motors of ``[sitl.motors]``: `loop_gains`
builds them.  The position controller (once per lockstep period, in Python)
turns a position, horizontal velocity (SET_POSITION_TARGET_LOCAL_NED) or
climb-rate goal into a pitch and a thrust for those loops.  It does not know
the payload: like PX4 or ArduPilot it treats the vehicle plus load as one
mass, and the slow outer loop leaves the swing to damp itself.
"""

from __future__ import annotations

import math

import numpy as np

from slungload import frames
from slungload.autopilot_loops import gains3d, with_thrust_curve


def loop_gains(settings, inertia: float, u1_max: float, tau_max: float) -> np.ndarray:
    """The `slungload.autopilot_loops` gains of the personality's loops and motors, as `settings` has them now."""
    loops = settings.px4 if settings.personality == "px4" else settings.ardupilot
    m = settings.motors
    return with_thrust_curve(loops.gains(inertia, m.time_constant), u1_max, tau_max, m.thrust_expo, m.compensation)


def loop_gains3d(settings, J, u1_max: float, tau_max) -> np.ndarray:
    """The 3D kernel's gains (`slungload.autopilot_loops.gains3d`): each axis on its inertia `J` [kg m^2] and
    torque limit `tau_max` [N m]."""
    loops = settings.px4 if settings.personality == "px4" else settings.ardupilot
    m = settings.motors
    axes, yaw_weight = loops.axis_gains(J, m.time_constant)
    return gains3d(*(with_thrust_curve(g, u1_max, t, m.thrust_expo, m.compensation) for g, t in zip(axes, tau_max)),
                   yaw_weight=yaw_weight)


class PositionController:
    """Hold a point, fly a horizontal velocity, climb or descend at a rate, or fly level: gives (pitch theta [rad],
    thrust u1 [N]).

    Second-order loops of bandwidth `wx`, `wz` (critically damped), an
    integral on altitude, and the autopilot's hover thrust as feedforward.
    """

    def __init__(self, hover_thrust: float, g: float, hold):
        self.hover_thrust = hover_thrust
        self.g = g
        self.mass = hover_thrust / g
        self.hold = hold
        self.iz = 0.0

    def reset(self) -> None:
        self.iz = 0.0

    def _horizontal(self, p: float, v: float, p_sp: float | None, v_sp: float | None) -> float:
        """One horizontal axis' acceleration demand: to `p_sp` (with `v_sp` its feedforward), else at `v_sp`,
        else none."""
        wx = self.hold.horizontal_bandwidth
        if p_sp is None:
            return 0.0 if v_sp is None else 2.0 * wx * (v_sp - v)
        if v_sp is None:
            return wx * wx * (p_sp - p) - 2.0 * wx * v
        return wx * wx * (p_sp - p) + 2.0 * wx * (v_sp - v)

    def _vertical(self, z: float, zd: float, dt: float, z_sp: float | None, vz_sp: float, integrate: bool) -> float:
        """The vertical acceleration demand (z up), clipped to [-0.6 g, g]; the altitude integral advances."""
        wz = self.hold.vertical_bandwidth
        if z_sp is None:
            az = 2.0 * wz * (vz_sp - zd) + self.iz
            err = 0.0
        else:
            err = z_sp - z
            az = wz * wz * err + 2.0 * wz * (vz_sp - zd) + self.iz
        if integrate:
            self.iz += 0.25 * wz * wz * err * dt
            self.iz = max(-3.0, min(3.0, self.iz))
        return max(-0.6 * self.g, min(self.g, az))

    def command(self, s, dt: float, x_sp: float | None, z_sp: float | None, vz_sp: float = 0.0,
                integrate: bool = True, vx_sp: float | None = None) -> tuple[float, float]:
        """`x_sp` None: track the horizontal velocity `vx_sp` [m/s] (its feedforward when `x_sp` is given), or
        with both None fly level (no horizontal control).  `z_sp` None: track climb rate `vz_sp` [m/s]."""
        ax = self._horizontal(s[0], s[1], x_sp, vx_sp)
        az = self._vertical(s[2], s[3], dt, z_sp, vz_sp, integrate)
        ax = max(-self.g, min(self.g, ax))
        tilt = self.hold.max_tilt
        theta = max(-tilt, min(tilt, math.atan2(ax, self.g + az)))
        u1 = self.mass * (self.g + az) / math.cos(theta)
        return theta, u1

    def command3d(self, s3, dt: float, h_sp, z_sp: float | None, vz_sp: float, integrate: bool, vh_sp,
                  yaw: float) -> tuple[np.ndarray, float]:
        """The 3D world: (attitude quaternion FRD to NED, thrust u1 [N]) at heading `yaw` [rad].

        `h_sp`, `vh_sp`: (north, east) position and velocity goals [m, m/s], each entry None to leave out, per
        axis as `command`; the altitude z = -p_d as `command`.  The tilt limit applies to the full tilt, the
        horizontal demand keeping its direction.
        """
        g = self.g
        a_n = max(-g, min(g, self._horizontal(s3[0], s3[3], h_sp[0], vh_sp[0])))
        a_e = max(-g, min(g, self._horizontal(s3[1], s3[4], h_sp[1], vh_sp[1])))
        az = self._vertical(-s3[2], -s3[5], dt, z_sp, vz_sp, integrate)
        lift = g + az
        h = math.hypot(a_n, a_e)
        tilt = min(math.atan2(h, lift), self.hold.max_tilt)
        if h > 0.0:
            k = math.tan(tilt) * lift / h
            a_n, a_e = k * a_n, k * a_e
        # In the heading frame: pitch (nose down to accelerate forward), then roll (ZYX Euler angles).
        c, s = math.cos(yaw), math.sin(yaw)
        fwd, right = c * a_n + s * a_e, -s * a_n + c * a_e
        pitch = math.atan2(-fwd, lift)
        roll = math.atan2(right, math.hypot(fwd, lift))
        q = frames.quaternion_multiply(frames.quaternion_from_axis_angle((0.0, 0.0, 1.0), yaw),
                                       frames.quaternion_multiply(
                                           frames.quaternion_from_axis_angle((0.0, 1.0, 0.0), pitch),
                                           frames.quaternion_from_axis_angle((1.0, 0.0, 0.0), roll)))
        return q, self.mass * lift / math.cos(tilt)
