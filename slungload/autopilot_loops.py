"""A real autopilot's inner loops and the link in front of them, as pure math for the offline simulator.

PX4's multicopter pitch cascade (mc_att_control, mc_rate_control), run at the plant rate::

    q_sp  = MC_PITCH_P (theta_sp - theta) + q_ff                  clipped to MC_PITCHRATE_MAX
    u     = P (q_sp - q) + i - D q'                               PX4's normalized torque, clipped to [-1, 1]
    i'    = I (q_sp - q)                                          clipped to MC_PR_INT_LIM
    tau   = motor lag of (authority I_theta u),  u1 = motor lag of u1_sp    (first order, time constant T_m)

``authority`` [rad/s^2] is the pitch acceleration of a full-scale output: PX4's rate gains are normalized
torques, and their defaults suit vehicles of roughly 200 rad/s^2 per unit (250-450 mm quadrotors). The
vehicle of the paper has a large inertia; the autopilot model keeps PX4's gains and uses this authority, so
the rate loop crosses over near P authority = 30 rad/s, as PX4's defaults give on the vehicles they suit.
The torque the plant receives is clipped to its own limit as always.

The commands (theta_sp, q_ff, u1_sp) reach the autopilot through a FIFO link (`link_send`,
`link_receive`): each carries the plant step at which it arrives; the autopilot holds the newest arrived
one. A pure transport delay is an arrival of `send step + d`; jitter is a varying d kept in order, as on a
serial link.

`px4_advance` has the signature style of `sitl.control.advance` (same plant, same RK4) so the SITL can
fly its inner loop with this module.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit
from slungload.plant import clamp_inputs, rk4_steps

# Gains array of the inner loops.
AP_ATT_P, AP_RATE_P, AP_RATE_I, AP_RATE_D, AP_RATE_MAX, AP_INT_LIM, AP_TORQUE, AP_MOTOR_TC = range(8)
AP_SIZE = 8
# Memory of the inner loops.
AM_INIT, AM_INT, AM_Q_PREV, AM_TAU, AM_U1 = range(5)
AM_SIZE = 5
# A command on the link: arrival step, then (theta_sp, q_ff, u1_sp).
LINK_ARRIVAL, LINK_THETA, LINK_Q, LINK_U1 = range(4)
LINK_WIDTH = 4


def px4_gains(inertia: float, att_p: float = 6.5, rate_p: float = 0.15, rate_i: float = 0.2,
              rate_d: float = 0.003, rate_max: float = math.radians(220.0), int_lim: float = 0.3,
              authority: float = 200.0, motor_tc: float = 0.02) -> np.ndarray:
    """The gains array; defaults are PX4's (MC_PITCH_P, MC_PITCHRATE_P/I/D/MAX, MC_PR_INT_LIM).

    `authority` [rad/s^2]: pitch acceleration per unit normalized output; `motor_tc` [s]: motor lag.
    """
    g = np.zeros(AP_SIZE)
    g[AP_ATT_P], g[AP_RATE_P], g[AP_RATE_I], g[AP_RATE_D] = att_p, rate_p, rate_i, rate_d
    g[AP_RATE_MAX], g[AP_INT_LIM] = rate_max, int_lim
    g[AP_TORQUE] = authority * inertia
    g[AP_MOTOR_TC] = motor_tc
    return g


def scaled(gains: np.ndarray, factor: float) -> np.ndarray:
    """The inner loops with their bandwidth scaled by `factor`: the attitude P and the rate loop's gain."""
    g = np.array(gains, dtype=np.float64)
    g[AP_ATT_P] *= factor
    g[AP_TORQUE] *= factor
    return g


@njit
def px4_step(s, theta_sp, q_ff, u1_sp, gains, mem, dt):
    """(u1, tau) the motors deliver over the next plant step of `dt`, from the state `s` and the setpoint."""
    if mem[AM_INIT] == 0.0:
        mem[AM_INIT] = 1.0
        mem[AM_Q_PREV] = s[5]
        mem[AM_U1] = u1_sp  # spun up: the motors start at the first thrust asked
    q_sp = gains[AP_ATT_P] * (theta_sp - s[4]) + q_ff
    rate_max = gains[AP_RATE_MAX]
    if q_sp > rate_max:
        q_sp = rate_max
    elif q_sp < -rate_max:
        q_sp = -rate_max
    e = q_sp - s[5]
    q_dot = (s[5] - mem[AM_Q_PREV]) / dt  # D on the measured rate, as PX4 (no setpoint kick)
    mem[AM_Q_PREV] = s[5]
    u = gains[AP_RATE_P] * e + mem[AM_INT] - gains[AP_RATE_D] * q_dot
    if u > 1.0:
        u = 1.0
    elif u < -1.0:
        u = -1.0
    else:  # the integrator runs while the output is not saturated (PX4's anti-windup)
        mem[AM_INT] += gains[AP_RATE_I] * e * dt
        lim = gains[AP_INT_LIM]
        if mem[AM_INT] > lim:
            mem[AM_INT] = lim
        elif mem[AM_INT] < -lim:
            mem[AM_INT] = -lim
    tc = gains[AP_MOTOR_TC]
    k = 1.0 - math.exp(-dt / tc) if tc > 0.0 else 1.0  # exact first-order step for inputs held over dt
    mem[AM_TAU] += k * (gains[AP_TORQUE] * u - mem[AM_TAU])
    mem[AM_U1] += k * (u1_sp - mem[AM_U1])
    return mem[AM_U1], mem[AM_TAU]


@njit
def px4_advance(s, theta_sp, q_ff, u1_sp, fx, fz, tq, p, dt, n, u1_max, tau_max, gains, mem, work, out):
    """Integrate `n` plant steps under one attitude setpoint; out = (u1 applied, mean tau applied)."""
    acc = 0.0
    u1 = 0.0
    for _ in range(n):
        u1_m, tau_m = px4_step(s, theta_sp, q_ff, u1_sp, gains, mem, dt)
        u1, tau = clamp_inputs(u1_m, tau_m, u1_max, tau_max)
        rk4_steps(s, u1, tau, fx, fz, tq, p, dt, 1, work)
        acc += tau
    out[0] = u1
    out[1] = acc / n


@njit
def link_send(buf, head, count, arrival, theta_sp, q_ff, u1_sp):
    """Queue a command arriving at plant step `arrival` (not before the previous one); returns the new count."""
    cap = buf.shape[0]
    if count == cap:  # full: a real link would have dropped the oldest; so does this one
        head = (head + 1) % cap
        count -= 1
    row = buf[(head + count) % cap]
    row[LINK_ARRIVAL] = arrival
    row[LINK_THETA] = theta_sp
    row[LINK_Q] = q_ff
    row[LINK_U1] = u1_sp
    return head, count + 1


@njit
def link_receive(buf, head, count, now, held):
    """Take every command arrived by plant step `now` into `held` (theta_sp, q_ff, u1_sp); returns (head, count)."""
    cap = buf.shape[0]
    while count > 0 and buf[head, LINK_ARRIVAL] <= now:
        held[0] = buf[head, LINK_THETA]
        held[1] = buf[head, LINK_Q]
        held[2] = buf[head, LINK_U1]
        head = (head + 1) % cap
        count -= 1
    return head, count


def arrivals(n_commands: int, steps_per_command: int, delay_steps: int, jitter_steps: int = 0,
             seed: int = 0) -> np.ndarray:
    """Plant step at which each command arrives: sent at k * steps_per_command, delayed, jittered, in order."""
    sent = np.arange(n_commands, dtype=np.int64) * steps_per_command
    extra = np.random.default_rng(seed).integers(0, jitter_steps + 1, n_commands) if jitter_steps else 0
    return np.maximum.accumulate(sent + delay_steps + extra).astype(np.float64)
