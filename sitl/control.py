"""The autopilot stand-in's own flight control: its inner loops' gains, and a cascaded position controller.

Paper frame throughout (x forward, z up, theta nose-down positive).  The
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

from slungload.autopilot_loops import with_thrust_curve


def loop_gains(settings, inertia: float, u1_max: float, tau_max: float) -> np.ndarray:
    """The `slungload.autopilot_loops` gains of the personality's loops and motors, as `settings` has them now."""
    loops = settings.px4 if settings.personality == "px4" else settings.ardupilot
    m = settings.motors
    return with_thrust_curve(loops.gains(inertia, m.time_constant), u1_max, tau_max, m.thrust_expo, m.compensation)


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

    def command(self, s, dt: float, x_sp: float | None, z_sp: float | None, vz_sp: float = 0.0,
                integrate: bool = True, vx_sp: float | None = None) -> tuple[float, float]:
        """`x_sp` None: track the horizontal velocity `vx_sp` [m/s] (its feedforward when `x_sp` is given), or
        with both None fly level (no horizontal control).  `z_sp` None: track climb rate `vz_sp` [m/s]."""
        wx = self.hold.horizontal_bandwidth
        wz = self.hold.vertical_bandwidth
        if x_sp is None:
            ax = 0.0 if vx_sp is None else 2.0 * wx * (vx_sp - s[1])
        elif vx_sp is None:
            ax = wx * wx * (x_sp - s[0]) - 2.0 * wx * s[1]
        else:
            ax = wx * wx * (x_sp - s[0]) + 2.0 * wx * (vx_sp - s[1])
        if z_sp is None:
            az = 2.0 * wz * (vz_sp - s[3]) + self.iz
            err = 0.0
        else:
            err = z_sp - s[2]
            az = wz * wz * err + 2.0 * wz * (vz_sp - s[3]) + self.iz
        if integrate:
            self.iz += 0.25 * wz * wz * err * dt
            self.iz = max(-3.0, min(3.0, self.iz))
        az = max(-0.6 * self.g, min(self.g, az))
        ax = max(-self.g, min(self.g, ax))
        tilt = self.hold.max_tilt
        theta = max(-tilt, min(tilt, math.atan2(ax, self.g + az)))
        u1 = self.mass * (self.g + az) / math.cos(theta)
        return theta, u1
