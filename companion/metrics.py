"""Run metrics shared by the offline simulator and flown runs (summary.json)."""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit

# Columns of log.csv, one row per controller step.  The state is the plant's at
# t; u1, tau and dist_* act on the plant over the step that starts at t.
LOG_COLUMNS = (
    "t", "x", "xd", "z", "zd", "theta", "thetad", "alpha", "alphad", "u1", "tau",
    "dist_fx", "dist_fz", "dist_tau", "F", "F_d", "z_d", "e_F", "e_z", "s", "sigma",
)
COL = {name: i for i, name in enumerate(LOG_COLUMNS)}
# summarize's metrics but disturbance_start_s, in its order: what `metrics_out` fills.
SUMMARY_METRICS = (
    "samples", "duration_s", "e_F_rms_before_m", "e_F_max_before_m", "e_F_rms_after_m", "e_F_max_after_m",
    "e_z_rms_before_m", "e_z_max_before_m", "e_z_rms_after_m", "e_z_max_after_m", "e_F_rms_m", "e_z_rms_m",
    "alpha_max_abs_rad", "theta_max_abs_rad", "u1_min_N", "u1_max_N", "tau_max_abs_Nm",
    "u1_total_variation_N_per_s", "tau_total_variation_Nm_per_s",
)
(M_SAMPLES, M_DURATION, M_EF_RMS_B, M_EF_MAX_B, M_EF_RMS_A, M_EF_MAX_A, M_EZ_RMS_B, M_EZ_MAX_B, M_EZ_RMS_A,
 M_EZ_MAX_A, M_EF_RMS, M_EZ_RMS, M_ALPHA_MAX, M_THETA_MAX, M_U1_MIN, M_U1_MAX, M_TAU_MAX, M_U1_TV,
 M_TAU_TV) = range(len(SUMMARY_METRICS))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else math.nan


def total_variation_per_second(x: np.ndarray, t: np.ndarray) -> float:
    """sum |x[k+1] - x[k]| divided by the time span [unit/s]."""
    if x.size < 2 or t[-1] <= t[0]:
        return math.nan
    return float(np.sum(np.abs(np.diff(x))) / (t[-1] - t[0]))


def summarize(log: np.ndarray, disturbance_start: float) -> dict:
    """Tracking, swing, effort and smoothness metrics of a log (rows as LOG_COLUMNS)."""
    t = log[:, COL["t"]]
    before = t < disturbance_start
    after = ~before
    e_F = log[:, COL["e_F"]]
    e_z = log[:, COL["e_z"]]
    u1 = log[:, COL["u1"]]
    tau = log[:, COL["tau"]]
    out = {
        "samples": int(t.size),
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "disturbance_start_s": disturbance_start if math.isfinite(disturbance_start) else None,
        "e_F_rms_before_m": _rms(e_F[before]),
        "e_F_max_before_m": _max_abs(e_F[before]),
        "e_F_rms_after_m": _rms(e_F[after]),
        "e_F_max_after_m": _max_abs(e_F[after]),
        "e_z_rms_before_m": _rms(e_z[before]),
        "e_z_max_before_m": _max_abs(e_z[before]),
        "e_z_rms_after_m": _rms(e_z[after]),
        "e_z_max_after_m": _max_abs(e_z[after]),
        "e_F_rms_m": _rms(e_F),
        "e_z_rms_m": _rms(e_z),
        "alpha_max_abs_rad": _max_abs(log[:, COL["alpha"]]),
        "theta_max_abs_rad": _max_abs(log[:, COL["theta"]]),
        "u1_min_N": float(np.min(u1)) if u1.size else math.nan,
        "u1_max_N": float(np.max(u1)) if u1.size else math.nan,
        "tau_max_abs_Nm": _max_abs(tau),
        "u1_total_variation_N_per_s": total_variation_per_second(u1, t),
        "tau_total_variation_Nm_per_s": total_variation_per_second(tau, t),
    }
    # JSON has no nan: report missing values as null.
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def summarize3d(log: np.ndarray, columns, disturbance_start: float) -> dict:
    """`summarize` of a 3D flight's log (companion.flightlog.FLIGHT3D_COLUMNS): its planar metrics are the
    North channel's; the horizontal error e_H = |(e_F, e_Fe)| (both axes together), the East channel, the yaw
    error and the full tilt and swing are added."""
    c = {name: i for i, name in enumerate(columns)}
    out = summarize(log[:, :len(LOG_COLUMNS)], disturbance_start)
    t = log[:, c["t"]]
    before = t < disturbance_start
    e_n, e_e = log[:, c["e_F"]], log[:, c["e_Fe"]]
    e_h = np.hypot(e_n, e_e)
    yaw_err = np.angle(np.exp(1j * (log[:, c["yaw"]] - log[:, c["yaw_d"]])))
    tilt = np.hypot(log[:, c["theta"]], log[:, c["theta_e"]])
    swing = np.hypot(log[:, c["alpha_n_est"]], log[:, c["alpha_e_est"]])
    extra = {
        "e_H_rms_m": _rms(e_h), "e_H_rms_before_m": _rms(e_h[before]), "e_H_rms_after_m": _rms(e_h[~before]),
        "e_H_max_m": _max_abs(e_h),
        "e_Fe_rms_m": _rms(e_e), "e_Fe_rms_before_m": _rms(e_e[before]), "e_Fe_rms_after_m": _rms(e_e[~before]),
        "yaw_error_max_abs_rad": _max_abs(yaw_err), "tilt_max_rad": _max_abs(tilt), "swing_max_rad": _max_abs(swing),
    }
    out.update({k: (None if not math.isfinite(v) else v) for k, v in extra.items()})
    return out


# ---------------------------------------------------------------------------------- numpy's pairwise sum, streamed
# A sum's state: integers [leaf length (-1 once done), position in the leaf, depth, the stack: the length of the
# right half still to come, or -1 once the left half's value is on the float stack]; floats per lane [the 8
# accumulators, the leaf's result (the total once done), the stack of left halves' values].  Two lanes (e_F and
# e_z, u1 and tau) share one tree.
PW_BLOCK = 128  # numpy's PW_BLOCKSIZE
PW_DEPTH = 48  # log2 of any length that fits in memory
PI_LEN, PI_POS, PI_DEPTH, PI_STACK = 0, 1, 2, 3
PF_RES, PF_STACK = 8, 9


@njit(refcount=False)
def _pw_descend(pi, j, m):
    while m > PW_BLOCK:
        n2 = m // 2
        n2 -= n2 % 8
        pi[j, PI_STACK + pi[j, PI_DEPTH]] = m - n2
        pi[j, PI_DEPTH] += 1
        m = n2
    pi[j, PI_LEN] = m
    pi[j, PI_POS] = 0


@njit(refcount=False)
def _pw_start(pi, pf, j, m):
    """Plan sum `j` (row j of `pi`, `pf`) of `m` values."""
    pi[j, PI_DEPTH] = 0
    pf[j, 0, PF_RES] = 0.0
    pf[j, 1, PF_RES] = 0.0
    _pw_descend(pi, j, m)


@njit(refcount=False)
def _pw_leaf_done(pi, pf, j):
    v0 = pf[j, 0, PF_RES]
    v1 = pf[j, 1, PF_RES]
    d = pi[j, PI_DEPTH]
    while d > 0:
        top = PI_STACK + d - 1
        if pi[j, top] > 0:  # this was a left half: keep it, start on the right half
            right = pi[j, top]
            pi[j, top] = -1
            pf[j, 0, PF_STACK + d - 1] = v0
            pf[j, 1, PF_STACK + d - 1] = v1
            pf[j, 0, PF_RES] = 0.0
            pf[j, 1, PF_RES] = 0.0
            _pw_descend(pi, j, right)
            return
        v0 = pf[j, 0, PF_STACK + d - 1] + v0
        v1 = pf[j, 1, PF_STACK + d - 1] + v1
        d -= 1
        pi[j, PI_DEPTH] = d
    pf[j, 0, PF_RES] = v0
    pf[j, 1, PF_RES] = v1
    pi[j, PI_LEN] = -1


@njit(refcount=False)
def _pw_add(pi, pf, j, x0, x1):
    """The next value of each lane of sum `j`.  (Whole arrays and an index, not views: a view per step would
    count references.)"""
    n = pi[j, PI_LEN]
    p = pi[j, PI_POS]
    body = n - n % 8
    if n < 8 or p >= body:
        pf[j, 0, PF_RES] += x0
        pf[j, 1, PF_RES] += x1
    elif p < 8:
        pf[j, 0, p] = x0
        pf[j, 1, p] = x1
    else:
        pf[j, 0, p % 8] += x0
        pf[j, 1, p % 8] += x1
    p += 1
    pi[j, PI_POS] = p
    if n >= 8 and p == body:
        for lane in range(2):
            pf[j, lane, PF_RES] = (((pf[j, lane, 0] + pf[j, lane, 1]) + (pf[j, lane, 2] + pf[j, lane, 3]))
                                   + ((pf[j, lane, 4] + pf[j, lane, 5]) + (pf[j, lane, 6] + pf[j, lane, 7])))
    if p == n:
        _pw_leaf_done(pi, pf, j)


@njit(refcount=False)
def _pw_total(pi, pf, j, lane):
    """Sum `j`: numpy's when all the planned values came; else the partial sums added up (a diverged sample)."""
    if pi[j, PI_LEN] == -1:
        return pf[j, lane, PF_RES]
    n = pi[j, PI_LEN]
    p = pi[j, PI_POS]
    v = pf[j, lane, PF_RES]
    if n >= 8 and p < n - n % 8:
        v = 0.0
        for a in range(min(p, 8)):
            v += pf[j, lane, a]
    for d in range(pi[j, PI_DEPTH] - 1, -1, -1):
        if pi[j, PI_STACK + d] == -1:
            v = pf[j, lane, PF_STACK + d] + v
    return v


@njit(refcount=False)
def _max_nan(m, x):
    """max(m, x) that keeps a nan once seen, as numpy's max."""
    if x > m or x != x:
        return x
    return m


@njit(refcount=False)
def _min_nan(m, x):
    if x < m or x != x:
        return x
    return m


@njit(refcount=False)
def _pw_leaf(a, lo, m):
    """numpy's pairwise sum of a leaf (m <= PW_BLOCK): 8 accumulators, then the rest."""
    res = 0.0
    if m < 8:
        for i in range(m):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    body = m - m % 8
    for i in range(8, body, 8):
        b = lo + i
        r0 += a[b]
        r1 += a[b + 1]
        r2 += a[b + 2]
        r3 += a[b + 3]
        r4 += a[b + 4]
        r5 += a[b + 5]
        r6 += a[b + 6]
        r7 += a[b + 7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(body, m):
        res += a[lo + i]
    return res


@njit(refcount=False)
def pairwise_sum(a, lo, m, stack):
    """a[lo:lo + m] summed as numpy's pairwise sum (PW_BLOCK leaves of 8 accumulators, halves split on a
    multiple of 8): np.sum of that slice bit for bit.  The batch kernel keeps its terms and sums them once at
    the end with this, about 5 % of a sample faster than streaming each value through the tree.  The tree is
    walked with an explicit stack, `stack` (4, PW_DEPTH) of scratch: numba's cached code of the recursive
    version crashed when it was loaded, and this kernel allocates nothing."""
    if m <= PW_BLOCK:
        return _pw_leaf(a, lo, m)
    # Each row of the stack: a node's start and length, its stage (0: start on its left half; 1: the left
    # half's value is in row 3, start on the right half).  Integers held as floats: exact below 2^53.
    top = 0
    stack[0, 0], stack[1, 0], stack[2, 0] = lo, m, 0.0
    while True:
        n = int(stack[1, top])
        n2 = n // 2
        n2 -= n2 % 8
        if stack[2, top] == 0.0:
            child_lo, child_m = int(stack[0, top]), n2
        else:
            child_lo, child_m = int(stack[0, top]) + n2, n - n2
        if child_m > PW_BLOCK:
            top += 1
            stack[0, top], stack[1, top], stack[2, top] = child_lo, child_m, 0.0
            continue
        v = _pw_leaf(a, child_lo, child_m)
        # Hand the child's value up: a left half waits for its right half, a right half completes its node.
        while True:
            if stack[2, top] == 0.0:
                stack[3, top] = v
                stack[2, top] = 1.0
                break
            v = stack[3, top] + v
            if top == 0:
                return v
            top -= 1


@njit(refcount=False)
def _pw_rms(pi, pf, j, lane, count):
    return math.sqrt(_pw_total(pi, pf, j, lane) / count) if count > 0 else np.nan


# ---------------------------------------------------------------------------- summarize, streamed (bounded memory)
# `summarize` of a log that is never kept: a flown run (`StreamedSummary`) adds its rows one at a time (the
# offline batch, companion.studies.batch, keeps the sums' terms instead: `metrics_row_kept`, below).  The accumulators of `metrics_row`, in `acc`:
(A_K, A_NB, A_EF_MAX_B, A_EZ_MAX_B, A_EF_MAX_A, A_EZ_MAX_A, A_AL_MAX, A_TH_MAX, A_TAU_MAX, A_U1_MIN, A_U1_MAX,
 A_U1_PREV, A_TAU_PREV, A_START, A_T_FIRST, A_T_LAST,
 A_EH_MAX, A_YAW_MAX, A_TILT_MAX, A_SWING_MAX) = range(20)
ACC_SIZE = 20
N_SUMS = 7  # squares over the whole, before, after; total variations; 3D: e_H and e_Fe squares whole, before, after
_T, _EF, _EZ, _U1, _TAU, _ALPHA, _THETA = (COL[c] for c in ("t", "e_F", "e_z", "u1", "tau", "alpha", "theta"))


@njit(refcount=False)
def metrics_start_kept(acc, start):
    """The extrema's accumulators of `metrics_row_kept`, the disturbance starting at `start` [s]."""
    for a in range(ACC_SIZE):
        acc[a] = 0.0
    acc[A_U1_MIN] = np.inf
    acc[A_U1_MAX] = -np.inf
    acc[A_START] = start


@njit(refcount=False)
def metrics_start(pi, pf, acc, n, n_before, start):
    """Plan the sums for a log of `n` rows, `n_before` of them before the disturbance `start` [s]: numpy's
    bit for bit when the rows come as planned, to rounding otherwise (more rows than planned are added on)."""
    _pw_start(pi, pf, 0, n)
    _pw_start(pi, pf, 1, n_before)
    _pw_start(pi, pf, 2, n - n_before)
    _pw_start(pi, pf, 3, max(n - 1, 0))
    _pw_start(pi, pf, 4, n)
    _pw_start(pi, pf, 5, n_before)
    _pw_start(pi, pf, 6, n - n_before)
    metrics_start_kept(acc, start)


@njit(refcount=False)
def _row_extrema(acc, row):
    """One row into the extrema, counts and previous values of `summarize` (after its sums took the row)."""
    ef = row[_EF]
    ez = row[_EZ]
    u1 = row[_U1]
    tau = row[_TAU]
    if row[_T] < acc[A_START]:
        acc[A_EF_MAX_B] = _max_nan(acc[A_EF_MAX_B], abs(ef))
        acc[A_EZ_MAX_B] = _max_nan(acc[A_EZ_MAX_B], abs(ez))
        acc[A_NB] += 1.0
    else:
        acc[A_EF_MAX_A] = _max_nan(acc[A_EF_MAX_A], abs(ef))
        acc[A_EZ_MAX_A] = _max_nan(acc[A_EZ_MAX_A], abs(ez))
    if acc[A_K] == 0.0:
        acc[A_T_FIRST] = row[_T]
    acc[A_T_LAST] = row[_T]
    acc[A_U1_PREV] = u1
    acc[A_TAU_PREV] = tau
    acc[A_AL_MAX] = _max_nan(acc[A_AL_MAX], abs(row[_ALPHA]))
    acc[A_TH_MAX] = _max_nan(acc[A_TH_MAX], abs(row[_THETA]))
    acc[A_TAU_MAX] = _max_nan(acc[A_TAU_MAX], abs(tau))
    acc[A_U1_MIN] = _min_nan(acc[A_U1_MIN], u1)
    acc[A_U1_MAX] = _max_nan(acc[A_U1_MAX], u1)
    acc[A_K] += 1.0


@njit(refcount=False)
def metrics_row(pi, pf, acc, row):
    """One row (LOG_COLUMNS first) into the sums and extrema of `summarize`."""
    ef = row[_EF]
    ez = row[_EZ]
    _pw_add(pi, pf, 0, ef * ef, ez * ez)
    _pw_add(pi, pf, 1 if row[_T] < acc[A_START] else 2, ef * ef, ez * ez)
    if acc[A_K] > 0.0:
        _pw_add(pi, pf, 3, abs(row[_U1] - acc[A_U1_PREV]), abs(row[_TAU] - acc[A_TAU_PREV]))
    _row_extrema(acc, row)


@njit(refcount=False)
def _extrema_out(acc, span, o):
    """The metrics of `_row_extrema`'s accumulators into o; returns (rows, rows before the disturbance)."""
    k = acc[A_K]
    nb = acc[A_NB]
    na = k - nb
    o[M_SAMPLES] = k
    o[M_DURATION] = span
    o[M_EF_MAX_B] = acc[A_EF_MAX_B] if nb > 0 else np.nan
    o[M_EZ_MAX_B] = acc[A_EZ_MAX_B] if nb > 0 else np.nan
    o[M_EF_MAX_A] = acc[A_EF_MAX_A] if na > 0 else np.nan
    o[M_EZ_MAX_A] = acc[A_EZ_MAX_A] if na > 0 else np.nan
    o[M_ALPHA_MAX] = acc[A_AL_MAX]
    o[M_THETA_MAX] = acc[A_TH_MAX]
    o[M_U1_MIN] = acc[A_U1_MIN]
    o[M_U1_MAX] = acc[A_U1_MAX]
    o[M_TAU_MAX] = acc[A_TAU_MAX]
    return k, nb


@njit(refcount=False)
def metrics_out(pi, pf, acc, span, o):
    """SUMMARY_METRICS into o[:len(SUMMARY_METRICS)] (nan where there is no value), of at least 2 rows spanning
    `span` [s]."""
    k, nb = _extrema_out(acc, span, o)
    na = k - nb
    o[M_EF_RMS_B] = _pw_rms(pi, pf, 1, 0, nb)
    o[M_EZ_RMS_B] = _pw_rms(pi, pf, 1, 1, nb)
    o[M_EF_RMS_A] = _pw_rms(pi, pf, 2, 0, na)
    o[M_EZ_RMS_A] = _pw_rms(pi, pf, 2, 1, na)
    o[M_EF_RMS] = _pw_rms(pi, pf, 0, 0, k)
    o[M_EZ_RMS] = _pw_rms(pi, pf, 0, 1, k)
    o[M_U1_TV] = _pw_total(pi, pf, 3, 0) / span if span > 0.0 else np.nan
    o[M_TAU_TV] = _pw_total(pi, pf, 3, 1) / span if span > 0.0 else np.nan


# The batch kernel's variant: the same extrema row by row (`metrics_row`'s), the sums' terms kept (`terms`, (4, n):
# e_F^2, e_z^2, |du1|, |dtau|) and summed at the end by `pairwise_sum`, which is numpy's over the rows there are.
@njit(refcount=False)
def metrics_row_kept(acc, terms, row):
    """One row (LOG_COLUMNS first) into the extrema of `summarize` and its sums' terms."""
    k = int(acc[A_K])
    ef = row[_EF]
    ez = row[_EZ]
    terms[0, k] = ef * ef
    terms[1, k] = ez * ez
    if k > 0:
        terms[2, k - 1] = abs(row[_U1] - acc[A_U1_PREV])
        terms[3, k - 1] = abs(row[_TAU] - acc[A_TAU_PREV])
    _row_extrema(acc, row)


@njit(refcount=False)
def _kept_rms(terms, row, lo, m, stack):
    return math.sqrt(pairwise_sum(terms[row], lo, m, stack) / m) if m > 0 else np.nan


@njit(refcount=False)
def metrics_out_kept(acc, terms, span, o, stack):
    """`metrics_out` of the rows `metrics_row_kept` took (the rows before the disturbance come first); `stack`
    is `pairwise_sum`'s scratch."""
    kf, nbf = _extrema_out(acc, span, o)
    k, nb = int(kf), int(nbf)
    na = k - nb
    o[M_EF_RMS_B] = _kept_rms(terms, 0, 0, nb, stack)
    o[M_EZ_RMS_B] = _kept_rms(terms, 1, 0, nb, stack)
    o[M_EF_RMS_A] = _kept_rms(terms, 0, nb, na, stack)
    o[M_EZ_RMS_A] = _kept_rms(terms, 1, nb, na, stack)
    o[M_EF_RMS] = _kept_rms(terms, 0, 0, k, stack)
    o[M_EZ_RMS] = _kept_rms(terms, 1, 0, k, stack)
    o[M_U1_TV] = pairwise_sum(terms[2], 0, k - 1, stack) / span if span > 0.0 else np.nan
    o[M_TAU_TV] = pairwise_sum(terms[3], 0, k - 1, stack) / span if span > 0.0 else np.nan


@njit(refcount=False)
def metrics_row3d(pi, pf, acc, row, c):
    """summarize3d's additions of one row; `c`: the columns of e_F, e_Fe, yaw, yaw_d, theta, theta_e,
    alpha_n_est, alpha_e_est."""
    e_n = row[c[0]]
    e_e = row[c[1]]
    e_h = np.hypot(e_n, e_e)
    _pw_add(pi, pf, 4, e_h * e_h, e_e * e_e)
    _pw_add(pi, pf, 5 if row[_T] < acc[A_START] else 6, e_h * e_h, e_e * e_e)
    acc[A_EH_MAX] = _max_nan(acc[A_EH_MAX], abs(e_h))
    acc[A_YAW_MAX] = _max_nan(acc[A_YAW_MAX], abs(np.angle(np.exp(1j * (row[c[2]] - row[c[3]])))))
    acc[A_TILT_MAX] = _max_nan(acc[A_TILT_MAX], abs(np.hypot(row[c[4]], row[c[5]])))
    acc[A_SWING_MAX] = _max_nan(acc[A_SWING_MAX], abs(np.hypot(row[c[6]], row[c[7]])))


_COLUMNS3D = ("e_F", "e_Fe", "yaw", "yaw_d", "theta", "theta_e", "alpha_n_est", "alpha_e_est")


class StreamedSummary:
    """`summarize` (`summarize3d` given a 3D flight's columns) of the rows added with t <= `duration`, in
    bounded memory: the sums planned, at the first row, for the rows a flight of `period` then has (equal to
    summarize's bit for bit when they all come, as in lockstep; to rounding when the flight is shorter or its
    steps not evenly spaced), maxima, minima and counts exact in any case."""

    def __init__(self, columns, duration: float, period: float, disturbance_start: float):
        self.columns = tuple(columns)
        self.duration, self.period, self.start = duration, period, disturbance_start
        self.limit = duration + 1e-9  # as the flown rows were selected from the whole log
        self.pi = np.zeros((N_SUMS, PI_STACK + PW_DEPTH), dtype=np.int64)
        self.pf = np.zeros((N_SUMS, 2, PF_STACK + PW_DEPTH))
        self.acc = np.zeros(ACC_SIZE)
        self.c3d = np.array([self.columns.index(c) for c in _COLUMNS3D]) if "e_Fe" in self.columns else None
        self._planned = False
        metrics_start(self.pi, self.pf, self.acc, 0, 0, disturbance_start)  # compiled (or its cache loaded) now,
        probe = np.zeros(len(self.columns))  # not at the first step
        metrics_row(self.pi, self.pf, self.acc, probe)
        if self.c3d is not None:
            metrics_row3d(self.pi, self.pf, self.acc, probe, self.c3d)
        metrics_out(self.pi, self.pf, self.acc, 1.0, np.zeros(len(SUMMARY_METRICS)))

    def add(self, row: np.ndarray) -> None:
        t = row[_T]
        if not t <= self.limit:
            return
        if not self._planned:
            n = int(math.floor((self.duration - t) / self.period + 1e-6)) + 1
            before = (self.start - t) / self.period
            n_before = n if not math.isfinite(before) or before > n else max(0, math.ceil(before - 1e-6))
            metrics_start(self.pi, self.pf, self.acc, max(n, 1), min(n_before, max(n, 1)), self.start)
            self._planned = True
        metrics_row(self.pi, self.pf, self.acc, row)
        if self.c3d is not None:
            metrics_row3d(self.pi, self.pf, self.acc, row, self.c3d)

    @property
    def rows(self) -> int:
        return int(self.acc[A_K]) if self._planned else 0

    @property
    def last_t(self) -> float:
        return float(self.acc[A_T_LAST])

    def summary(self) -> dict:
        """summarize's (summarize3d's) dict; {} with fewer than 2 rows."""
        k = self.rows
        if k < 2:
            return {}
        o = np.full(len(SUMMARY_METRICS), np.nan)
        acc = self.acc
        metrics_out(self.pi, self.pf, acc, float(acc[A_T_LAST] - acc[A_T_FIRST]), o)
        vals = dict(zip(SUMMARY_METRICS, o.tolist()))
        vals["samples"] = k
        start = self.start
        out = {"samples": k, "duration_s": vals["duration_s"],
               "disturbance_start_s": start if math.isfinite(start) else None}
        out.update((name, vals[name]) for name in SUMMARY_METRICS[2:])
        out = {key: (None if isinstance(v, float) and not math.isfinite(v) else v) for key, v in out.items()}
        if self.c3d is not None:
            nb = acc[A_NB]
            pi, pf = self.pi, self.pf
            extra = {
                "e_H_rms_m": _pw_rms(pi, pf, 4, 0, k), "e_H_rms_before_m": _pw_rms(pi, pf, 5, 0, nb),
                "e_H_rms_after_m": _pw_rms(pi, pf, 6, 0, k - nb), "e_H_max_m": acc[A_EH_MAX],
                "e_Fe_rms_m": _pw_rms(pi, pf, 4, 1, k), "e_Fe_rms_before_m": _pw_rms(pi, pf, 5, 1, nb),
                "e_Fe_rms_after_m": _pw_rms(pi, pf, 6, 1, k - nb), "yaw_error_max_abs_rad": acc[A_YAW_MAX],
                "tilt_max_rad": acc[A_TILT_MAX], "swing_max_rad": acc[A_SWING_MAX],
            }
            out.update({key: (None if not math.isfinite(v) else float(v)) for key, v in extra.items()})
        return out


class StreamQuantiles:
    """Count, mean, maximum and percentiles of a stream of values in bounded memory (loop timing).

    Count, mean and maximum are exact.  The percentiles are numpy's (linear interpolation between the
    order statistics) computed from the exact count of each value while at most `distinct` different values
    have come (a lockstep flight's state ages and prediction horizons take a handful); beyond that from a
    histogram of log-spaced bins (relative width `rel`, from `lo` to `hi` [s]; values at or below 0 in one
    bin, clipped at the ends), the order statistic taken as its bin's geometric centre: within rel/2 of
    the exact one.  Non-finite values are counted apart (`nonfinite`) and left out of the rest."""

    def __init__(self, distinct: int = 128, lo: float = 1e-7, hi: float = 1e3, rel: float = 1e-3):
        self.distinct, self.lo, self.rel = distinct, lo, rel
        self._scale = 1.0 / math.log1p(rel)
        self._bins = int(math.ceil(math.log(hi / lo) * self._scale)) + 2
        self.counts: dict | None = {}
        self.hist: np.ndarray | None = None
        self.n = 0
        self.nonfinite = 0
        self.total = 0.0
        self.max = -math.inf

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            self.nonfinite += 1
            return
        self.n += 1
        self.total += x
        if x > self.max:
            self.max = x
        c = self.counts
        if c is not None:
            c[x] = c.get(x, 0) + 1
            if len(c) > self.distinct:
                self._to_histogram()
        else:
            self.hist[self._bin(x)] += 1

    def _bin(self, x: float) -> int:
        if x <= 0.0:
            return 0
        return min(max(int(math.log(x / self.lo) * self._scale), 0) + 1, self._bins - 1)

    def _to_histogram(self) -> None:
        self.hist = np.zeros(self._bins, dtype=np.int64)
        for x, k in self.counts.items():
            self.hist[self._bin(x)] += k
        self.counts = None

    def _value(self, b: int) -> float:
        return 0.0 if b == 0 else min(self.lo * math.exp((b - 0.5) / self._scale), self.max)

    def mean(self) -> float | None:
        return self.total / self.n if self.n else None

    def percentile(self, q: float) -> float | None:
        """numpy.percentile(values, q) (method linear) of the finite values; None before any."""
        if not self.n:
            return None
        h = (self.n - 1) * (q / 100.0)
        below = math.floor(h)
        frac = h - below
        if self.counts is not None:
            values = sorted(self.counts)
            ranks = np.cumsum([self.counts[v] for v in values])
            a = values[int(np.searchsorted(ranks, below, side="right"))]
            b = values[int(np.searchsorted(ranks, min(below + 1, self.n - 1), side="right"))]
        else:
            ranks = np.cumsum(self.hist)
            a = self._value(int(np.searchsorted(ranks, below, side="right")))
            b = self._value(int(np.searchsorted(ranks, min(below + 1, self.n - 1), side="right")))
        d = b - a  # numpy's _lerp
        return float(b - d * (1.0 - frac) if frac >= 0.5 else a + d * frac)


def print_key_metrics(s: dict) -> None:
    """The key metrics of a summary, as the demo, simulate and run print them."""
    def mm(k):
        v = s.get(k)
        return "   n/a" if v is None else f"{1e3 * v:8.3f}"

    if "e_H_rms_m" in s:
        print(f"  e_H rms  before {mm('e_H_rms_before_m')} mm   after {mm('e_H_rms_after_m')} mm   (horizontal, "
              "both axes)")
        yaw = s.get("yaw_error_max_abs_rad")
        print(f"  e_Fe rms before {mm('e_Fe_rms_before_m')} mm   after {mm('e_Fe_rms_after_m')} mm   max |yaw error| "
              + ("n/a" if yaw is None else f"{yaw:.4f} rad"))
    print(f"  e_F rms  before {mm('e_F_rms_before_m')} mm   after {mm('e_F_rms_after_m')} mm")
    print(f"  e_z rms  before {mm('e_z_rms_before_m')} mm   after {mm('e_z_rms_after_m')} mm")
    if s.get("alpha_max_abs_rad") is not None:
        print(f"  max |alpha| {s['alpha_max_abs_rad']:.4f} rad   max |theta| {s['theta_max_abs_rad']:.4f} rad")
        tau = "n/a (attitude setpoints)" if s.get("tau_max_abs_Nm") is None else f"{s['tau_max_abs_Nm']:.4f} N m"
        print(f"  u1 in [{s['u1_min_N']:.2f}, {s['u1_max_N']:.2f}] N, total variation "
              f"{s['u1_total_variation_N_per_s']:.1f} N/s;  max |tau| {tau}")
    if s.get("real_time_factor"):
        backend = f" ({s['backend']})" if s.get("backend") else ""
        print(f"  wall {s['wall_time_s']:.3f} s, {s['real_time_factor']:.0f}x real time{backend}")
