"""Baseline LQR with integral action on the corrected linearization, with flat feedforward.

The reference state and input come from the flatness maps (the same
feedforward the sliding-mode laws use)::

    x_ref = state(F_d..F_d^(5), z_d, z_d')      u_ff = ((M + m_c)(g + z_d''), tau(F_d^(4), F_d^(6)))
    u     = u_ff - K [x - x_ref, int e_F, int e_z]

K solves the LQR problem for the linearization (A, B) augmented with the two
error integrals (``d/dt int e_F = x1 - l x7``, ``d/dt int e_z = x3``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slungload.jit import njit
from slungload.params import PhysicalParams

from companion.controllers.base import MEM_SIZE, OUT_EF, OUT_EZ, OUT_S, OUT_SIGMA, Controller
from companion.controllers.kernels import free_inputs, integrate, saturate_output, step_dt
from slungload.errors import ConfigError, MissingExtraError
from slungload.flatness import state_from_flag, thrust_from_flag, torque_from_flag
from slungload.model import linearization
from slungload.references import REF_F, REF_Z

N_AUG = 10
C_U1_MAX, C_TAU_MAX, C_MAX_DT = 2 * N_AUG, 2 * N_AUG + 1, 2 * N_AUG + 2
CP_SIZE = 2 * N_AUG + 3
MEM_INT_F, MEM_INT_Z = 3, 4
assert MEM_INT_Z < MEM_SIZE


@njit
def lqr_kernel(cp, p, mem, t, s, ref, work, out):
    dt = step_dt(mem, t, cp[C_MAX_DT])
    state_from_flag(ref[REF_F:REF_F + 6], ref[REF_Z], ref[REF_Z + 1], p, work)
    e_F = (s[0] - p[2] * s[6]) - ref[REF_F]
    e_z = s[2] - ref[REF_Z]
    u1_free, tau_free = free_inputs(mem)
    integrate(mem, MEM_INT_F, e_F, dt, tau_free)
    integrate(mem, MEM_INT_Z, e_z, dt, u1_free)
    u1 = thrust_from_flag(ref[REF_Z + 2], p)
    tau = torque_from_flag(ref[REF_F + 4], ref[REF_F + 6], p)
    for i in range(8):
        d = s[i] - work[i]
        u1 -= cp[i] * d
        tau -= cp[N_AUG + i] * d
    u1 -= cp[8] * mem[MEM_INT_F] + cp[9] * mem[MEM_INT_Z]
    tau -= cp[N_AUG + 8] * mem[MEM_INT_F] + cp[N_AUG + 9] * mem[MEM_INT_Z]
    saturate_output(u1, tau, cp[C_U1_MAX], cp[C_TAU_MAX], mem, out)
    out[OUT_S] = np.nan
    out[OUT_SIGMA] = np.nan
    out[OUT_EF] = e_F
    out[OUT_EZ] = e_z


@dataclass(frozen=True)
class LqrSettings:
    """Diagonal LQR weights; units follow the state [m, m/s, m, m/s, rad, rad/s, rad, rad/s, m s, m s] and input [N, N m]."""

    q: tuple[float, ...]  # 10 weights: 8 state errors, then int e_F and int e_z
    r: tuple[float, float]  # thrust and torque weights


def augmented_linearization(model: PhysicalParams) -> tuple[np.ndarray, np.ndarray]:
    A, B = linearization(model)
    Aa = np.zeros((N_AUG, N_AUG))
    Aa[:8, :8] = A
    Aa[8, 0] = 1.0
    Aa[8, 6] = -model.l
    Aa[9, 2] = 1.0
    Ba = np.zeros((N_AUG, 2))
    Ba[:8] = B
    return Aa, Ba


def lqr_gain(settings: LqrSettings, model: PhysicalParams, key: str = "controller.lqr") -> np.ndarray:
    """K (2 x 10) for the augmented linearization; refuses weights that do not give a stable loop."""
    q = np.asarray(settings.q, dtype=float)
    r = np.asarray(settings.r, dtype=float)
    if q.shape != (N_AUG,) or np.any(~np.isfinite(q)) or np.any(q < 0):
        raise ConfigError(f"{key}.q", f"expected {N_AUG} finite weights >= 0")
    if r.shape != (2,) or np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise ConfigError(f"{key}.r", "expected 2 finite weights > 0")
    A, B = augmented_linearization(model)
    try:
        try:
            from scipy.linalg import solve_continuous_are  # the `lqr` extra: only this controller needs it
        except ImportError:
            raise MissingExtraError("the lqr controller", "scipy", "lqr") from None
        P = solve_continuous_are(A, B, np.diag(q), np.diag(r))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"{key}.q", f"no stabilizing LQR solution for these weights ({exc})") from None
    K = np.diag(1.0 / r) @ B.T @ P
    worst = np.linalg.eigvals(A - B @ K).real.max()
    if not worst < 0.0:
        raise ConfigError(f"{key}.q", f"closed loop is not Hurwitz (eigenvalue real part {worst:.3g}); "
                                      "weight every state error and both integrals")
    return K


class LqrController(Controller):
    name = "lqr"

    def __init__(self, settings: LqrSettings, model: PhysicalParams, rate_hz: float, u1_max: float, tau_max: float):
        K = lqr_gain(settings, model)
        cp = np.zeros(CP_SIZE)
        cp[:N_AUG] = K[0]
        cp[N_AUG:2 * N_AUG] = K[1]
        cp[C_U1_MAX], cp[C_TAU_MAX] = u1_max, tau_max
        cp[C_MAX_DT] = 10.0 / rate_hz
        super().__init__(lqr_kernel, cp, model, rate_hz, u1_max, tau_max)
        self.settings = settings
        self.K = K
