"""The autopilot stand-in's own flight control: inner attitude/rate loop and a cascaded position controller.

Paper frame throughout (x forward, z up, theta nose-down positive).  The
inner loop is a numba-optional kernel run at the plant rate: a P attitude
loop of bandwidth ``w_att`` feeding a P rate loop of bandwidth ``w_rate``
(``tau = I w_rate (q_des - q)``, a first-order rate response), which is how
the SITL tracks SET_ATTITUDE_TARGET and flies its own hold, takeoff and land.
The position controller (once per lockstep period, in Python) turns a
position or climb-rate goal into a pitch and a thrust for that loop.  It
does not know the payload: like PX4 or ArduPilot it treats the vehicle plus
load as one mass, and the slow outer loop leaves the swing to damp itself.
"""

from __future__ import annotations

import math

from slungload.plant import clamp_inputs, rk4_steps
from slungload.jit import njit

# What the inner loop is asked to do over one period.
DIRECT, RATE, ATTITUDE = 0, 1, 2


@njit
def advance(s, mode, a, b, u1_cmd, fx, fz, tq, p, dt, n, u1_max, tau_max, inertia, w_att, w_rate, rate_max,
            work, out):
    """Integrate `n` plant steps under one command; out = (u1 applied, mean tau applied).

    DIRECT: u1 = `u1_cmd`, tau = `a`, held.  RATE: pitch rate `a` [rad/s].
    ATTITUDE: pitch `a` [rad] with rate feedforward `b` [rad/s].
    """
    if mode == DIRECT:
        u1, tau = clamp_inputs(u1_cmd, a, u1_max, tau_max)
        rk4_steps(s, u1, tau, fx, fz, tq, p, dt, n, work)
        out[0] = u1
        out[1] = tau
        return
    acc = 0.0
    u1 = 0.0
    for _ in range(n):
        if mode == ATTITUDE:
            q_des = w_att * (a - s[4]) + b
        else:
            q_des = a
        if q_des > rate_max:
            q_des = rate_max
        elif q_des < -rate_max:
            q_des = -rate_max
        u1, tau = clamp_inputs(u1_cmd, inertia * w_rate * (q_des - s[5]), u1_max, tau_max)
        rk4_steps(s, u1, tau, fx, fz, tq, p, dt, 1, work)
        acc += tau
    out[0] = u1
    out[1] = acc / n


class PositionController:
    """Hold a point, climb or descend at a rate, or fly level: gives (pitch theta [rad], thrust u1 [N]).

    Second-order loops of bandwidth `wx`, `wz` (critically damped), an
    integral on altitude, and the autopilot's hover thrust as feedforward.
    """

    def __init__(self, hover_thrust: float, g: float, hold, inner):
        self.hover_thrust = hover_thrust
        self.g = g
        self.mass = hover_thrust / g
        self.hold = hold
        self.inner = inner
        self.iz = 0.0

    def reset(self) -> None:
        self.iz = 0.0

    def command(self, s, dt: float, x_sp: float | None, z_sp: float | None, vz_sp: float = 0.0,
                integrate: bool = True) -> tuple[float, float]:
        """`x_sp` None: level (no horizontal control).  `z_sp` None: track climb rate `vz_sp` [m/s]."""
        wx = self.hold.horizontal_bandwidth
        wz = self.hold.vertical_bandwidth
        if x_sp is None:
            ax = 0.0
        else:
            ax = wx * wx * (x_sp - s[0]) - 2.0 * wx * s[1]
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
        tilt = self.inner.max_tilt
        theta = max(-tilt, min(tilt, math.atan2(ax, self.g + az)))
        u1 = self.mass * (self.g + az) / math.cos(theta)
        return theta, u1
