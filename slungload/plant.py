"""Nonlinear plant of a planar quadrotor carrying a cable-suspended point mass.

State ``[x, xd, z, zd, theta, thetad, alpha, alphad]`` in the paper frame: x
forward, z up, theta positive when it tilts the thrust toward +x, alpha the
cable angle from the downward vertical, payload at
``(x - l sin(alpha), z - l cos(alpha))``.  Inputs: total thrust ``u1`` along
``(sin theta, cos theta)``, pitch torque ``tau``, and external disturbances as
physical inputs (force ``fx, fz`` on the body, pitch torque ``tq``).

The equations are written with the cable tension (Newton on each body), an
independent route from the Euler-Lagrange form in ``slungload.model``; tests
check the two, and a symbolic derivation, against each other.  Integration is
fixed-step RK4 at the plant rate with inputs held over each step.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit, sincos
from slungload.params import P_G, P_I, P_L, P_M, P_MC, PhysicalParams

N_STATE = 8


@njit(refcount=False)
def coefficients(p):
    """(1/M, 1/(M l), m_c/(M + m_c), 1/I_theta): the derivatives' divisions, made once per call of `rk4_steps`.

    A division takes several times a multiplication, and each stage of RK4 waits on two of them in a row (the
    tension, then the accelerations through it).  Multiplying by these instead (and cos(theta - alpha) from the
    sines and cosines already at hand) changes the results by rounding only, and the offline closed loop runs
    1.2-1.7x faster (docs/performance.md, "The plant step without divisions")."""
    M = p[P_M]
    return 1.0 / M, 1.0 / (M * p[P_L]), p[P_MC] / (M + p[P_MC]), 1.0 / p[P_I]


@njit(refcount=False)
def _tension(M, l, u1, fx, fz, sin_th, cos_th, sin_al, cos_al, ald, k_t):
    """The taut cable's tension from the angles' sines and cosines (cos(theta - alpha) by its expansion)."""
    return k_t * (u1 * (cos_th * cos_al + sin_th * sin_al) + (fx * sin_al + fz * cos_al) + M * l * ald * ald)


@njit(refcount=False)
def cable_tension(s, u1, fx, fz, p):
    """Cable tension [N] for the taut-cable model; negative means the cable would go slack."""
    th = s[4]
    al = s[6]
    return _tension(p[P_M], p[P_L], u1, fx, fz, math.sin(th), math.cos(th), math.sin(al), math.cos(al), s[7],
                    coefficients(p)[2])


@njit(refcount=False)
def _rates(x0, x1, x2, x3, x4, x5, x6, x7, u1, tau, fx, fz, tq, p, c):
    """ds/dt of the state (x0 .. x7) as a tuple, the divisions made beforehand (`c = coefficients(p)`)."""
    inv_m, inv_ml, k_t, inv_i = c
    sin_th, cos_th = sincos(x4)
    sin_al, cos_al = sincos(x6)
    T = _tension(p[P_M], p[P_L], u1, fx, fz, sin_th, cos_th, sin_al, cos_al, x7, k_t)
    return (x1, (u1 * sin_th - T * sin_al + fx) * inv_m, x3, (u1 * cos_th - T * cos_al + fz) * inv_m - p[P_G],
            x5, (tau + tq) * inv_i, x7,
            # Transverse payload equation; the tension drops out.
            (u1 * (sin_th * cos_al - cos_th * sin_al) + fx * cos_al - fz * sin_al) * inv_ml)


@njit(refcount=False)
def derivatives(s, u1, tau, fx, fz, tq, p, out):
    """Write ds/dt into `out` for state `s`, inputs held constant."""
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = _rates(
        s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], u1, tau, fx, fz, tq, p, coefficients(p))


@njit(refcount=False, inline=True)
def rk4_steps(s, u1, tau, fx, fz, tq, p, dt, n):
    """Advance `s` in place by `n` RK4 steps of `dt`.  The stages are local scalars, which the compiler keeps in
    registers (rows of a scratch array it would store and load again)."""
    c = coefficients(p)
    h = 0.5 * dt
    w = dt / 6.0
    x0, x1, x2, x3, x4, x5, x6, x7 = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]
    for _ in range(n):
        a0, a1, a2, a3, a4, a5, a6, a7 = _rates(x0, x1, x2, x3, x4, x5, x6, x7, u1, tau, fx, fz, tq, p, c)
        b0, b1, b2, b3, b4, b5, b6, b7 = _rates(x0 + h * a0, x1 + h * a1, x2 + h * a2, x3 + h * a3, x4 + h * a4,
                                                x5 + h * a5, x6 + h * a6, x7 + h * a7, u1, tau, fx, fz, tq, p, c)
        d0, d1, d2, d3, d4, d5, d6, d7 = _rates(x0 + h * b0, x1 + h * b1, x2 + h * b2, x3 + h * b3, x4 + h * b4,
                                                x5 + h * b5, x6 + h * b6, x7 + h * b7, u1, tau, fx, fz, tq, p, c)
        e0, e1, e2, e3, e4, e5, e6, e7 = _rates(x0 + dt * d0, x1 + dt * d1, x2 + dt * d2, x3 + dt * d3,
                                                x4 + dt * d4, x5 + dt * d5, x6 + dt * d6, x7 + dt * d7, u1, tau, fx,
                                                fz, tq, p, c)
        x0 += w * (a0 + 2.0 * b0 + 2.0 * d0 + e0)
        x1 += w * (a1 + 2.0 * b1 + 2.0 * d1 + e1)
        x2 += w * (a2 + 2.0 * b2 + 2.0 * d2 + e2)
        x3 += w * (a3 + 2.0 * b3 + 2.0 * d3 + e3)
        x4 += w * (a4 + 2.0 * b4 + 2.0 * d4 + e4)
        x5 += w * (a5 + 2.0 * b5 + 2.0 * d5 + e5)
        x6 += w * (a6 + 2.0 * b6 + 2.0 * d6 + e6)
        x7 += w * (a7 + 2.0 * b7 + 2.0 * d7 + e7)
    s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7] = x0, x1, x2, x3, x4, x5, x6, x7


@njit(refcount=False)
def clamp_inputs(u1, tau, u1_max, tau_max):
    """Actuator limits: 0 <= u1 <= u1_max, |tau| <= tau_max.  Non-finite inputs become 0 thrust, 0 torque."""
    if not (math.isfinite(u1) and math.isfinite(tau)):
        return 0.0, 0.0
    if u1 < 0.0:
        u1 = 0.0
    elif u1 > u1_max:
        u1 = u1_max
    if tau > tau_max:
        tau = tau_max
    elif tau < -tau_max:
        tau = -tau_max
    return u1, tau


class Plant:
    """The world's vehicle: integrates the nonlinear model at a fixed rate.

    ``step(u1, tau, fx, fz, tq, duration)`` holds the inputs for `duration`
    (a whole number of plant steps) and returns the inputs actually applied
    after the actuator limits.
    """

    def __init__(self, params: PhysicalParams, rate_hz: float, u1_max: float, tau_max: float, state=None):
        if rate_hz <= 0:
            raise ValueError("plant rate must be positive")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.u1_max = float(u1_max)
        self.tau_max = float(tau_max)
        self._p = params.as_array()
        self.state = np.zeros(N_STATE) if state is None else np.array(state, dtype=np.float64)
        self.t = 0.0
        self._steps = 0

    def steps_for(self, duration: float) -> int:
        n = round(duration * self.rate_hz)
        if n < 1 or abs(n - duration * self.rate_hz) > 1e-6 * max(1.0, n):
            raise ValueError(f"duration {duration} s is not a whole number of plant steps at {self.rate_hz} Hz")
        return n

    def step(self, u1: float, tau: float, fx: float = 0.0, fz: float = 0.0, tq: float = 0.0,
             duration: float | None = None, n: int | None = None) -> tuple[float, float]:
        if n is None:
            n = 1 if duration is None else self.steps_for(duration)
        u1, tau = clamp_inputs(u1, tau, self.u1_max, self.tau_max)
        rk4_steps(self.state, u1, tau, fx, fz, tq, self._p, self.dt, n)
        self._steps += n
        # Time from the step count, so long runs do not accumulate rounding.
        self.t = self._steps * self.dt
        return u1, tau


def mechanical_energy(s, p: PhysicalParams) -> float:
    """Kinetic plus potential energy of vehicle and payload [J] (potential zero at z = 0)."""
    x, xd, z, zd, th, thd, al, ald = s
    xpd = xd - p.l * math.cos(al) * ald
    zpd = zd + p.l * math.sin(al) * ald
    kinetic = 0.5 * p.M * (xd**2 + zd**2) + 0.5 * p.I_theta * thd**2 + 0.5 * p.m_c * (xpd**2 + zpd**2)
    potential = (p.M + p.m_c) * p.g * z - p.m_c * p.g * p.l * math.cos(al)
    return kinetic + potential


@njit
def accel_and_tension(s, u1, tau, fx, fz, tq, p, work, out):
    """out = (xdd, zdd, tension) at state `s` under the inputs: what the IMU and a cable sensor see.  `work`: (8,)."""
    derivatives(s, u1, tau, fx, fz, tq, p, work)
    out[0] = work[1]
    out[1] = work[3]
    out[2] = cable_tension(s, u1, fx, fz, p)
