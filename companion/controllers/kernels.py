"""Numeric helpers shared by the controller kernels (compiled with numba when available)."""

from __future__ import annotations

import math

from slungload.jit import njit

from companion.controllers.base import MEM_INIT, MEM_SAT, MEM_T_PREV, OUT_SAT_TAU, OUT_SAT_U1, OUT_TAU, OUT_U1


@njit
def sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit
def integrate(mem, slot, rate, dt, enabled):
    """One Euler step of the integrator `mem[slot]`; held when not `enabled` (e.g. its actuator clipped)."""
    if enabled and dt > 0.0:
        mem[slot] += rate * dt


@njit
def disturbance_observer(wo, mem, slot, rate, accel_model, dt):
    """The observed disturbance d of ``rate' = accel_model + d`` from the measured `rate`: a second-order observer
    of bandwidth `wo` [rad/s] in `mem[slot]` (started), `mem[slot + 1]` (the rate's estimate), `mem[slot + 2]` (d).
    """
    if mem[slot] == 0.0:
        mem[slot + 1] = rate
        mem[slot] = 1.0
    elif dt > 0.0:
        innov = rate - mem[slot + 1]
        mem[slot + 2] += wo * wo * innov * dt
        mem[slot + 1] += (accel_model + mem[slot + 2] + 2.0 * wo * innov) * dt
    return mem[slot + 2]


@njit
def step_dt(mem, t, max_dt):
    """Time since the previous update (0 on the first, and after a gap longer than `max_dt`)."""
    dt = 0.0
    if mem[MEM_INIT] != 0.0:
        dt = t - mem[MEM_T_PREV]
        if dt < 0.0 or dt > max_dt:
            dt = 0.0
    mem[MEM_INIT] = 1.0
    mem[MEM_T_PREV] = t
    return dt


# mem[MEM_SAT] holds what the previous step clipped, as bits (a float, like the rest of `mem`).
SAT_U1 = 1  # thrust clipped
SAT_TAU = 2  # torque clipped


@njit
def free_inputs(mem):
    """(thrust free, torque free): which actuator the previous step left within its limits.

    Anti-windup: an integrator acting through an actuator holds while that actuator is clipped.
    """
    bits = int(mem[MEM_SAT])
    return (bits & SAT_U1) == 0, (bits & SAT_TAU) == 0


@njit
def saturate_output(u1, tau, u1_max, tau_max, mem, out):
    """Clip to the actuator limits, flag what was clipped, and remember it for anti-windup (`free_inputs`)."""
    sat_u1 = 0.0
    sat_tau = 0.0
    if not (u1 >= 0.0):  # also catches nan
        u1 = 0.0
        sat_u1 = 1.0
    elif u1 > u1_max:
        u1 = u1_max
        sat_u1 = 1.0
    if tau > tau_max:
        tau = tau_max
        sat_tau = 1.0
    elif tau < -tau_max:
        tau = -tau_max
        sat_tau = 1.0
    elif not math.isfinite(tau):
        tau = 0.0
        sat_tau = 1.0
    out[OUT_U1] = u1
    out[OUT_TAU] = tau
    out[OUT_SAT_U1] = sat_u1
    out[OUT_SAT_TAU] = sat_tau
    mem[MEM_SAT] = sat_u1 * SAT_U1 + sat_tau * SAT_TAU
