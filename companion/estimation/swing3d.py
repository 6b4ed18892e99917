"""The payload's swing in 3D without a cable sensor: both cable angles, their rates, the payload mass and a
force on the body from the IMU, fusing a payload sensor and payload position reports when there are any.

The 3D counterpart of `companion.estimation.swing` (the planar filter); the equations, what is observable and
what wind does are in docs/estimation.md. In short, with f the specific force the accelerometer reads (NED,
after the attitude), c the unit cable vector (vehicle to payload) and no force on the payload but gravity and
the cable (`slungload.plant3d`, (3D-3)):

    c'' = -(I - c c^T) f / l - abs(cd)^2 c                       the pendulum driven by the measured f
    T   = m_c (l abs(cd)^2 - f . c)                              the tension
    M f = -u1 R e3 + M b + T c                                   the vehicle, b a force on the body over M

`Swing3DEstimator` is an extended Kalman filter on 15 states (layout `X_*`): the cable vector's North and East
components and their rates (c_d = +sqrt(1 - c_n^2 - c_e^2): the payload below the vehicle, singular only with
a horizontal cable), the payload mass m_c (a random walk), the body force b over M (North and East, random
walks), the vehicle's velocity (NED), the accelerometer's bias (FRD, random walks) and a force on the payload
over m_c (North and East, a random walk, off by default: only the payload sensor or positions see it). Each IMU sample
propagates the pendulum and the velocity with the measured specific force (midpoint rule) and updates on the
reading across the thrust axis (and along it when the commanded thrust is known: that is what makes m_c
observable). The vehicle's velocity (the autopilot's), the payload sensor's two angles (asin(c_n),
asin(c_e), and optionally their rates) and the payload's position relative to the vehicle (l c) are late
measurements: every IMU step is kept for `history_s` (its inputs, the state and covariance before it, and the
late measurements attached to it) and a late measurement rewinds to the step nearest its sample time and
replays from there. The hot path allocates nothing: the history and scratch arrays are made once and the
kernels (numba, `slungload.jit`) write into them; `update` returns the preallocated output array (layout
`E_*`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slungload.jit import njit
from slungload.params import P_G, P_L, P_M, P_MC

# State layout.
N_X = 15
X_CN, X_CE, X_CDN, X_CDE, X_MC, X_BN, X_BE, X_VN, X_VE, X_VD, X_AX, X_AY, X_AZ, X_LN, X_LE = range(N_X)
# A step's inputs: time [s], attitude (w, x, y, z, FRD -> NED), specific force FRD [m/s^2], thrust [N] or NaN,
N_U = 10
U_T, U_Q, U_F, U_THRUST, U_DT = 0, 1, 5, 8, 9  # U_DT: time since the previous step, 0 at a start
# Late measurements attached to a step: each slot is (values..., time offset from the step [s], present flag).
N_ZV, N_ZA, N_ZP = 5, 6, 5  # velocity (3), angles (2) and rates (2, NaN if absent), relative position (3)
# Filter parameters (`_par`): the model, the noises (1-sigma; densities per sqrt(s)) and the initial sigmas.
N_PAR = 18
(Q_M, Q_MC, Q_L, Q_G, Q_SF, Q_Q, Q_QM, Q_QB, Q_QA, Q_SV, Q_SANG, Q_SRATE, Q_SP, Q_SU, Q_SMC0, Q_SA0,
 Q_GATE, Q_QL) = range(N_PAR)
# Outputs (`Swing3DEstimator.out`).
N_E = 26
(E_ALPHA_N, E_ALPHA_E, E_ALPHAD_N, E_ALPHAD_E, E_ALPHA_PN, E_ALPHA_PE, E_ALPHAD_PN, E_ALPHAD_PE, E_MC, E_FORCE_N,
 E_FORCE_E, E_SIG_ALPHA_N, E_SIG_ALPHA_E, E_SIG_ALPHAD_N, E_SIG_ALPHAD_E, E_SIG_ALPHA_PN, E_SIG_ALPHA_PE,
 E_SIG_MC, E_SIG_FORCE_N, E_SIG_FORCE_E, E_BIAS_X, E_BIAS_Y, E_BIAS_Z, E_T, E_PFORCE_N, E_PFORCE_E) = range(N_E)
# The cable is kept this far from horizontal (c_n^2 + c_e^2 <= C_MAX^2), where the coordinates are singular.
C_MAX = 0.97


@njit(refcount=False)
def _dcm(u, R):
    """R (3, 3) of the step inputs' attitude quaternion (normalized): v_ned = R v_frd."""
    w, x, y, z = u[U_Q], u[U_Q + 1], u[U_Q + 2], u[U_Q + 3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(refcount=False)
def down(c_n, c_e):
    """c_d of the unit cable vector, the payload below the vehicle."""
    return math.sqrt(max(1.0 - c_n * c_n - c_e * c_e, 1e-12))


@njit(refcount=False)
def cable_acceleration(c_n, c_e, cd_n, cd_e, f_n, f_e, f_d, l):
    """(c_n'', c_e''): the pendulum under the specific force f (NED), c'' = -(I - c c^T) f / l - abs(cd)^2 c."""
    c_d = down(c_n, c_e)
    cd_d = -(c_n * cd_n + c_e * cd_e) / c_d
    r2 = cd_n * cd_n + cd_e * cd_e + cd_d * cd_d
    fc = f_n * c_n + f_e * c_e + f_d * c_d
    return -(f_n - fc * c_n) / l - r2 * c_n, -(f_e - fc * c_e) / l - r2 * c_e


@njit(refcount=False)
def _pendulum_step(x0, x1, x2, x3, f_n, f_e, f_d, l, dt):
    """The cable's (c_n, c_e, cd_n, cd_e) after dt under a held specific force (midpoint rule)."""
    a0, a1 = cable_acceleration(x0, x1, x2, x3, f_n, f_e, f_d, l)
    m0, m1, m2, m3 = x0 + 0.5 * dt * x2, x1 + 0.5 * dt * x3, x2 + 0.5 * dt * a0, x3 + 0.5 * dt * a1
    b0, b1 = cable_acceleration(m0, m1, m2, m3, f_n, f_e, f_d, l)
    return x0 + dt * m2, x1 + dt * m3, x2 + dt * b0, x3 + dt * b1


@njit(refcount=False)
def imu_measurement(x, R, f_z, thrust, M, l, out):
    """What the accelerometer reads at state x, FRD [m/s^2], into out (3,): across the thrust axis (out[0:2])
    with the measured `f_z` in the tension; with a finite `thrust` [N] all three from the thrust instead.

    f_true = f - bias; along body axis i, M f_true_i = -u1 [i = z] + M b_i + T c_i with T = m_c s,
    s = l abs(cd)^2 - f_true . c + a_L . c (a_L the force on the payload over m_c), solved for s.
    """
    c_n, c_e, cd_n, cd_e = x[X_CN], x[X_CE], x[X_CDN], x[X_CDE]
    c_d = down(c_n, c_e)
    cd_d = -(c_n * cd_n + c_e * cd_e) / c_d
    r2 = cd_n * cd_n + cd_e * cd_e + cd_d * cd_d
    # The cable and the body force in the body frame (R^T).
    c1 = R[0, 0] * c_n + R[1, 0] * c_e + R[2, 0] * c_d
    c2 = R[0, 1] * c_n + R[1, 1] * c_e + R[2, 1] * c_d
    c3 = R[0, 2] * c_n + R[1, 2] * c_e + R[2, 2] * c_d
    b1 = R[0, 0] * x[X_BN] + R[1, 0] * x[X_BE]
    b2 = R[0, 1] * x[X_BN] + R[1, 1] * x[X_BE]
    b3 = R[0, 2] * x[X_BN] + R[1, 2] * x[X_BE]
    k = x[X_MC] / M
    pull = l * r2 + x[X_LN] * c_n + x[X_LE] * c_e  # the tension over m_c but for f: the swing and the payload force
    if math.isnan(thrust):
        s = (pull - (f_z - x[X_AZ]) * c3 - b1 * c1 - b2 * c2) / (1.0 + k * (c1 * c1 + c2 * c2))
        out[2] = f_z
    else:
        s = (pull - b1 * c1 - b2 * c2 - b3 * c3 + thrust * c3 / M) / (1.0 + k)
        out[2] = x[X_AZ] + b3 - thrust / M + k * s * c3
    out[0] = x[X_AX] + b1 + k * s * c1
    out[1] = x[X_AY] + b2 + k * s * c2


@njit(refcount=False)
def _scalar_update(x, P, H, innov, r, PH):
    """The Kalman update of x, P by one scalar measurement with Jacobian row H (N_X,), innovation, variance r."""
    S = r
    for i in range(N_X):
        acc = 0.0
        for j in range(N_X):
            acc += P[i, j] * H[j]
        PH[i] = acc
        S += H[i] * acc
    for i in range(N_X):
        x[i] += PH[i] * innov / S
    for i in range(N_X):
        for j in range(N_X):
            P[i, j] -= PH[i] * PH[j] / S


@njit(refcount=False)
def _keep_hanging(x):
    n2 = x[X_CN] * x[X_CN] + x[X_CE] * x[X_CE]
    if n2 > C_MAX * C_MAX:
        s = C_MAX / math.sqrt(n2)
        x[X_CN] *= s
        x[X_CE] *= s
    if x[X_MC] < 1e-3:
        x[X_MC] = 1e-3


@njit(refcount=False)
def _start(u, par, x, P, R):
    """Start from one IMU sample: at rest, no force on the body, the cable's pull read across the thrust axis."""
    _dcm(u, R)
    mc = par[Q_MC]
    g = max(-u[U_F + 2], 1.0)
    k = mc / par[Q_M]
    # At rest f_i = k g c_i across the thrust axis (body), then to NED.
    c1 = max(-0.9, min(0.9, u[U_F] / (k * g)))
    c2 = max(-0.9, min(0.9, u[U_F + 1] / (k * g)))
    c3 = math.sqrt(1.0 - c1 * c1 - c2 * c2)
    for i in range(N_X):
        x[i] = 0.0
        for j in range(N_X):
            P[i, j] = 0.0
    x[X_CN] = R[0, 0] * c1 + R[0, 1] * c2 + R[0, 2] * c3
    x[X_CE] = R[1, 0] * c1 + R[1, 1] * c2 + R[1, 2] * c3
    x[X_MC] = mc
    _keep_hanging(x)
    P[X_CN, X_CN] = P[X_CE, X_CE] = 0.1 ** 2
    P[X_CDN, X_CDN] = P[X_CDE, X_CDE] = 0.5 ** 2
    P[X_MC, X_MC] = par[Q_SMC0] ** 2
    P[X_BN, X_BN] = P[X_BE, X_BE] = (0.2 * g) ** 2
    P[X_VN, X_VN] = P[X_VE, X_VE] = P[X_VD, X_VD] = 10.0 ** 2
    P[X_AX, X_AX] = P[X_AY, X_AY] = P[X_AZ, X_AZ] = par[Q_SA0] ** 2


@njit(refcount=False)
def _predict(u, par, x, P, R, F, FP):
    """Propagate x, P over the step's dt with its specific force: the pendulum, the velocity, the random walks."""
    dt, l = u[U_DT], par[Q_L]
    f1, f2, f3 = u[U_F] - x[X_AX], u[U_F + 1] - x[X_AY], u[U_F + 2] - x[X_AZ]
    f_n = R[0, 0] * f1 + R[0, 1] * f2 + R[0, 2] * f3
    f_e = R[1, 0] * f1 + R[1, 1] * f2 + R[1, 2] * f3
    f_d = R[2, 0] * f1 + R[2, 1] * f2 + R[2, 2] * f3
    x0, x1, x2, x3 = x[X_CN], x[X_CE], x[X_CDN], x[X_CDE]
    # The pendulum feels the specific force less the payload's own (over m_c).
    p_n, p_e = f_n - x[X_LN], f_e - x[X_LE]
    n0, n1, n2, n3 = _pendulum_step(x0, x1, x2, x3, p_n, p_e, f_d, l, dt)
    for i in range(N_X):
        for j in range(N_X):
            F[i, j] = 0.0
        F[i, i] = 1.0
    # The pendulum's Jacobian by forward differences: on its own state, and on the accelerometer bias (which
    # moves f by -R e_j).
    eps = 1e-7
    for j in range(4):
        y0, y1, y2, y3 = _pendulum_step(x0 + (eps if j == 0 else 0.0), x1 + (eps if j == 1 else 0.0),
                                        x2 + (eps if j == 2 else 0.0), x3 + (eps if j == 3 else 0.0),
                                        p_n, p_e, f_d, l, dt)
        F[0, j], F[1, j], F[2, j], F[3, j] = (y0 - n0) / eps, (y1 - n1) / eps, (y2 - n2) / eps, (y3 - n3) / eps
    for j in range(3):
        y0, y1, y2, y3 = _pendulum_step(x0, x1, x2, x3, p_n - eps * R[0, j], p_e - eps * R[1, j],
                                        f_d - eps * R[2, j], l, dt)
        F[0, X_AX + j], F[1, X_AX + j] = (y0 - n0) / eps, (y1 - n1) / eps
        F[2, X_AX + j], F[3, X_AX + j] = (y2 - n2) / eps, (y3 - n3) / eps
        for i in range(3):
            F[X_VN + i, X_AX + j] = -dt * R[i, j]
    for j in range(2):
        y0, y1, y2, y3 = _pendulum_step(x0, x1, x2, x3, p_n - (eps if j == 0 else 0.0),
                                        p_e - (eps if j == 1 else 0.0), f_d, l, dt)
        F[0, X_LN + j], F[1, X_LN + j] = (y0 - n0) / eps, (y1 - n1) / eps
        F[2, X_LN + j], F[3, X_LN + j] = (y2 - n2) / eps, (y3 - n3) / eps
    x[X_CN], x[X_CE], x[X_CDN], x[X_CDE] = n0, n1, n2, n3
    x[X_VN] += dt * f_n
    x[X_VE] += dt * f_e
    x[X_VD] += dt * (f_d + par[Q_G])
    # P <- F P F^T
    for i in range(N_X):
        for j in range(N_X):
            acc = 0.0
            for m in range(N_X):
                acc += F[i, m] * P[m, j]
            FP[i, j] = acc
    for i in range(N_X):
        for j in range(i, N_X):
            acc = 0.0
            for m in range(N_X):
                acc += FP[i, m] * F[j, m]
            P[i, j] = acc
            P[j, i] = acc
    # The accelerometer's noise drives the pendulum and the velocity as a bias would over the step.
    sf2 = par[Q_SF] * par[Q_SF]
    for i in range(N_X):
        if X_MC <= i < X_VN or i >= X_AX:
            continue
        for j in range(N_X):
            if X_MC <= j < X_VN or j >= X_AX:
                continue
            P[i, j] += sf2 * (F[i, X_AX] * F[j, X_AX] + F[i, X_AY] * F[j, X_AY] + F[i, X_AZ] * F[j, X_AZ])
    # Unmodelled angular acceleration of the cable (white, density q), per axis.
    q = par[Q_Q] * par[Q_Q]
    for a in range(2):
        P[X_CN + a, X_CN + a] += q * dt * dt * dt / 4.0
        P[X_CN + a, X_CDN + a] += q * dt * dt / 2.0
        P[X_CDN + a, X_CN + a] += q * dt * dt / 2.0
        P[X_CDN + a, X_CDN + a] += q * dt
    P[X_MC, X_MC] += par[Q_QM] * par[Q_QM] * dt
    for a in range(2):
        P[X_BN + a, X_BN + a] += par[Q_QB] * par[Q_QB] * dt
    for a in range(3):
        P[X_AX + a, X_AX + a] += par[Q_QA] * par[Q_QA] * dt
    for a in range(2):
        P[X_LN + a, X_LN + a] += par[Q_QL] * par[Q_QL] * dt


@njit(refcount=False)
def _fuse(x, P, Hm, hz, z, r, nrow, x0, PH):
    """Sequential scalar updates by the rows of a measurement linearized at x0 (h(x0) = hz, Jacobian Hm): the
    batch update with a diagonal noise r, without inverting a matrix."""
    for i in range(N_X):
        x0[i] = x[i]
    for k in range(nrow):
        innov = z[k] - hz[k]
        for j in range(N_X):
            innov -= Hm[k, j] * (x[j] - x0[j])
        _scalar_update(x, P, Hm[k], innov, r[k], PH)


@njit(refcount=False)
def _angles_h(x, tau, out):
    """The payload sensor's (asin(c_n), asin(c_e)) tau after the step, and their rates."""
    c_n, c_e = x[X_CN] + tau * x[X_CDN], x[X_CE] + tau * x[X_CDE]
    out[0] = math.asin(max(-1.0, min(1.0, c_n)))
    out[1] = math.asin(max(-1.0, min(1.0, c_e)))
    out[2] = x[X_CDN] / math.sqrt(max(1.0 - c_n * c_n, 1e-12))
    out[3] = x[X_CDE] / math.sqrt(max(1.0 - c_e * c_e, 1e-12))


@njit(refcount=False)
def _position_h(x, tau, l, out):
    """The payload's position relative to the vehicle, l c, tau after the step, NED [m]."""
    c_n, c_e = x[X_CN], x[X_CE]
    c_d = down(c_n, c_e)
    cd_d = -(c_n * x[X_CDN] + c_e * x[X_CDE]) / c_d
    out[0] = l * (c_n + tau * x[X_CDN])
    out[1] = l * (c_e + tau * x[X_CDE])
    out[2] = l * (c_d + tau * cd_d)


@njit(refcount=False)
def _jacobian(kind, x, u, R, par, tau, hz, Hm, nrow, xp, hp):
    """hz = h(x) and its Jacobian Hm by forward differences, for a measurement kind (0 IMU, 1 angles,
    2 position)."""
    for j in range(-1, N_X):
        for i in range(N_X):
            xp[i] = x[i]
        eps = 1e-7
        if j >= 0:
            xp[j] += eps
        out = hz if j < 0 else hp
        if kind == 0:
            imu_measurement(xp, R, u[U_F + 2], u[U_THRUST], par[Q_M], par[Q_L], out)
        elif kind == 1:
            _angles_h(xp, tau, out)
        else:
            _position_h(xp, tau, par[Q_L], out)
        if j >= 0:
            for k in range(nrow):
                Hm[k, j] = (hp[k] - hz[k]) / eps


@njit(refcount=False)
def _open_for_a_new_force(P, Hm, hz, z, r, gate, PH):
    """A reading across the thrust axis farther than `gate` sigma from its prediction: the force on the body
    changed (a gust; a random walk would take seconds to follow a step, the excess read as swing meanwhile).
    Grow the body force's covariance along that reading's direction by the excess, so that it takes the step."""
    if gate <= 0.0:
        return
    for k in range(2):
        S = r[k]
        for i in range(N_X):
            acc = 0.0
            for j in range(N_X):
                acc += P[i, j] * Hm[k, j]
            S += Hm[k, i] * acc
        nu2 = (z[k] - hz[k]) ** 2
        h0, h1 = Hm[k, X_BN], Hm[k, X_BE]
        hh = h0 * h0 + h1 * h1
        if nu2 > gate * gate * S and hh > 0.0:
            w = (nu2 - S) / (hh * hh)
            P[X_BN, X_BN] += w * h0 * h0
            P[X_BN, X_BE] += w * h0 * h1
            P[X_BE, X_BN] += w * h0 * h1
            P[X_BE, X_BE] += w * h1 * h1


@njit(refcount=False)
def _step(u, zv, za, zp, par, x, P, R, F, FP, Hm, hz, hp, z, r, x0, xp, PH):
    """One IMU step: predict over its dt, update on the accelerometer, then on the late measurements attached."""
    _dcm(u, R)
    if u[U_DT] > 0.0:
        _predict(u, par, x, P, R, F, FP)
    sf2 = par[Q_SF] * par[Q_SF]
    nrow = 2 if math.isnan(u[U_THRUST]) else 3
    _jacobian(0, x, u, R, par, 0.0, hz, Hm, nrow, xp, hp)
    for k in range(3):
        z[k] = u[U_F + k]
        r[k] = sf2
    r[2] += (par[Q_SU] / par[Q_M]) ** 2
    _open_for_a_new_force(P, Hm, hz, z, r, par[Q_GATE], PH)
    _fuse(x, P, Hm, hz, z, r, nrow, x0, PH)
    if zv[4] > 0.0:
        for k in range(3):
            hz[k] = x[X_VN + k]
            z[k] = zv[k]
            r[k] = par[Q_SV] * par[Q_SV]
            for j in range(N_X):
                Hm[k, j] = 1.0 if j == X_VN + k else 0.0
        _fuse(x, P, Hm, hz, z, r, 3, x0, PH)
    if za[5] > 0.0:
        nrow = 2 if math.isnan(za[2]) else 4
        _jacobian(1, x, u, R, par, za[4], hz, Hm, nrow, xp, hp)
        for k in range(nrow):
            z[k] = za[k]
            r[k] = par[Q_SANG] ** 2 if k < 2 else par[Q_SRATE] ** 2
        _fuse(x, P, Hm, hz, z, r, nrow, x0, PH)
    if zp[4] > 0.0:
        _jacobian(2, x, u, R, par, zp[3], hz, Hm, 3, xp, hp)
        for k in range(3):
            z[k] = zp[k]
            r[k] = par[Q_SP] * par[Q_SP]
        _fuse(x, P, Hm, hz, z, r, 3, x0, PH)
    _keep_hanging(x)


@njit(refcount=False)
def _replay(i0, first, n, cap, U, SX, SP, ZV, ZA, ZP, par, x, P, R, F, FP, Hm, hz, hp, z, r, x0, xp, PH):
    """Run the steps i0..n-1 of the history (ring of `cap`, oldest at `first`) from the state before step i0,
    saving the state before each later step."""
    k = (first + i0) % cap
    for i in range(N_X):
        x[i] = SX[k, i]
        for j in range(N_X):
            P[i, j] = SP[k, i, j]
    for s in range(i0, n):
        k = (first + s) % cap
        _step(U[k], ZV[k], ZA[k], ZP[k], par, x, P, R, F, FP, Hm, hz, hp, z, r, x0, xp, PH)
        if s + 1 < n:
            kn = (k + 1) % cap
            for i in range(N_X):
                SX[kn, i] = x[i]
                for j in range(N_X):
                    SP[kn, i, j] = P[i, j]


@njit(refcount=False)
def _nearest(U, first, n, cap, t):
    """The history step nearest time t (-1 if t is older than the oldest step by more than half a step)."""
    s = n - 1
    while s > 0 and U[(first + s) % cap, U_T] > t:
        s -= 1
    t_s = U[(first + s) % cap, U_T]
    if t < t_s:
        dt = U[(first + 1) % cap, U_DT] if n > 1 else 0.0
        return 0 if t_s - t <= 0.5 * dt else -1
    if s + 1 < n and U[(first + s + 1) % cap, U_T] - t < t - t_s:
        return s + 1
    return s


@njit(refcount=False)
def _outputs(x, P, par, t, out):
    """The estimate's outputs (layout E_*) from x, P, first-order uncertainties."""
    c_n, c_e, cd_n, cd_e = x[X_CN], x[X_CE], x[X_CDN], x[X_CDE]
    c_d = down(c_n, c_e)
    cd_d = -(c_n * cd_n + c_e * cd_e) / c_d
    for a in range(2):
        c, cd = x[X_CN + a], x[X_CDN + a]
        w = 1.0 - c * c
        out[E_ALPHA_N + a] = math.asin(c)
        out[E_ALPHAD_N + a] = cd / math.sqrt(w)
        out[E_SIG_ALPHA_N + a] = math.sqrt(max(P[X_CN + a, X_CN + a], 0.0) / w)
        # d/dt asin(c) = cd / sqrt(1 - c^2): gradient (cd c / w^1.5, 1 / sqrt(w)) on (c, cd)
        g0, g1 = cd * c / w ** 1.5, 1.0 / math.sqrt(w)
        v = (g0 * g0 * P[X_CN + a, X_CN + a] + 2.0 * g0 * g1 * P[X_CN + a, X_CDN + a]
             + g1 * g1 * P[X_CDN + a, X_CDN + a])
        out[E_SIG_ALPHAD_N + a] = math.sqrt(max(v, 0.0))
        # The per-axis paper angle atan2(-c_a, c_d) and its rate; its gradient on (c_a, c_other).
        o = x[X_CE - a]
        den = c * c + c_d * c_d
        out[E_ALPHA_PN + a] = math.atan2(-c, c_d)
        out[E_ALPHAD_PN + a] = (c * cd_d - c_d * cd) / den
        g0 = (-c_d - c * c / c_d) / den
        g1 = -c * o / c_d / den
        ia, io = X_CN + a, X_CE - a
        v = g0 * g0 * P[ia, ia] + 2.0 * g0 * g1 * P[ia, io] + g1 * g1 * P[io, io]
        out[E_SIG_ALPHA_PN + a] = math.sqrt(max(v, 0.0))
        out[E_FORCE_N + a] = par[Q_M] * x[X_BN + a]
        out[E_SIG_FORCE_N + a] = par[Q_M] * math.sqrt(max(P[X_BN + a, X_BN + a], 0.0))
    out[E_MC] = x[X_MC]
    out[E_SIG_MC] = math.sqrt(max(P[X_MC, X_MC], 0.0))
    for a in range(3):
        out[E_BIAS_X + a] = x[X_AX + a]
    out[E_T] = t
    out[E_PFORCE_N] = x[X_MC] * x[X_LN]
    out[E_PFORCE_E] = x[X_MC] * x[X_LE]


@dataclass
class Swing3DEstimate:
    """One estimate (`Swing3DEstimator.estimate`): angles [rad], rates [rad/s], mass [kg], forces [N]."""

    t: float
    alpha_n: float  # asin(c_n): positive with the payload north of the vehicle
    alpha_e: float  # asin(c_e)
    alphad_n: float
    alphad_e: float
    alpha_pn: float  # the North channel's paper angle atan2(-c_n, c_d)
    alpha_pe: float  # the East channel's atan2(-c_e, c_d)
    alphad_pn: float
    alphad_pe: float
    m_c: float
    force_n: float  # the force on the body, NED [N]
    force_e: float
    sigma_alpha_n: float
    sigma_alpha_e: float
    sigma_alphad_n: float
    sigma_alphad_e: float
    sigma_alpha_pn: float
    sigma_alpha_pe: float
    sigma_m_c: float
    sigma_force_n: float
    sigma_force_e: float
    accel_bias: tuple  # the accelerometer's bias, FRD [m/s^2]
    payload_force_n: float  # the force on the payload but gravity and the cable (its drag), NED [N]
    payload_force_e: float


class Swing3DEstimator:
    """The 3D swing EKF (module docstring). Times are the autopilot's sample times [s].

    `update(t, q, f_frd, thrust)` per IMU sample (HIGHRES_IMU's xacc, yacc, zacc; the attitude at that time;
    the thrust the companion commanded [N], NaN if unknown) returns `out` (layout `E_*`, overwritten by the next
    call). The late measurements: `fuse_velocity(t, v_ned)` (LOCAL_POSITION_NED), `fuse_angles(t, alpha_n,
    alpha_e, rate_n, rate_e)` (the payload sensor's DEBUG_VECT "PAYLOAD" / "PAYLOAD_R"; rates NaN if absent),
    `fuse_payload_position(t, r_ned)` (the payload's position minus the vehicle's, NED [m]). `sensor_delay_s` and
    `position_delay_s` are the latencies that their time stamps do not show (subtracted from t). A measurement
    older than the history is dropped (`dropped` counts them); `use_thrust`, `fuse_sensor`, `fuse_position`
    False ignore the thrust, the sensor, the positions (the fuse_ methods then return False).
    """

    def __init__(self, model_p, *, accel_noise: float, process_noise: float, bias_noise: float,
                 mass_noise: float, mass_sigma: float, accel_bias_noise: float, accel_bias_sigma: float,
                 velocity_noise: float, sensor_noise: float, sensor_rate_noise: float, position_noise: float,
                 thrust_noise: float, payload_force_noise: float = 0.0, force_gate: float = 4.0,
                 use_thrust: bool = True, fuse_sensor: bool = True,
                 fuse_position: bool = True, sensor_delay_s: float = 0.0,
                 position_delay_s: float = 0.0, history_s: float = 0.5, max_rate_hz: float = 1000.0,
                 max_dt: float = 0.1):
        p = np.zeros(N_PAR)
        p[Q_M], p[Q_MC], p[Q_L], p[Q_G] = model_p[P_M], model_p[P_MC], model_p[P_L], model_p[P_G]
        p[Q_SF], p[Q_Q], p[Q_QM], p[Q_QB], p[Q_QA] = (accel_noise, process_noise, mass_noise, bias_noise,
                                                      accel_bias_noise)
        p[Q_SV], p[Q_SANG], p[Q_SRATE], p[Q_SP], p[Q_SU] = (velocity_noise, sensor_noise, sensor_rate_noise,
                                                            position_noise, thrust_noise)
        p[Q_SMC0], p[Q_SA0], p[Q_GATE] = mass_sigma, accel_bias_sigma, force_gate
        p[Q_QL] = payload_force_noise / p[Q_MC]  # the state is over m_c
        self._par = p
        self.sensor_delay_s, self.position_delay_s, self.max_dt = sensor_delay_s, position_delay_s, max_dt
        self.use_thrust, self.fuse_sensor, self.fuse_position = use_thrust, fuse_sensor, fuse_position
        cap = int(math.ceil(history_s * max_rate_hz)) + 1
        self._cap, self._first, self._n = cap, 0, 0
        self._U = np.zeros((cap, N_U))
        self._SX = np.zeros((cap, N_X))
        self._SP = np.zeros((cap, N_X, N_X))
        self._ZV = np.zeros((cap, N_ZV))
        self._ZA = np.zeros((cap, N_ZA))
        self._ZP = np.zeros((cap, N_ZP))
        self.x = np.zeros(N_X)
        self.P = np.zeros((N_X, N_X))
        # Scratch of the kernels.
        self._R = np.zeros((3, 3))
        self._F = np.zeros((N_X, N_X))
        self._FP = np.zeros((N_X, N_X))
        self._Hm = np.zeros((4, N_X))
        self._hz, self._hp, self._z, self._r = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4)
        self._x0, self._xp, self._PH = np.zeros(N_X), np.zeros(N_X), np.zeros(N_X)
        self.out = np.full(N_E, np.nan)
        self.dropped = 0

    @classmethod
    def from_config(cls, model_p, est) -> Swing3DEstimator:
        """The estimator of an `[estimator]` table (slungload.io.schema.Estimator)."""
        return cls(model_p, accel_noise=est.accel_noise, process_noise=est.process_noise,
                   bias_noise=est.bias_noise, mass_noise=est.mass_noise, mass_sigma=est.mass_sigma,
                   accel_bias_noise=est.accel_bias_noise, accel_bias_sigma=est.accel_bias_sigma,
                   velocity_noise=est.velocity_noise, sensor_noise=est.sensor_noise,
                   sensor_rate_noise=est.sensor_rate_noise, position_noise=est.position_noise,
                   thrust_noise=est.thrust_noise, payload_force_noise=est.payload_force_noise,
                   force_gate=est.force_gate, use_thrust=est.use_thrust,
                   fuse_sensor=est.fuse_sensor, fuse_position=est.fuse_position, sensor_delay_s=est.sensor_delay_s,
                   position_delay_s=est.position_delay_s, history_s=est.history_s)

    def _kernel_args(self):
        return (self._U, self._SX, self._SP, self._ZV, self._ZA, self._ZP, self._par, self.x, self.P, self._R,
                self._F, self._FP, self._Hm, self._hz, self._hp, self._z, self._r, self._x0, self._xp, self._PH)

    def update(self, t: float, q, f_frd, thrust: float = math.nan) -> np.ndarray:
        """One IMU sample: q (w, x, y, z) FRD -> NED, f_frd [m/s^2], the commanded thrust [N] or NaN."""
        cap, n = self._cap, self._n
        t_last = self._U[(self._first + n - 1) % cap, U_T] if n else -math.inf
        dt = t - t_last
        if dt <= 0.0:
            return self.out  # a repeated or older sample
        if dt > self.max_dt:  # the first sample, or after a gap: start from this one
            self._first, n, dt = 0, 0, 0.0
        if n == cap:  # the history is full: forget the oldest step
            self._first = (self._first + 1) % cap
            n -= 1
        k = (self._first + n) % cap
        u = self._U[k]
        u[U_T], u[U_Q:U_Q + 4], u[U_F:U_F + 3], u[U_DT] = t, q, f_frd, dt
        u[U_THRUST] = thrust if self.use_thrust else math.nan
        self._ZV[k, -1] = self._ZA[k, -1] = self._ZP[k, -1] = 0.0
        if dt == 0.0:
            _start(u, self._par, self.x, self.P, self._R)
        self._SX[k] = self.x
        self._SP[k] = self.P
        self._n = n + 1
        _replay(n, self._first, n + 1, cap, *self._kernel_args())
        _outputs(self.x, self.P, self._par, t, self.out)
        return self.out

    def _late(self, t: float, slots, values) -> bool:
        if not self._n:
            self.dropped += 1
            return False
        s = _nearest(self._U, self._first, self._n, self._cap, t)
        if s < 0:
            self.dropped += 1
            return False
        k = (self._first + s) % self._cap
        row = slots[k]
        row[:-2] = values
        row[-2] = t - self._U[k, U_T]
        row[-1] = 1.0
        _replay(s, self._first, self._n, self._cap, *self._kernel_args())
        _outputs(self.x, self.P, self._par, self._U[(self._first + self._n - 1) % self._cap, U_T], self.out)
        return True

    def fuse_velocity(self, t: float, v_ned) -> bool:
        """The vehicle's velocity NED [m/s] sampled at t: the accelerometer's bias and the IMU's drift."""
        return self._late(t, self._ZV, v_ned)

    def fuse_angles(self, t: float, alpha_n: float, alpha_e: float, rate_n: float = math.nan,
                    rate_e: float = math.nan) -> bool:
        """The payload sensor: asin(c_n), asin(c_e) [rad] and their rates [rad/s] (NaN: none), stamped t."""
        if not self.fuse_sensor:
            return False
        return self._late(t - self.sensor_delay_s, self._ZA, (alpha_n, alpha_e, rate_n, rate_e))

    def fuse_payload_position(self, t: float, r_ned) -> bool:
        """The payload's position minus the vehicle's, NED [m] (l c), stamped t."""
        if not self.fuse_position:
            return False
        return self._late(t - self.position_delay_s, self._ZP, r_ned)

    def estimate(self) -> Swing3DEstimate:
        o = self.out
        return Swing3DEstimate(*(float(v) for v in (o[E_T], *o[:E_BIAS_X])),
                               tuple(float(v) for v in o[E_BIAS_X:E_T]), float(o[E_PFORCE_N]), float(o[E_PFORCE_E]))
