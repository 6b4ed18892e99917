"""An independent Euler-Lagrange derivation of the slung-load model with sympy (test reference)."""

from functools import lru_cache

import sympy as sp


@lru_cache(maxsize=2)
def equations_of_motion(payload_inertia: bool = False):
    """With `payload_inertia`, the paper's eq. (2) as printed (a term I_theta alphad^2 / 2 for the point mass).

    Return a numeric function f(state, u1, tau, fx, fz, tq, M, m_c, l, g, I) -> state derivative."""
    t = sp.symbols("t")
    M, mc, l, g, I, u1, tau, fx, fz, tq = sp.symbols("M m_c l g I u1 tau fx fz tq", real=True)
    x, z, th, al = (sp.Function(n)(t) for n in ("x", "z", "th", "al"))
    xp = x - l * sp.sin(al)
    zp = z - l * sp.cos(al)
    # Point-mass payload: no rotational inertia term (erratum in the paper's eq. (2)).
    K = (M * (x.diff(t) ** 2 + z.diff(t) ** 2) + I * th.diff(t) ** 2
         + mc * (xp.diff(t) ** 2 + zp.diff(t) ** 2)) / 2
    if payload_inertia:
        K += I * al.diff(t) ** 2 / 2
    U = (M + mc) * g * z - mc * g * l * sp.cos(al)
    L = K - U
    q = [x, z, th, al]
    # Generalized forces of the thrust along (sin th, cos th), the torque, and forces on the body.
    Q = [u1 * sp.sin(th) + fx, u1 * sp.cos(th) + fz, tau + tq, 0]
    eqs = [sp.diff(L.diff(qi.diff(t)), t) - L.diff(qi) - Qi for qi, Qi in zip(q, Q)]
    acc = [qi.diff(t, 2) for qi in q]
    sol = sp.solve(eqs, acc, dict=True)[0]
    names = sp.symbols("x xd z zd th thd al ald")
    subs = {}
    for qi, pos, vel in zip(q, names[0::2], names[1::2]):
        subs[qi.diff(t)] = vel
        subs[qi] = pos
    # Substitute velocities before positions so derivatives are not clobbered.
    exprs = []
    for a in acc:
        e = sol[a]
        for qi, pos, vel in zip(q, names[0::2], names[1::2]):
            e = e.subs(qi.diff(t), vel)
        for qi, pos in zip(q, names[0::2]):
            e = e.subs(qi, pos)
        exprs.append(sp.simplify(e))
    f = sp.lambdify((names, u1, tau, fx, fz, tq, M, mc, l, g, I), exprs, "math")

    def deriv(state, u1_, tau_, fx_, fz_, tq_, M_, mc_, l_, g_, I_):
        xdd, zdd, thdd, aldd = f(tuple(state), u1_, tau_, fx_, fz_, tq_, M_, mc_, l_, g_, I_)
        return [state[1], xdd, state[3], zdd, state[5], thdd, state[7], aldd]

    return deriv
