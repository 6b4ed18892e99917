"""The cascade: the slung-load controller as the outer loop of a real autopilot's attitude loop.

PX4 and ArduPilot fly an attitude (or body-rate) setpoint and a collective thrust; their own attitude
and rate loops make the torque. This controller outputs that setpoint, from the flat chain down to
F^(4) <-> pitch, and treats the autopilot's attitude loop as what it is: a lag of uncertain bandwidth
behind an uncertain delay, not a known first-order model to invert (docs/control-design.md).

Flat output (linear flag map, `slungload.flatness`; K_U = g U / (M l) is K at the thrust U asked)::

    e_k   = F^(k) - F_d^(k)                                                 k = 0 .. 3
    v4    = F_d^(4) - c0 e''' - c1 e'' - c2 e' - c3 e - c4 int e           the F^(4) asked
    theta_sp = alpha + v4 / K_U                                             F^(4) = K_U (theta - alpha)
    q_ff  = alphad + v5 / K_U,  v5 = F_d^(5) - c0 e^(4) - c1 e''' - ... - c4 e     d/dt theta_sp

With an ideal attitude loop F^(4) = v4, so the error obeys s^5 + c0 s^4 + ... + c4 (the `poles`).

A force on the body enters at F^(4) (alpha'' = U (theta - alpha) / (M l) + d): the integral takes out a steady
one only slowly (a 0.2 N step moves the payload by 0.16 m at these poles). With `observer` > 0 a second-order
observer of alphad estimates d (as `improved`'s swing observer does), F^(4) = K_U (theta - alpha) + g d is used in
e4, and the setpoint asks for v4 - g d. The
rate feedforward q_ff is the exact derivative of theta_sp under the linear model: with PX4's
q_sp = P (theta_sp - theta) + q_ff the attitude error then decays at P whatever P is, which is why an
attitude loop of 50 % more or less bandwidth barely changes the outer loop.

Altitude: a linear PID with gravity and the swing's vertical term fed forward, divided by g_z::

    u1 = (z_d'' - k0 e_z' - k1 e_z - k2 int e_z - f_z(alpha, alphad)) / g_z(theta, alpha)

Linear, not a switching law: with no switching term the thrust is a smooth function of the state, so it
cannot go bang-bang under delay; its total variation is the gains times the variation of the
measurements. A boundary layer would be the same law inside the layer and a saturated one outside, which
under delay is where bang-bang starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.flatness import flag_from_state
from slungload.jit import njit
from slungload.model import f_z, g_z
from slungload.params import P_G, P_L, P_M, PhysicalParams
from slungload.references import REF_F, REF_Z

from companion.controllers.base import (
    MEM_SIZE, OUT_EF, OUT_EZ, OUT_Q_SP, OUT_S, OUT_SIGMA, OUT_THETA_SP, OUT_U1, Controller,
)
from companion.controllers.kernels import disturbance_observer, free_inputs, integrate, saturate_output, step_dt

# Layout of the parameter array.
CC_F = 0  # c0 .. c4 of the flat chain at 0 .. 4
CC_Z = 5  # k0 .. k2 of the altitude PID at 5 .. 7
C_U1_MAX, C_TILT_MAX, C_MAX_DT, C_OBS = 8, 9, 10, 11
CP_SIZE = 12

MEM_INT_F, MEM_INT_Z, MEM_TILT_SAT, MEM_OBS = 3, 4, 5, 6  # the observer at 6 .. 8
assert MEM_OBS + 2 < MEM_SIZE


@njit(refcount=False)
def flat_axis(cp, p, mem, int_slot, sat_slot, obs_slot, wo, s, ref, first, u1, dt, flag, f_body=0.0,
              f_body_rate=0.0):
    """(theta_sp, q_ff, e_F) of the flat law on the channel `s` (planar layout) with its reference at `first`.

    The integral `mem[int_slot]` holds while the tilt limit held the previous step (`mem[sat_slot]`); with
    `wo` > 0 the swing disturbance observer runs in `mem[obs_slot .. obs_slot + 2]`.  `f_body` [N] is a known
    force on the body along the channel's axis (an estimate): it moves alpha'' by f_body / (M l), so F^(4) by
    g f_body / (M l), and the tilt asked is that much less (the tilt then cancels it, theta_sp - f_body / U);
    `f_body_rate` [N/s], its rate, goes into the rate feedforward the same way, so the attitude loop follows the
    cancelling tilt without waiting for its attitude error.
    """
    flag_from_state(s, p, flag)
    e0 = flag[0] - ref[first]
    e1 = flag[1] - ref[first + 1]
    e2 = flag[2] - ref[first + 2]
    e3 = flag[3] - ref[first + 3]
    M = p[P_M]
    l = p[P_L]
    g = p[P_G]
    K_U = g * max(u1, 1e-3) / (M * l)
    F4 = K_U * (s[4] - s[6])
    fk = g * f_body / (M * l)
    if fk != 0.0:
        F4 += fk
    d4 = 0.0
    if wo > 0.0:
        # alpha'' = U (theta - alpha) / (M l) + d: d is what the linear chain does not see (forces on the body,
        # the sine, the other axis), and F^(4) = g alpha''.
        d4 = g * disturbance_observer(wo, mem, obs_slot, s[7], F4 / g, dt)
        F4 += d4
    e4 = F4 - ref[first + 4]
    c = cp[CC_F:CC_F + 5]
    integrate(mem, int_slot, e0, dt, mem[sat_slot] == 0.0)
    v4 = ref[first + 4] - (c[0] * e3 + c[1] * e2 + c[2] * e1 + c[3] * e0 + c[4] * mem[int_slot])
    v5 = ref[first + 5] - (c[0] * e4 + c[1] * e3 + c[2] * e2 + c[3] * e1 + c[4] * e0)
    if wo > 0.0:
        v4 -= d4
    if fk != 0.0:
        v4 -= fk
        v5 -= g * f_body_rate / (M * l)
    return s[6] + v4 / K_U, s[7] + v5 / K_U, e0


@njit(refcount=False, inline=True)
def cascade_kernel(cp, p, mem, t, s, ref, work, out):
    dt = step_dt(mem, t, cp[C_MAX_DT])
    u1_free, _ = free_inputs(mem)
    # Altitude.
    ez = s[2] - ref[REF_Z]
    ezd = s[3] - ref[REF_Z + 1]
    integrate(mem, MEM_INT_Z, ez, dt, u1_free)
    az = ref[REF_Z + 2] - cp[CC_Z] * ezd - cp[CC_Z + 1] * ez - cp[CC_Z + 2] * mem[MEM_INT_Z]
    gz = g_z(s[4], s[6], p)
    # Beyond ~90 degrees of tilt thrust cannot lift: ask for the limit rather than divide by ~0.
    u1 = (az - f_z(s[6], s[7], p)) / gz if gz > 1e-6 else cp[C_U1_MAX]
    saturate_output(u1, 0.0, cp[C_U1_MAX], 1.0, mem, out)  # the torque is the autopilot's: only u1 is clipped
    # Flat output, down to F^(4) <-> pitch.
    theta_sp, q_ff, e0 = flat_axis(cp, p, mem, MEM_INT_F, MEM_TILT_SAT, MEM_OBS, cp[C_OBS], s, ref, REF_F,
                                   out[OUT_U1], dt, work)
    tilt = cp[C_TILT_MAX]
    mem[MEM_TILT_SAT] = 0.0
    if not math.isfinite(theta_sp) or abs(theta_sp) > tilt:
        # At the tilt limit the setpoint holds still: no rate feedforward, and the integral holds (anti-windup).
        theta_sp = math.copysign(tilt, theta_sp) if math.isfinite(theta_sp) else 0.0
        q_ff = 0.0
        mem[MEM_TILT_SAT] = 1.0
    out[OUT_THETA_SP] = theta_sp
    out[OUT_Q_SP] = q_ff
    out[OUT_S] = np.nan
    out[OUT_SIGMA] = np.nan
    out[OUT_EF] = e0
    out[OUT_EZ] = ez


@dataclass(frozen=True)
class CascadeSettings:
    flat: tuple[float, ...]  # c0 .. c4: s^5 + c0 s^4 + ... + c4 of the flat error with an ideal attitude loop
    altitude: tuple[float, float, float]  # k0 .. k2: s^3 + k0 s^2 + k1 s + k2 of the altitude error
    tilt_max: float  # |theta_sp| limit [rad]
    observer: float = 0.0  # bandwidth of the swing disturbance observer [rad/s], 0 = off


class CascadeController(Controller):
    """Outputs (OUT_THETA_SP, OUT_Q_SP, OUT_U1): an attitude setpoint with rate feedforward, and thrust."""

    name = "cascade"

    def __init__(self, settings: CascadeSettings, model: PhysicalParams, rate_hz: float, u1_max: float,
                 tau_max: float):
        cp = np.zeros(CP_SIZE)
        cp[CC_F:CC_F + 5] = settings.flat
        cp[CC_Z:CC_Z + 3] = settings.altitude
        cp[C_U1_MAX], cp[C_TILT_MAX] = u1_max, settings.tilt_max
        cp[C_MAX_DT] = 10.0 / rate_hz  # integrate across a few missed periods, not across a pause
        cp[C_OBS] = settings.observer
        super().__init__(cascade_kernel, cp, model, rate_hz, u1_max, tau_max)
        self.settings = settings
