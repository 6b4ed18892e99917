"""Nonlinear plant of the 3D world: a rigid-body quadrotor carrying a point mass on a taut cable.

Frames: NED world (gravity +g along Down), FRD body.  The state is the truth
log's layout (docs/model.md, "The 3D model")::

    p_n, p_e, p_d, v_n, v_e, v_d     vehicle position and velocity, NED [m, m/s]
    qw, qx, qy, qz                   attitude, body FRD to NED (v_ned = R(q) v_frd)
    wx, wy, wz                       body rates, FRD [rad/s]
    c_n, c_e, c_d                    unit cable vector, vehicle to payload, NED
    cd_n, cd_e, cd_d                 its rate [1/s]

The cable is attached at the vehicle's centre of mass, so it exerts no torque
and the rotational and translational motions couple only through the thrust
direction.  Inputs (the array `u`, layout `U_*`): collective thrust along body
-z [N], body torques FRD [N m], an external force on the vehicle and one on the
payload (NED [N]), and the wind (NED [m/s]) that the payload's quadratic drag
(`PhysicalParams3D.cd_L`) is relative to; all held over each step.

The equations are Newton's law on each body with the cable force along c,
the tension eliminated by the constraint c . c = 1 (`_cable`).  The tension
is returned, not enforced: a negative one means the real cable would go slack
and the model no longer holds (`cable_tension`; `rk4_steps` returns the least
tension seen over the steps).  Integration is fixed-step RK4 followed by a
projection back onto the constraints (`renormalize`).  `specific_force` (what
the IMU reads) and `payload_force` (the payload's force with its drag) are
what the sensors and the truth log need.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit
from slungload.params import P3_CDL, P3_JX, P3_JY, P3_JZ, P_G, P_L, P_M, P_MC, PhysicalParams3D

N_STATE = 19
# State layout: first index of each vector.
S_P, S_V, S_Q, S_W, S_C, S_CD = 0, 3, 6, 10, 13, 16
STATE_NAMES = ("p_n", "p_e", "p_d", "v_n", "v_e", "v_d", "qw", "qx", "qy", "qz", "wx", "wy", "wz",
               "c_n", "c_e", "c_d", "cd_n", "cd_e", "cd_d")
# Input layout: thrust [N], torques FRD [N m], force on the vehicle NED [N], on the payload NED [N], wind NED [m/s].
N_INPUT = 13
U_THRUST, U_TAU, U_FEXT, U_FL, U_WIND = 0, 1, 4, 7, 10


def inputs(thrust: float, tau=(0.0, 0.0, 0.0), f_ext=(0.0, 0.0, 0.0), f_L=(0.0, 0.0, 0.0),
           wind=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The input array of the kernels."""
    return np.array([thrust, *tau, *f_ext, *f_L, *wind], dtype=np.float64)


@njit(refcount=False)
def _payload_force(s, u, p):
    """The force on the payload other than gravity and the cable, NED [N]: f_L and the drag in the wind."""
    l = p[P_L]
    # Payload velocity relative to the air, and its quadratic drag.
    vr_n = s[3] + l * s[16] - u[U_WIND]
    vr_e = s[4] + l * s[17] - u[U_WIND + 1]
    vr_d = s[5] + l * s[18] - u[U_WIND + 2]
    k = p[P3_CDL] * math.sqrt(vr_n * vr_n + vr_e * vr_e + vr_d * vr_d)
    return u[U_FL] - k * vr_n, u[U_FL + 1] - k * vr_e, u[U_FL + 2] - k * vr_d


@njit(refcount=False)
def _cable(s, u, p):
    """The forces and the constraint: (F_n, F_e, F_d, a_n, a_e, a_d, lam, T).

    F: the force on the vehicle other than gravity and the cable (thrust + external), NED.
    a: (F_L / m_c - F / M) / l, the payload's acceleration relative to the vehicle, per unit cable length, without
    the cable force (gravity acts alike on both and drops out).
    lam = T (1/m_c + 1/M) / l, from c . c'' = -|c'|^2 (the second derivative of c . c = 1), divided by c . c so
    that the constraint's second derivative holds exactly even between the renormalizations.
    T: the cable tension [N] (positive: the cable pulls the payload toward the vehicle).
    """
    M = p[P_M]
    mc = p[P_MC]
    l = p[P_L]
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    # Body -z in NED: minus the third column of R(q / |q|).
    bn = -2.0 * (qx * qz + qw * qy) / n2
    be = -2.0 * (qy * qz - qw * qx) / n2
    bd = -(qw * qw - qx * qx - qy * qy + qz * qz) / n2
    u1 = u[U_THRUST]
    Fn = u1 * bn + u[U_FEXT]
    Fe = u1 * be + u[U_FEXT + 1]
    Fd = u1 * bd + u[U_FEXT + 2]
    c_n, c_e, c_d = s[13], s[14], s[15]
    cd_n, cd_e, cd_d = s[16], s[17], s[18]
    Ln, Le, Ld = _payload_force(s, u, p)
    an = (Ln / mc - Fn / M) / l
    ae = (Le / mc - Fe / M) / l
    ad = (Ld / mc - Fd / M) / l
    rate2 = cd_n * cd_n + cd_e * cd_e + cd_d * cd_d
    lam = (c_n * an + c_e * ae + c_d * ad + rate2) / (c_n * c_n + c_e * c_e + c_d * c_d)
    T = lam * l * M * mc / (M + mc)
    return Fn, Fe, Fd, an, ae, ad, lam, T


@njit(refcount=False)
def cable_tension(s, u, p):
    """Cable tension [N] for the taut-cable model; negative means the cable would go slack."""
    return _cable(s, u, p)[7]


@njit(refcount=False)
def payload_force(s, u, p, out):
    """Write into `out` (3,) the force on the payload other than gravity and the cable, NED [N]: f_L plus the drag."""
    out[0], out[1], out[2] = _payload_force(s, u, p)


@njit(refcount=False)
def specific_force(s, u, p, out):
    """Write into `out` (3,) what the vehicle's accelerometer reads, body FRD [m/s^2]: R^T (F + T c) / M.

    The acceleration minus gravity: thrust, external force and cable, not gravity (at hover (0, 0, -g)).
    """
    M = p[P_M]
    Fn, Fe, Fd, an, ae, ad, lam, T = _cable(s, u, p)
    fn = (Fn + T * s[13]) / M
    fe = (Fe + T * s[14]) / M
    fd = (Fd + T * s[15]) / M
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    # The columns of R(q / |q|) are the body axes in NED; R^T f is f along each.
    out[0] = ((n2 - 2.0 * (qy * qy + qz * qz)) * fn + 2.0 * (qx * qy + qw * qz) * fe
              + 2.0 * (qx * qz - qw * qy) * fd) / n2
    out[1] = (2.0 * (qx * qy - qw * qz) * fn + (n2 - 2.0 * (qx * qx + qz * qz)) * fe
              + 2.0 * (qy * qz + qw * qx) * fd) / n2
    out[2] = (2.0 * (qx * qz + qw * qy) * fn + 2.0 * (qy * qz - qw * qx) * fe
              + (n2 - 2.0 * (qx * qx + qy * qy)) * fd) / n2


@njit(refcount=False)
def derivatives(s, u, p, out):
    """Write ds/dt into `out` for state `s`, inputs `u` held constant."""
    M = p[P_M]
    Fn, Fe, Fd, an, ae, ad, lam, T = _cable(s, u, p)
    c_n, c_e, c_d = s[13], s[14], s[15]
    out[0] = s[3]
    out[1] = s[4]
    out[2] = s[5]
    # M v' = F + M g e_d + T c
    out[3] = (Fn + T * c_n) / M
    out[4] = (Fe + T * c_e) / M
    out[5] = (Fd + T * c_d) / M + p[P_G]
    # q' = q (x) (0, w) / 2
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    wx, wy, wz = s[10], s[11], s[12]
    out[6] = -0.5 * (qx * wx + qy * wy + qz * wz)
    out[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[8] = 0.5 * (qw * wy + qz * wx - qx * wz)
    out[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    # Euler: J w' = tau - w x J w (the cable, at the centre of mass, adds no torque).
    Jx, Jy, Jz = p[P3_JX], p[P3_JY], p[P3_JZ]
    out[10] = (u[U_TAU] - (Jz - Jy) * wy * wz) / Jx
    out[11] = (u[U_TAU + 1] - (Jx - Jz) * wz * wx) / Jy
    out[12] = (u[U_TAU + 2] - (Jy - Jx) * wx * wy) / Jz
    out[13] = s[16]
    out[14] = s[17]
    out[15] = s[18]
    # c'' = a - lam c: the transverse part of a, and the centripetal -|c'|^2 c.
    out[16] = an - lam * c_n
    out[17] = ae - lam * c_e
    out[18] = ad - lam * c_d


@njit(refcount=False)
def renormalize(s):
    """Project onto the constraints: |q| = 1, |c| = 1, c . cd = 0.

    RK4 keeps them only to its truncation error; without the projection the drift accumulates over long
    flights (a non-unit c changes the cable length).  Each projection is the nearest point: scale q and c,
    remove cd's component along c.
    """
    nq = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
    for i in range(6, 10):
        s[i] /= nq
    nc = math.sqrt(s[13] * s[13] + s[14] * s[14] + s[15] * s[15])
    for i in range(13, 16):
        s[i] /= nc
    along = s[13] * s[16] + s[14] * s[17] + s[15] * s[18]
    for i in range(3):
        s[16 + i] -= along * s[13 + i]


@njit(refcount=False)
def rk4_steps(s, u, p, dt, n, work):
    """Advance `s` in place by `n` RK4 steps of `dt`, renormalizing after each; `work` is a (5, 19) scratch array.

    Returns the least cable tension [N] at the start of the steps (negative: the taut-cable model was violated).
    """
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    tmp = work[4]
    t_min = math.inf
    for _ in range(n):
        T = cable_tension(s, u, p)
        if T < t_min:
            t_min = T
        derivatives(s, u, p, k1)
        for i in range(N_STATE):
            tmp[i] = s[i] + 0.5 * dt * k1[i]
        derivatives(tmp, u, p, k2)
        for i in range(N_STATE):
            tmp[i] = s[i] + 0.5 * dt * k2[i]
        derivatives(tmp, u, p, k3)
        for i in range(N_STATE):
            tmp[i] = s[i] + dt * k3[i]
        derivatives(tmp, u, p, k4)
        for i in range(N_STATE):
            s[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        renormalize(s)
    return t_min


class Plant3D:
    """The 3D world's vehicle: integrates the nonlinear model at a fixed rate.

    ``step(u, n)`` holds the input array `u` (`inputs`) for `n` plant steps.  The actuator limits are the
    caller's (the motors).  After each call, `tension_min` is the least tension over those steps and `slack`
    says whether it went negative.
    """

    def __init__(self, params: PhysicalParams3D, rate_hz: float, state=None):
        if rate_hz <= 0:
            raise ValueError("plant rate must be positive")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self._p = params.as_array()
        self._work = np.zeros((5, N_STATE))
        if state is None:
            state = hanging_at_rest()
        self.state = np.array(state, dtype=np.float64)
        if self.state.shape != (N_STATE,):
            raise ValueError(f"the 3D state has {N_STATE} entries, got shape {self.state.shape}")
        renormalize(self.state)
        self.t = 0.0
        self._steps = 0
        self.tension_min = math.inf

    def step(self, u, n: int = 1) -> float:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (N_INPUT,):
            raise ValueError(f"the 3D input has {N_INPUT} entries, got shape {u.shape}")
        self.tension_min = rk4_steps(self.state, u, self._p, self.dt, n, self._work)
        self._steps += n
        # Time from the step count, so long runs do not accumulate rounding.
        self.t = self._steps * self.dt
        return self.tension_min

    @property
    def slack(self) -> bool:
        """Whether the cable would have gone slack during the last `step` (the taut-cable model broke)."""
        return self.tension_min < 0.0


def hanging_at_rest(p_n: float = 0.0, p_e: float = 0.0, p_d: float = 0.0) -> np.ndarray:
    """Level, at rest, the payload straight below."""
    s = np.zeros(N_STATE)
    s[S_P:S_P + 3] = (p_n, p_e, p_d)
    s[S_Q] = 1.0
    s[S_C + 2] = 1.0
    return s


def mechanical_energy(s, p: PhysicalParams3D) -> float:
    """Kinetic (translational and rotational) plus potential energy of vehicle and payload [J], zero at p_d = 0."""
    v = np.asarray(s[S_V:S_V + 3])
    w = np.asarray(s[S_W:S_W + 3])
    v_L = v + p.l * np.asarray(s[S_CD:S_CD + 3])
    kinetic = 0.5 * p.M * v @ v + 0.5 * w @ (np.asarray(p.J) * w) + 0.5 * p.m_c * v_L @ v_L
    potential = -(p.M + p.m_c) * p.g * s[S_P + 2] - p.m_c * p.g * p.l * s[S_C + 2]
    return float(kinetic + potential)
