"""Sliding-mode control of the altitude and of the flat output F = x - l alpha.

One kernel serves the paper's controller and the improved one; the paper is
the special case with every improvement switched off.

Altitude (paper eqs. (39)-(47), corrected g_z)::

    s  = e_z' + c0 e_z [+ c1 int e_z]
    u1 = (z_d'' - c0 e_z' [- c1 e_z] [- f_z] - w(s)) / g_z(theta, alpha)

Flat output (paper eqs. (48)-(56), corrected torque gain K6)::

    sigma = e^(5) + c0 e^(4) + ... + c4 e [+ c5 int e]
    u2    = F_d^(6) - (c0 e^(5) + ... + c4 e' [+ c5 e]) [+ a F^(4)] - w(sigma)
    tau   = u2 / K6

``w`` is the switching term: ``rho sign(x)`` (the paper), ``rho sat(x / phi)``
(boundary layer) or super-twisting ``k1 sqrt|x| sign(x) + v, v' = k2 sign(x)``.
``f_z`` (gravity and the swing's centripetal term) and ``-a F^(4)`` are known
terms; the paper lumps them into the "unknown" disturbances xi_z, xi_x.
Integrators (int e, v) stop while the actuator they drive is saturated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.jit import njit
from slungload.params import P_G, P_I, P_L, P_M, P_MC, PhysicalParams

from companion.controllers.base import (
    MEM_SAT, MEM_SIZE, OUT_EF, OUT_EZ, OUT_S, OUT_SIGMA, OUT_U1, Controller,
)
from companion.controllers.kernels import saturate_output, sign, step_dt
from slungload.flatness import flag_from_state
from slungload.model import f_z, g_z
from slungload.references import REF_F, REF_Z

SWITCHING = {"sign": 0, "boundary": 1, "super_twisting": 2}

# Layout of the parameter array.
CZ_C0, CZ_C1, CZ_MODE, CZ_RHO, CZ_PHI, CZ_K1, CZ_K2, CZ_FF = range(8)
CF_C0 = 8  # c0 .. c5 at 8 .. 13 (c5 multiplies the integral; 0 when off)
CF_MODE, CF_RHO, CF_PHI, CF_K1, CF_K2, CF_COMP = range(14, 20)
C_U1_MAX, C_TAU_MAX, C_MAX_DT, CF_OBS, CZ_Q, CF_Q = 20, 21, 22, 23, 24, 25
CP_SIZE = 26

# Slots of `mem` after the shared ones.
MEM_INT_Z, MEM_INT_F, MEM_V_Z, MEM_V_F, MEM_U1, MEM_INIT_U = 3, 4, 5, 6, 7, 8
MEM_OBS_INIT, MEM_OBS_W, MEM_OBS_D = 9, 10, 11
assert MEM_OBS_D < MEM_SIZE


@njit
def switching_term(mode, x, rho, phi, k1, v, q):
    if mode == 0.0:
        return rho * sign(x) + q * x
    if mode == 1.0:
        r = x / phi
        if r > 1.0:
            r = 1.0
        elif r < -1.0:
            r = -1.0
        return rho * r + q * x
    return k1 * math.sqrt(abs(x)) * sign(x) + v + q * x


@njit
def sliding_mode_kernel(cp, p, mem, t, s, ref, work, out):
    dt = step_dt(mem, t, cp[C_MAX_DT])
    flag_from_state(s, p, work)
    e0 = work[0] - ref[REF_F]
    e1 = work[1] - ref[REF_F + 1]
    e2 = work[2] - ref[REF_F + 2]
    e3 = work[3] - ref[REF_F + 3]
    M = p[P_M]
    l = p[P_L]
    g = p[P_G]
    mt = M + p[P_MC]
    th = s[4]
    al = s[6]
    U = mt * g  # thrust assumed by the linear model
    wo = cp[CF_OBS]
    if wo > 0.0:
        # Swing-acceleration disturbance observer: alpha'' = U sin(theta - alpha) / (M l) + d, where d holds
        # what the model does not know (body forces such as wind, model mismatch).  With the applied thrust U
        # and d, F^(4) = g alpha'' no longer hides a force on the body.
        if mem[MEM_INIT_U] != 0.0:
            U = mem[MEM_U1]
        alpha_dd = U * math.sin(th - al) / (M * l)
        if mem[MEM_OBS_INIT] == 0.0:
            mem[MEM_OBS_W] = s[7]
            mem[MEM_OBS_INIT] = 1.0
        elif dt > 0.0:
            innov = s[7] - mem[MEM_OBS_W]
            mem[MEM_OBS_D] += wo * wo * innov * dt
            mem[MEM_OBS_W] += (alpha_dd + mem[MEM_OBS_D] + 2.0 * wo * innov) * dt
        work[4] = g * (alpha_dd + mem[MEM_OBS_D])
        work[5] = g * U * math.cos(th - al) * (s[5] - s[7]) / (M * l)
    e4 = work[4] - ref[REF_F + 4]
    e5 = work[5] - ref[REF_F + 5]
    ez = s[2] - ref[REF_Z]
    ezd = s[3] - ref[REF_Z + 1]
    sat = mem[MEM_SAT]
    u1_free = sat != 1.0 and sat != 3.0
    tau_free = sat < 2.0

    if dt > 0.0:
        if cp[CZ_C1] != 0.0 and u1_free:
            mem[MEM_INT_Z] += ez * dt
        if cp[CF_C0 + 5] != 0.0 and tau_free:
            mem[MEM_INT_F] += e0 * dt

    # Altitude.
    sz = ezd + cp[CZ_C0] * ez + cp[CZ_C1] * mem[MEM_INT_Z]
    v = ref[REF_Z + 2] - cp[CZ_C0] * ezd - cp[CZ_C1] * ez
    if cp[CZ_FF] != 0.0:
        v -= f_z(s[6], s[7], p)
    v -= switching_term(cp[CZ_MODE], sz, cp[CZ_RHO], cp[CZ_PHI], cp[CZ_K1], mem[MEM_V_Z], cp[CZ_Q])
    gz = g_z(s[4], s[6], p)
    # Beyond ~90 degrees of tilt thrust cannot lift: ask for the limit rather than divide by ~0.
    u1 = v / gz if gz > 1e-6 else cp[C_U1_MAX]

    # Flat output.
    c = cp[CF_C0:CF_C0 + 6]
    sigma = e5 + c[0] * e4 + c[1] * e3 + c[2] * e2 + c[3] * e1 + c[4] * e0 + c[5] * mem[MEM_INT_F]
    u2 = ref[REF_F + 6] - (c[0] * e5 + c[1] * e4 + c[2] * e3 + c[3] * e2 + c[4] * e1 + c[5] * e0)
    u2 -= switching_term(cp[CF_MODE], sigma, cp[CF_RHO], cp[CF_PHI], cp[CF_K1], mem[MEM_V_F], cp[CF_Q])
    # theta'' = M l F^(6) / (g U) + alpha'', with alpha'' = F^(4) / g: the known term, kept or (as the paper) dropped.
    tau = p[P_I] * (M * l * u2 / (g * U) + (work[4] / g if cp[CF_COMP] != 0.0 else 0.0))

    if dt > 0.0:
        if cp[CZ_MODE] == 2.0 and u1_free:
            mem[MEM_V_Z] += cp[CZ_K2] * sign(sz) * dt
        if cp[CF_MODE] == 2.0 and tau_free:
            mem[MEM_V_F] += cp[CF_K2] * sign(sigma) * dt

    saturate_output(u1, tau, cp[C_U1_MAX], cp[C_TAU_MAX], mem, out)
    mem[MEM_U1] = out[OUT_U1]
    mem[MEM_INIT_U] = 1.0
    out[OUT_S] = sz
    out[OUT_SIGMA] = sigma
    out[OUT_EF] = e0
    out[OUT_EZ] = ez


@dataclass(frozen=True)
class Channel:
    """Settings of one sliding channel (altitude or flat output)."""

    surface: tuple[float, ...]  # c0, c1, ...; with `integral` the last multiplies the integral of the error
    integral: bool = False
    switching: str = "sign"  # sign | boundary | super_twisting
    rho: float = 0.0  # sign and boundary gain [altitude m/s^2, flat m/s^6]
    phi: float = 1.0  # boundary-layer width [altitude m/s, flat m/s^5]
    k1: float = 0.0  # super-twisting proportional gain [altitude m^0.5/s^1.5, flat m^0.5/s^3.5]
    k2: float = 0.0  # super-twisting integral gain [altitude m/s^3, flat m/s^7]
    q: float = 0.0  # proportional reaching gain, s' = -q s - w(s) [1/s]
    compensate: bool = False  # altitude: feed gravity and f_z forward; flat: cancel the known -a F^(4)
    observer: float = 0.0  # flat only: bandwidth of the swing disturbance observer [rad/s], 0 = off


@dataclass(frozen=True)
class SlidingModeSettings:
    altitude: Channel
    flat: Channel


def paper_settings(lam: float, rho: float, rho1: float, gammas) -> SlidingModeSettings:
    """The paper's laws (47) and (56): sign switching, nothing known compensated, no integral."""
    return SlidingModeSettings(
        altitude=Channel(surface=(float(lam),), switching="sign", rho=float(rho)),
        flat=Channel(surface=tuple(float(g) for g in gammas), switching="sign", rho=float(rho1)),
    )


def _pack(settings: SlidingModeSettings, u1_max: float, tau_max: float, rate_hz: float) -> np.ndarray:
    cp = np.zeros(CP_SIZE)
    a, f = settings.altitude, settings.flat
    if len(a.surface) != 1 + a.integral:
        raise ValueError("altitude surface needs 1 coefficient, 2 with integral action")
    if len(f.surface) != 5 + f.integral:
        raise ValueError("flat-output surface needs 5 coefficients, 6 with integral action")
    cp[CZ_C0:CZ_C0 + len(a.surface)] = a.surface
    cp[CZ_MODE] = SWITCHING[a.switching]
    cp[CZ_RHO], cp[CZ_PHI], cp[CZ_K1], cp[CZ_K2], cp[CZ_FF] = a.rho, a.phi, a.k1, a.k2, float(a.compensate)
    cp[CF_C0:CF_C0 + len(f.surface)] = f.surface
    cp[CF_MODE] = SWITCHING[f.switching]
    cp[CF_RHO], cp[CF_PHI], cp[CF_K1], cp[CF_K2], cp[CF_COMP] = f.rho, f.phi, f.k1, f.k2, float(f.compensate)
    cp[C_U1_MAX], cp[C_TAU_MAX] = u1_max, tau_max
    cp[CF_OBS] = f.observer
    cp[CZ_Q], cp[CF_Q] = a.q, f.q
    # Integrate across a few missed periods, not across a pause.
    cp[C_MAX_DT] = 10.0 / rate_hz
    return cp


class SlidingModeController(Controller):
    def __init__(self, settings: SlidingModeSettings, model: PhysicalParams, rate_hz: float,
                 u1_max: float, tau_max: float, name: str = "improved"):
        super().__init__(sliding_mode_kernel, _pack(settings, u1_max, tau_max, rate_hz), model, rate_hz,
                         u1_max, tau_max)
        self.settings = settings
        self.name = name
