"""Sliding-mode control of the altitude and of the flat output F = x - l alpha.

One kernel serves the paper's controller and the improved one; the paper is
the special case with every improvement switched off.  The kernel composes
parts named after what they are in the paper:

* `free_inputs`     which actuators the previous step left unclipped (anti-windup),
* `altitude_law`    the altitude law, paper eqs. (39)-(47) with the corrected g_z,
* `swing_observer`  (improved) F^(4), F^(5) from the applied thrust and an observed swing disturbance,
* `flat_law`        the flat-output law, paper eqs. (48)-(56) with the corrected torque gain K6,
* `saturate_output` the actuator limits.

Altitude::

    s  = e_z' + c0 e_z [+ c1 int e_z]                                       (41), c0 = lambda
    u1 = (z_d'' - c0 e_z' [- c1 e_z] [- f_z] - w(s)) / g_z(theta, alpha)    (47)

Flat output::

    sigma = e^(5) + c0 e^(4) + c1 e^(3) + c2 e'' + c3 e' + c4 e [+ c5 int e]      (50)
    u2    = F_d^(6) - (c0 e^(5) + c1 e^(4) + ... + c4 e' [+ c5 e]) - w(sigma)    (56)
    tau   = I_theta (M l u2 / (g U) [+ F^(4) / g])
          = (u2 [+ a F^(4)]) / K6 at the hover thrust U = (M + m_c) g

The surface gains run opposite to the paper's: **c_k is gamma_(4-k)**, so
``c0 = gamma_4`` multiplies e^(4), ..., ``c4 = gamma_0`` multiplies e (the
configuration's ``sigma_gains`` lists them in this order, gamma_4 first).
``c5`` is the integral gain, which the paper does not have.

``w`` is the switching term: ``rho sign(x)`` (the paper), ``rho sat(x / phi)``
(boundary layer) or super-twisting ``k1 sqrt|x| sign(x) + v, v' = k2 sign(x)``,
each plus ``q x`` (proportional reaching).  ``f_z`` (gravity and the swing's
centripetal term) and ``-a F^(4)`` are known terms; the paper lumps them into
the "unknown" disturbances xi_z, xi_x.  Integrators (int e, v) hold while the
actuator they drive is saturated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.jit import njit
from slungload.params import P_G, P_I, P_L, P_M, P_MC, PhysicalParams

from companion.controllers.base import (
    MEM_SIZE, OUT_EF, OUT_EZ, OUT_S, OUT_SIGMA, OUT_U1, Controller,
)
from companion.controllers.kernels import (
    disturbance_observer, free_inputs, integrate, saturate_output, sign, step_dt,
)
from slungload.flatness import flag_from_state
from slungload.model import f_z, g_z
from slungload.references import REF_F, REF_Z

SIGN, BOUNDARY, SUPER_TWISTING = 0.0, 1.0, 2.0
SWITCHING = {"sign": SIGN, "boundary": BOUNDARY, "super_twisting": SUPER_TWISTING}

# Layout of the parameter array.
CZ_C0, CZ_C1, CZ_MODE, CZ_RHO, CZ_PHI, CZ_K1, CZ_K2, CZ_FF = range(8)
CF_C0 = 8  # c0 .. c5 at 8 .. 13 (c_k = gamma_(4-k); c5 multiplies the integral, 0 when off)
CF_MODE, CF_RHO, CF_PHI, CF_K1, CF_K2, CF_COMP = range(14, 20)
C_U1_MAX, C_TAU_MAX, C_MAX_DT, CF_OBS, CZ_Q, CF_Q = 20, 21, 22, 23, 24, 25
CP_SIZE = 26

# Slots of `mem` after the shared ones.
MEM_INT_Z, MEM_INT_F, MEM_V_Z, MEM_V_F, MEM_U1, MEM_INIT_U = 3, 4, 5, 6, 7, 8
MEM_OBS_INIT, MEM_OBS_W, MEM_OBS_D = 9, 10, 11  # the swing observer's slots (`disturbance_observer`)
assert MEM_OBS_D < MEM_SIZE


@njit
def switching_term(mode, x, rho, phi, k1, v, q):
    """w(x) of the sliding variable x, with `v` the super-twisting integral."""
    if mode == SIGN:
        return rho * sign(x) + q * x
    if mode == BOUNDARY:
        r = x / phi
        if r > 1.0:
            r = 1.0
        elif r < -1.0:
            r = -1.0
        return rho * r + q * x
    return k1 * math.sqrt(abs(x)) * sign(x) + v + q * x


# The laws and the kernel create no arrays: compiled without reference counting, since counting the arrays
# passed to the parts that LLVM does not inline doubled the kernel's time.
@njit(refcount=False, inline=True)
def altitude_law(cp, p, mem, s, ref, dt, u1_free):
    """(u1, s, e_z) of the altitude law (47); steps int e_z and the super-twisting v while the thrust is free."""
    ez = s[2] - ref[REF_Z]
    ezd = s[3] - ref[REF_Z + 1]
    integrate(mem, MEM_INT_Z, ez, dt, cp[CZ_C1] != 0.0 and u1_free)
    sz = ezd + cp[CZ_C0] * ez + cp[CZ_C1] * mem[MEM_INT_Z]
    v = ref[REF_Z + 2] - cp[CZ_C0] * ezd - cp[CZ_C1] * ez
    if cp[CZ_FF] != 0.0:
        v -= f_z(s[6], s[7], p)
    v -= switching_term(cp[CZ_MODE], sz, cp[CZ_RHO], cp[CZ_PHI], cp[CZ_K1], mem[MEM_V_Z], cp[CZ_Q])
    gz = g_z(s[4], s[6], p)
    # Beyond ~90 degrees of tilt thrust cannot lift: ask for the limit rather than divide by ~0.
    u1 = v / gz if gz > 1e-6 else cp[C_U1_MAX]
    if cp[CZ_MODE] == SUPER_TWISTING:
        integrate(mem, MEM_V_Z, cp[CZ_K2] * sign(sz), dt, u1_free)
    return u1, sz, ez


@njit(refcount=False, inline=True)
def swing_observer(wo, p, mem, s, dt):
    """(F^(4), F^(5), U): the flag's top two entries from the applied thrust U and an observed disturbance.

    The linear flag map takes F^(4) = K (theta - alpha), which hides any force on the body.  Here
    F^(4) = g alpha'' with alpha'' = U sin(theta - alpha) / (M l) + d, where U is the thrust applied at the
    previous step (the hover thrust before the first) and d holds what the model does not know (body forces
    such as wind, model mismatch), estimated by a second-order observer of alpha' with bandwidth `wo` [rad/s].
    """
    M = p[P_M]
    l = p[P_L]
    g = p[P_G]
    U = (M + p[P_MC]) * g
    if mem[MEM_INIT_U] != 0.0:
        U = mem[MEM_U1]
    th = s[4]
    al = s[6]
    alpha_dd = U * math.sin(th - al) / (M * l)
    d = disturbance_observer(wo, mem, MEM_OBS_INIT, s[7], alpha_dd, dt)
    F4 = g * (alpha_dd + d)
    F5 = g * U * math.cos(th - al) * (s[5] - s[7]) / (M * l)
    return F4, F5, U


@njit(refcount=False, inline=True)
def flat_law(cp, p, mem, flag, F4, F5, U, ref, dt, tau_free):
    """(tau, sigma, e_F) of the flat-output law (56); steps int e_F and the super-twisting v while the torque is free.

    `flag` holds F .. F^(3) of the state; `F4`, `F5` are the F^(4), F^(5) the law uses (of the state, or the
    swing observer's) and `U` the thrust they assume.
    """
    e0 = flag[0] - ref[REF_F]
    e1 = flag[1] - ref[REF_F + 1]
    e2 = flag[2] - ref[REF_F + 2]
    e3 = flag[3] - ref[REF_F + 3]
    e4 = F4 - ref[REF_F + 4]
    e5 = F5 - ref[REF_F + 5]
    c = cp[CF_C0:CF_C0 + 6]  # c_k = gamma_(4-k), c5 the integral gain
    integrate(mem, MEM_INT_F, e0, dt, c[5] != 0.0 and tau_free)
    sigma = e5 + c[0] * e4 + c[1] * e3 + c[2] * e2 + c[3] * e1 + c[4] * e0 + c[5] * mem[MEM_INT_F]
    u2 = ref[REF_F + 6] - (c[0] * e5 + c[1] * e4 + c[2] * e3 + c[3] * e2 + c[4] * e1 + c[5] * e0)
    u2 -= switching_term(cp[CF_MODE], sigma, cp[CF_RHO], cp[CF_PHI], cp[CF_K1], mem[MEM_V_F], cp[CF_Q])
    M = p[P_M]
    l = p[P_L]
    g = p[P_G]
    # theta'' = M l F^(6) / (g U) + alpha'', with alpha'' = F^(4) / g: the known term, kept or (as the paper) dropped.
    # At the hover thrust M l / (g U) = 1 / (K6 I_theta); written with U so the observer's thrust carries through.
    tau = p[P_I] * (M * l * u2 / (g * U) + (F4 / g if cp[CF_COMP] != 0.0 else 0.0))
    if cp[CF_MODE] == SUPER_TWISTING:
        integrate(mem, MEM_V_F, cp[CF_K2] * sign(sigma), dt, tau_free)
    return tau, sigma, e0


@njit(refcount=False, inline=True)
def sliding_mode_kernel(cp, p, mem, t, s, ref, work, out):
    dt = step_dt(mem, t, cp[C_MAX_DT])
    u1_free, tau_free = free_inputs(mem)
    u1, sz, ez = altitude_law(cp, p, mem, s, ref, dt, u1_free)
    flag_from_state(s, p, work)  # work[0:6]: the flag of the measured state (linear map)
    if cp[CF_OBS] > 0.0:
        F4, F5, U = swing_observer(cp[CF_OBS], p, mem, s, dt)
    else:
        F4, F5, U = work[4], work[5], (p[P_M] + p[P_MC]) * p[P_G]  # the linear model's: hover thrust
    tau, sigma, e_F = flat_law(cp, p, mem, work, F4, F5, U, ref, dt, tau_free)
    saturate_output(u1, tau, cp[C_U1_MAX], cp[C_TAU_MAX], mem, out)
    mem[MEM_U1] = out[OUT_U1]  # the applied thrust, for the swing observer's next step
    mem[MEM_INIT_U] = 1.0
    out[OUT_S] = sz
    out[OUT_SIGMA] = sigma
    out[OUT_EF] = e_F
    out[OUT_EZ] = ez


@dataclass(frozen=True)
class Channel:
    """Settings of one sliding channel (altitude or flat output)."""

    surface: tuple[float, ...]  # c0, c1, ... (flat: c_k = gamma_(4-k)); with `integral` the last multiplies int e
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
    """The paper's laws (47) and (56): sign switching, nothing known compensated, no integral.

    `lam` is lambda of (41), `rho` and `rho1` the switching gains of (47) and (56), `gammas` the surface (50)
    as (gamma_4, gamma_3, gamma_2, gamma_1, gamma_0), which become c0 .. c4.
    """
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
