"""An independent Euler-Lagrange derivation of the slung-load model with sympy (test reference).

The Lagrangian is written from the geometry alone.  Its equations of motion
``d/dt dL/dqd - dL/dq = Q`` are linear in the accelerations,
``Mq(q) qdd = b(q, qd, inputs)``; they are solved numerically at each call, not
in closed form, so they share no algebra with the closed forms of
`slungload.model`, the tension form of `slungload.plant` or the flatness maps.
Options transcribe the paper's Lagrangian as printed, for the errata tests.
"""

from functools import lru_cache

import numpy as np
import sympy as sp

_STATE = sp.symbols("x xd z zd th thd al ald")
_PARAMS = sp.symbols("M m_c l g I", positive=True)
_INPUTS = sp.symbols("u1 tau fx fz tq", real=True)


@lru_cache(maxsize=None)
def _mass_matrix_form(payload_inertia: bool, payload_potential: int):
    """Lambdified (Mq, b) of the Euler-Lagrange equations, both functions of (state, inputs, params)."""
    t = sp.symbols("t")
    M, mc, l, g, I = _PARAMS
    u1, tau, fx, fz, tq = _INPUTS
    x, z, th, al = (sp.Function(n)(t) for n in ("x", "z", "th", "al"))
    xp = x - l * sp.sin(al)
    zp = z - l * sp.cos(al)
    # Point-mass payload: no rotational inertia of its own (the paper's eq. (2) gives it I_theta alphad^2 / 2).
    K = (M * (x.diff(t) ** 2 + z.diff(t) ** 2) + I * th.diff(t) ** 2
         + mc * (xp.diff(t) ** 2 + zp.diff(t) ** 2)) / 2
    if payload_inertia:
        K += I * al.diff(t) ** 2 / 2
    # The payload hangs at height z - l cos(alpha): potential - m_c g l cos(alpha) (the paper's (4) flips it).
    U = (M + mc) * g * z - payload_potential * mc * g * l * sp.cos(al)
    L = K - U
    q = [x, z, th, al]
    # Generalized forces of the thrust along (sin th, cos th), the torque, and forces on the body.
    Q = [u1 * sp.sin(th) + fx, u1 * sp.cos(th) + fz, tau + tq, 0]
    eqs = [sp.diff(L.diff(qi.diff(t)), t) - L.diff(qi) - Qi for qi, Qi in zip(q, Q)]
    acc = sp.symbols("xdd zdd thdd aldd")
    subs = {qi.diff(t, 2): a for qi, a in zip(q, acc)}
    # Velocities before positions, so that derivatives are not clobbered.
    subs.update({qi.diff(t): v for qi, v in zip(q, _STATE[1::2])})
    eqs = [e.subs(subs).subs({qi: p for qi, p in zip(q, _STATE[0::2])}) for e in eqs]
    Mq, b = sp.linear_eq_to_matrix(eqs, acc)
    args = (_STATE, _INPUTS, _PARAMS)
    return sp.lambdify(args, Mq, "numpy"), sp.lambdify(args, b, "numpy"), b, args


def equations_of_motion(payload_inertia: bool = False, payload_potential: int = 1):
    """A numeric f(state, u1, tau, fx, fz, tq, M, m_c, l, g, I) -> state derivative (8 values).

    `payload_inertia`: the paper's eq. (2) as printed (a kinetic term I_theta alphad^2 / 2 for the point mass);
    `payload_potential = -1`: its eq. (4) as printed (the payload's potential with the opposite sign).
    """
    mass, rhs, _, _ = _mass_matrix_form(payload_inertia, payload_potential)

    def deriv(state, u1, tau, fx, fz, tq, M, mc, l, g, I):
        args = (tuple(state), (u1, tau, fx, fz, tq), (M, mc, l, g, I))
        xdd, zdd, thdd, aldd = np.linalg.solve(np.array(mass(*args), dtype=float),
                                               np.array(rhs(*args), dtype=float).ravel())
        return [state[1], xdd, state[3], zdd, state[5], thdd, state[7], aldd]

    return deriv


@lru_cache(maxsize=None)
def _rhs_jacobians():
    _, _, b, args = _mass_matrix_form(False, 1)
    u1, tau = _INPUTS[:2]
    return (sp.lambdify(args, b.jacobian(sp.Matrix(_STATE)), "numpy"),
            sp.lambdify(args, b.jacobian(sp.Matrix([u1, tau])), "numpy"))


def linearization(M, mc, l, g, I):
    """A (8 x 8), B (8 x 2) at hover for u = [u1 - (M + m_c) g, tau], from the derivation's Jacobians.

    Hover is an equilibrium (qdd = 0 and b = 0 there), so d(qdd) = Mq^-1 db exactly.
    """
    state = (0.0,) * 8
    args = (state, ((M + mc) * g, 0.0, 0.0, 0.0, 0.0), (M, mc, l, g, I))
    mass = np.array(_mass_matrix_form(False, 1)[0](*args), dtype=float)
    db_dx, db_du = (np.array(f(*args), dtype=float) for f in _rhs_jacobians())
    A = np.zeros((8, 8))
    B = np.zeros((8, 2))
    A[0::2] = np.eye(8)[1::2]  # d/dt of each coordinate is its velocity
    A[1::2] = np.linalg.solve(mass, db_dx)
    B[1::2] = np.linalg.solve(mass, db_du)
    return A, B
