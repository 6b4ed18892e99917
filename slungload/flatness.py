"""Flatness maps of the linearized slung-load model (corrected paper eqs. (32)-(38)).

The flat output of the horizontal dynamics is ``F = x - l alpha`` (a multiple
of row 8 of the inverse of the Kronecker-ordered controllability matrix, see
`slungload.model.flat_output_rows`).  As in python-control's ``flatsys``, a
flat system is a pair of maps between the state and the *flag*, the flat
output with its derivatives::

    forward  state -> (F, F', F'', F^(3), F^(4), F^(5))
    reverse  (F, ..., F^(5)) and (z, z') -> state
    input    F^(4), F^(6), z'' -> (u1, tau)

with the gains of the chain (`flat_gains`, defined only there)::

    F''   = g alpha                 F^(3) = g alphad
    F^(4) = K (theta - alpha)       F^(5) = K (thetad - alphad)
    F^(6) = K6 tau - a F^(4)

    K = g^2 (M + m_c) / (M l),   K6 = K / I_theta,   a = g (M + m_c) / (M l)

The altitude is flat by itself (z, with u1 = (M + m_c)(g + z'') at the
linearization point).
"""

from __future__ import annotations

import numpy as np

from slungload.jit import njit
from slungload.params import P_G, P_I, P_L, P_M, P_MC, PhysicalParams

FLAG_ORDER = 6  # F, F', ..., F^(5): the flag that the state determines


@njit
def flat_gains(p):
    """(K, K6, a) of the flat chain for the parameter array `p` (`PhysicalParams.as_array`).

    K  = g^2 (M + m_c) / (M l)  [m/s^4/rad]  F^(4) = K (theta - alpha)
    K6 = K / I_theta                         torque gain of F^(6) = K6 tau - a F^(4)
    a  = g (M + m_c) / (M l)    [1/s^2]      the known term; sqrt(a) is the swing frequency at hover
    """
    M = p[P_M]
    l = p[P_L]
    g = p[P_G]
    mt = M + p[P_MC]
    return g * g * mt / (M * l), g * g * mt / (M * l * p[P_I]), g * mt / (M * l)


@njit
def flag_from_state(s, p, out):
    """Write (F, F', ..., F^(5)) of state `s` into `out` (length >= 6)."""
    l = p[P_L]
    g = p[P_G]
    K = flat_gains(p)[0]
    out[0] = s[0] - l * s[6]
    out[1] = s[1] - l * s[7]
    out[2] = g * s[6]
    out[3] = g * s[7]
    out[4] = K * (s[4] - s[6])
    out[5] = K * (s[5] - s[7])


@njit
def state_from_flag(F, z, zd, p, out):
    """Write the state consistent with flag `F` (length >= 6) and altitude (z, zd) into `out`."""
    l = p[P_L]
    g = p[P_G]
    K = flat_gains(p)[0]
    out[6] = F[2] / g
    out[7] = F[3] / g
    out[0] = F[0] + l * out[6]
    out[1] = F[1] + l * out[7]
    out[4] = out[6] + F[4] / K
    out[5] = out[7] + F[5] / K
    out[2] = z
    out[3] = zd


@njit
def torque_from_flag(F4, F6, p):
    """Pitch torque that produces F^(6) given F^(4): tau = (F^(6) + a F^(4)) / K6."""
    _, K6, a = flat_gains(p)
    return (F6 + a * F4) / K6


@njit
def thrust_from_flag(zdd, p):
    """Thrust of the linearized altitude dynamics: u1 = (M + m_c)(g + z'')."""
    return (p[P_M] + p[P_MC]) * (p[P_G] + zdd)


def flag(state, params: PhysicalParams) -> np.ndarray:
    """(F, F', ..., F^(5)) of a state, as a new array."""
    out = np.zeros(FLAG_ORDER)
    flag_from_state(np.asarray(state, dtype=np.float64), params.as_array(), out)
    return out


def state(F, z: float, zd: float, params: PhysicalParams) -> np.ndarray:
    """The state consistent with a flag (F, ..., F^(5)) and altitude (z, z'), as a new array."""
    out = np.zeros(8)
    state_from_flag(np.asarray(F, dtype=np.float64), float(z), float(zd), params.as_array(), out)
    return out
