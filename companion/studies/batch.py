"""Many scenario samples of the offline simulator in one compiled call, with their metrics computed on the fly.

Each sample is a whole scenario (`companion.config.Scenario`): plant and model, controller and its gains,
references, disturbances, link delay and inner loops may all differ.  `prepare` turns the scenarios into
per-sample parameter arrays (reference tables, disturbance signals and arrival tables shared by the samples whose
configs give the same ones); `run_batch` flies every sample with the very step of `companion simulate`
(`simulate.control_step`, the same floating-point operations in the same order), the samples shared out
among numba's threads (`prange`), and keeps no log: it computes the metrics of `companion.metrics.summarize`
as it goes (maxima, minima, counts) and keeps only the terms of the sums (e_F^2, e_z^2, the steps of u1 and tau).

Bit for bit: numpy sums an array pairwise (blocks of 128 summed with 8 accumulators, halves added up;
`numpy/_core/src/umath/loops_utils.h.src`), and so does `pairwise_sum` over the kept terms at the end of a
sample, whether it ran to its end or stopped early (its state no longer finite).  (Summing the terms as they
come, in that tree, cost 12 % of the kernel's time.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from slungload.autopilot_loops import AM_SIZE, AP_SIZE, LINK_WIDTH
from slungload.jit import njit, prange, set_threads
from slungload.scenario import DIVIDE, MULTIPLY, disturbance_input, disturbance_signal

from companion.config import Scenario
from companion.controllers.base import MEM_SIZE, OUT_SIZE, WORK_SIZE
from companion.metrics import LOG_COLUMNS
from companion.studies.simulate import arrival_table, control_step, inner_loop, kernel_id, state_finite

# What the batch returns per sample: summarize's metrics (same names, same order) and the run's own.
SUMMARY_METRICS = (
    "samples", "duration_s", "e_F_rms_before_m", "e_F_max_before_m", "e_F_rms_after_m", "e_F_max_after_m",
    "e_z_rms_before_m", "e_z_max_before_m", "e_z_rms_after_m", "e_z_max_after_m", "e_F_rms_m", "e_z_rms_m",
    "alpha_max_abs_rad", "theta_max_abs_rad", "u1_min_N", "u1_max_N", "tau_max_abs_Nm",
    "u1_total_variation_N_per_s", "tau_total_variation_Nm_per_s",
)
RUN_METRICS = ("simulated_s", "diverged_at_s", "u1_saturated_fraction", "tau_saturated_fraction")
METRICS = SUMMARY_METRICS + RUN_METRICS
(M_SAMPLES, M_DURATION, M_EF_RMS_B, M_EF_MAX_B, M_EF_RMS_A, M_EF_MAX_A, M_EZ_RMS_B, M_EZ_MAX_B, M_EZ_RMS_A,
 M_EZ_MAX_A, M_EF_RMS, M_EZ_RMS, M_ALPHA_MAX, M_THETA_MAX, M_U1_MIN, M_U1_MAX, M_TAU_MAX, M_U1_TV, M_TAU_TV,
 M_SIMULATED, M_DIVERGED_AT, M_U1_SAT, M_TAU_SAT) = range(len(METRICS))

# Per-sample integers and floats of `run_batch`.
I_STEPS, I_SUB, I_INNER, I_LINK_CAP = range(4)
N_INTS = 4
F_DT_CTRL, F_DT_PLANT, F_U1_MAX, F_TAU_MAX, F_DIST_START, F_RATE = range(6)
N_FLOATS = 6
CP_MAX = 32  # longer than every controller's parameter array

# --------------------------------------------------------------------------------------------- numpy's pairwise sum
PW_BLOCK = 128  # numpy's PW_BLOCKSIZE
PW_DEPTH = 64  # more than log2 of any length that fits in memory


@njit(refcount=False)
def _pw_block(a, row, lo, n):
    """a[row, lo:lo + n].sum() of n <= PW_BLOCK values, as numpy adds them."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[row, i]
        return res
    r0 = a[row, lo]
    r1 = a[row, lo + 1]
    r2 = a[row, lo + 2]
    r3 = a[row, lo + 3]
    r4 = a[row, lo + 4]
    r5 = a[row, lo + 5]
    r6 = a[row, lo + 6]
    r7 = a[row, lo + 7]
    body = n - n % 8
    for i in range(lo + 8, lo + body, 8):
        r0 += a[row, i]
        r1 += a[row, i + 1]
        r2 += a[row, i + 2]
        r3 += a[row, i + 3]
        r4 += a[row, i + 4]
        r5 += a[row, i + 5]
        r6 += a[row, i + 6]
        r7 += a[row, i + 7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(lo + body, lo + n):
        res += a[row, i]
    return res


@njit(refcount=False)
def _pw_half(n):
    n2 = n // 2
    return n2 - n2 % 8


@njit
def pairwise_sum(a, row, lo, n):
    """a[row, lo:lo + n].sum() as numpy adds it up: blocks of at most 128 values summed with 8 accumulators,
    longer runs split in halves (the first a multiple of 8) whose sums are added
    (`numpy/_core/src/umath/loops_utils.h.src`).  The recursion walked with a stack of its own (numba's disk
    cache does not keep a recursive kernel reliably): each frame is a run (start, length) and, once its left half
    is summed, that half's sum."""
    if n <= PW_BLOCK:
        return _pw_block(a, row, lo, n)
    f_lo = np.empty(PW_DEPTH, dtype=np.int64)
    f_n = np.empty(PW_DEPTH, dtype=np.int64)
    f_left_done = np.zeros(PW_DEPTH, dtype=np.bool_)
    f_left = np.empty(PW_DEPTH)
    d = 0
    f_lo[0] = lo
    f_n[0] = n
    while True:
        m = f_n[d]
        if m > PW_BLOCK:  # descend into the left half
            f_left_done[d] = False
            d += 1
            f_lo[d] = f_lo[d - 1]
            f_n[d] = _pw_half(m)
            continue
        v = _pw_block(a, row, f_lo[d], m)
        while True:  # hand v up: to a parent still on its left half, or add it to the parent's left sum
            d -= 1
            if d < 0:
                return v
            if not f_left_done[d]:
                f_left_done[d] = True
                f_left[d] = v
                n2 = _pw_half(f_n[d])
                d += 1
                f_lo[d] = f_lo[d - 1] + n2
                f_n[d] = f_n[d - 1] - n2
                break
            v = f_left[d] + v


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


@njit
def _rms(terms, row, lo, count):
    return math.sqrt(pairwise_sum(terms, row, lo, count) / count) if count > 0 else np.nan


# ---------------------------------------------------------------------------------------------------- the kernel

@njit
def fly_sample(i, kernel_ids, cps, p_ctrls, mem0, p_plants, s0, refs, ref_of, signals, sources, source_scale,
               arrivals, arrival_of, ints, floats, ap_gains, ap_mem0, out):
    """Fly sample i (row i of every per-sample array; `*_of[i]` its row of a shared table) to its end or its
    divergence; its metrics (METRICS) into out[i].

    The disturbance inputs of each step are made from the sources' `signals` (rows shared by the samples),
    `sources[i, j]` = (row of `signals`, column, AS_IS | DIVIDE | MULTIPLY; row -1 past the last source) and
    `source_scale[i, j]`: the operations of `slungload.scenario.disturbance_table`, one step at a time."""
    n = ints[i, I_STEPS]
    dt_ctrl = floats[i, F_DT_CTRL]
    start = floats[i, F_DIST_START]
    # Private copies: a view of an array the threads share would count references on it at every step,
    # from every thread (an atomic operation on one cache line).
    s = s0[i].copy()
    mem = mem0[i].copy()
    ap_mem = ap_mem0[i].copy()
    cp = cps[i].copy()
    p_ctrl = p_ctrls[i].copy()
    p_plant = p_plants[i].copy()
    gains = ap_gains[i].copy()
    r_i = ref_of[i]
    a_i = arrival_of[i]
    ref = np.zeros(refs.shape[2])
    dist = np.zeros(3)
    link = np.zeros((ints[i, I_LINK_CAP], LINK_WIDTH))
    link_at = np.zeros(2, dtype=np.int64)
    held = np.zeros(3)
    work = np.zeros(WORK_SIZE)
    ctrl_out = np.zeros(OUT_SIZE)
    rk = np.zeros((5, 8))
    row = np.zeros(len(LOG_COLUMNS))
    sat = np.zeros(2)
    kid = kernel_ids[i]
    n_sub = ints[i, I_SUB]
    inner = ints[i, I_INNER]
    dt_plant = floats[i, F_DT_PLANT]
    u1_lim = floats[i, F_U1_MAX]
    tau_lim = floats[i, F_TAU_MAX]
    n_before = 0
    while n_before < n and n_before * dt_ctrl < start:
        n_before += 1
    # The terms of the sums, summed at the end as numpy sums them: e_F^2, e_z^2, |u1 step|, |tau step|.
    terms = np.empty((4, n))
    ef_max_b = ef_max_a = ez_max_b = ez_max_a = al_max = th_max = tau_max = 0.0
    u1_min = np.inf
    u1_max = -np.inf
    u1_prev = tau_prev = 0.0
    sat_u1 = sat_tau = 0.0
    k = 0
    while k < n:
        if not state_finite(s):
            break
        for j in range(ref.size):
            ref[j] = refs[r_i, k, j]
        dist[0] = 0.0
        dist[1] = 0.0
        dist[2] = 0.0
        for j in range(sources.shape[1]):
            row_j = sources[i, j, 0]
            if row_j < 0:
                break
            v = signals[row_j, k]
            if sources[i, j, 2] == DIVIDE:
                v = v / source_scale[i, j]
            elif sources[i, j, 2] == MULTIPLY:
                v = source_scale[i, j] * v
            dist[sources[i, j, 1]] += v
        control_step(kid, cp, p_ctrl, mem, p_plant, s, ref, dist, k, dt_ctrl, n_sub, dt_plant, u1_lim, tau_lim,
                     row, sat, inner, gains, ap_mem, link, link_at, arrivals[a_i, k], held, work, ctrl_out, rk)
        ef = row[17]
        ez = row[18]
        u1 = row[9]
        tau = row[10]
        terms[0, k] = ef * ef
        terms[1, k] = ez * ez
        if row[0] < start:
            ef_max_b = _max_nan(ef_max_b, abs(ef))
            ez_max_b = _max_nan(ez_max_b, abs(ez))
        else:
            ef_max_a = _max_nan(ef_max_a, abs(ef))
            ez_max_a = _max_nan(ez_max_a, abs(ez))
        if k > 0:
            terms[2, k - 1] = abs(u1 - u1_prev)
            terms[3, k - 1] = abs(tau - tau_prev)
        u1_prev = u1
        tau_prev = tau
        al_max = _max_nan(al_max, abs(row[7]))
        th_max = _max_nan(th_max, abs(row[5]))
        tau_max = _max_nan(tau_max, abs(tau))
        u1_min = _min_nan(u1_min, u1)
        u1_max = _max_nan(u1_max, u1)
        sat_u1 += sat[0]
        sat_tau += sat[1]
        k += 1
    o = out[i]
    o[:] = np.nan
    rate = floats[i, F_RATE]
    o[M_SIMULATED] = k / rate
    if k < n:
        o[M_DIVERGED_AT] = k / rate
    if k > 0:
        o[M_U1_SAT] = sat_u1 / k
        o[M_TAU_SAT] = sat_tau / k
    if k <= 1:  # as `simulate.run`: no summary of a run that did not get past its first step
        return
    nb = min(k, n_before)
    na = k - nb
    span = (k - 1) * dt_ctrl
    o[M_SAMPLES] = k
    o[M_DURATION] = span
    o[M_EF_RMS_B] = _rms(terms, 0, 0, nb)
    o[M_EZ_RMS_B] = _rms(terms, 1, 0, nb)
    o[M_EF_RMS_A] = _rms(terms, 0, nb, na)
    o[M_EZ_RMS_A] = _rms(terms, 1, nb, na)
    if nb > 0:
        o[M_EF_MAX_B] = ef_max_b
        o[M_EZ_MAX_B] = ez_max_b
    if na > 0:
        o[M_EF_MAX_A] = ef_max_a
        o[M_EZ_MAX_A] = ez_max_a
    o[M_EF_RMS] = _rms(terms, 0, 0, k)
    o[M_EZ_RMS] = _rms(terms, 1, 0, k)
    o[M_ALPHA_MAX] = al_max
    o[M_THETA_MAX] = th_max
    o[M_U1_MIN] = u1_min
    o[M_U1_MAX] = u1_max
    o[M_TAU_MAX] = tau_max
    if span > 0.0:
        o[M_U1_TV] = pairwise_sum(terms, 2, 0, k - 1) / span
        o[M_TAU_TV] = pairwise_sum(terms, 3, 0, k - 1) / span




@njit(parallel=True)
def run_batch(kernel_ids, cps, p_ctrls, mem0, p_plants, s0, refs, ref_of, signals, sources, source_scale,
              arrivals, arrival_of, ints, floats, ap_gains, ap_mem0, out):
    """Every sample (`fly_sample`), shared out among numba's threads."""
    for i in prange(kernel_ids.shape[0]):
        fly_sample(i, kernel_ids, cps, p_ctrls, mem0, p_plants, s0, refs, ref_of, signals, sources, source_scale,
                   arrivals, arrival_of, ints, floats, ap_gains, ap_mem0, out)


@njit(nogil=True)
def run_batch_serial(kernel_ids, cps, p_ctrls, mem0, p_plants, s0, refs, ref_of, signals, sources, source_scale,
                     arrivals, arrival_of, ints, floats, ap_gains, ap_mem0, out):
    """Every sample one after the other on the calling thread, without the interpreter's lock (Dask's threads
    fly their chunks side by side) and without numba's thread pool (whose default layer cannot be entered from
    two threads at once)."""
    for i in range(kernel_ids.shape[0]):
        fly_sample(i, kernel_ids, cps, p_ctrls, mem0, p_plants, s0, refs, ref_of, signals, sources, source_scale,
                   arrivals, arrival_of, ints, floats, ap_gains, ap_mem0, out)


# ------------------------------------------------------------------------------------------- from the scenarios

@dataclass
class Batch:
    """The arguments of `run_batch` for a list of scenarios."""

    args: tuple
    size: int
    simulated_s: float  # planned simulated time of all the samples [s]


def prepare(scenarios: list[Scenario], duration: float | None = None) -> Batch:
    """The per-sample arrays of `scenarios`, each flown for `duration` (default: its own), as `simulate.run`
    builds them; the reference tables, the disturbance sources' signals and the arrival tables are made once for
    the samples that share them."""
    size = len(scenarios)
    kernel_ids = np.zeros(size, dtype=np.int64)
    cps = np.zeros((size, CP_MAX))
    p_ctrls = np.zeros((size, 5))
    p_plants = np.zeros((size, 5))
    mem0 = np.zeros((size, MEM_SIZE))
    s0 = np.zeros((size, 8))
    ints = np.zeros((size, N_INTS), dtype=np.int64)
    floats = np.zeros((size, N_FLOATS))
    ap_gains = np.zeros((size, AP_SIZE))
    ap_mem0 = np.zeros((size, AM_SIZE))
    tables = {"ref": {}, "signal": {}, "arrival": {}}
    most = max(len(scn.disturbances) for scn in scenarios)
    sources = np.full((size, max(most, 1), 3), -1, dtype=np.int64)
    source_scale = np.zeros((size, max(most, 1)))
    of = {name: np.zeros(size, dtype=np.int64) for name in ("ref", "arrival")}
    simulated = 0.0
    grids = {}  # the time grids of the tables, by (steps, rate)
    for i, scn in enumerate(scenarios):
        ctrl = scn.build_controller()
        rate = scn.controller.rate_hz
        n = int(round((scn.duration if duration is None else duration) * rate))
        n_sub = int(round(scn.plant_rate_hz / rate))
        kid = kernel_id(ctrl)

        def grid():
            if (n, rate) not in grids:
                grids[n, rate] = np.arange(n) / rate
            return grids[n, rate]

        of["ref"][i] = _shared(tables["ref"], (scn.reference, n, rate),
                               lambda: np.ascontiguousarray(scn.reference.table(grid())))
        for j, d in enumerate(scn.disturbances):
            column, how, scale = disturbance_input(d, scn.plant)
            sources[i, j] = (_shared(tables["signal"], (d, n, rate), lambda: disturbance_signal(d, grid())), column,
                             how)
            source_scale[i, j] = scale
        inner, gains, ap_mem, link, _, _, _ = inner_loop(scn, kid, 0, n_sub)  # the arrivals: once per link
        sim = scn.config.simulation
        of["arrival"][i] = _shared(tables["arrival"], (n, n_sub, sim.delay_s, sim.jitter_s, sim.jitter_seed,
                                                       scn.plant_rate_hz), lambda: arrival_table(scn, n, n_sub))
        kernel_ids[i] = kid
        cps[i, :ctrl.cp.size] = ctrl.cp
        p_ctrls[i] = ctrl.p
        p_plants[i] = scn.plant.as_array()
        mem0[i] = ctrl.mem
        s0[i] = scn.initial_state()
        ints[i] = (n, n_sub, inner, link.shape[0])
        floats[i] = (1.0 / rate, 1.0 / scn.plant_rate_hz, scn.plant_limits.u1_max, scn.plant_limits.tau_max,
                     scn.disturbance_start, rate)
        ap_gains[i] = gains
        ap_mem0[i] = ap_mem
        simulated += n / rate
    stacked = {name: _stack(list(table.values())) for name, table in tables.items()}
    args = (kernel_ids, cps, p_ctrls, mem0, p_plants, s0, stacked["ref"], of["ref"], stacked["signal"], sources,
            source_scale, stacked["arrival"], of["arrival"], ints, floats, ap_gains, ap_mem0)
    return Batch(args=args, size=size, simulated_s=simulated)


def _shared(table: dict, key, make) -> int:
    """The index of `key`'s array in `table`, made by `make()` the first time."""
    if key not in table:
        table[key] = make()
    return list(table).index(key)


def _stack(arrays: list[np.ndarray]) -> np.ndarray:
    """The arrays (rows of different lengths) as one zero-padded array (one row of zeros for none)."""
    if not arrays:
        return np.zeros((1, 1))
    rows = max(a.shape[0] for a in arrays)
    out = np.zeros((len(arrays), rows, *arrays[0].shape[1:]))
    for j, a in enumerate(arrays):
        out[j, :a.shape[0]] = a
    return out


@dataclass
class BatchResult:
    metrics: np.ndarray  # (samples, len(METRICS)), nan where a metric has no value
    simulated_s: float  # simulated time of all the samples [s]
    wall_s: float  # time in the kernel [s]
    threads: int


def run(scenarios: list[Scenario], duration: float | None = None, threads: int | None = None) -> BatchResult:
    """Fly `scenarios` in one batch on `threads` of numba's threads (default: all; 1: on the calling thread,
    `run_batch_serial`, which other threads may run at the same time)."""
    batch = prepare(scenarios, duration)
    serial = threads == 1
    used = 1 if serial else set_threads(threads if threads is not None else 1 << 30)
    out = np.zeros((batch.size, len(METRICS)))
    t0 = time.perf_counter()
    (run_batch_serial if serial else run_batch)(*batch.args, out)
    wall = time.perf_counter() - t0
    simulated = float(np.nansum(out[:, M_SIMULATED]))
    return BatchResult(metrics=out, simulated_s=simulated, wall_s=wall, threads=used)


def warm_up() -> None:
    """Load the compiled kernels (numba's disk cache) by flying one short sample: a Dask worker does it as it
    starts (`dask_setup`, LocalCluster's preload), while the client still checks the samples."""
    from companion import config

    run([config.load("paper")], duration=0.002, threads=1)


def dask_setup(worker) -> None:
    warm_up()


def summary_of(metrics_row: np.ndarray, disturbance_start: float) -> dict:
    """One sample's metrics as `simulate.run`'s summary names them (None where there is no value)."""
    out = {name: (None if not math.isfinite(v) else v) for name, v in zip(METRICS, metrics_row.tolist())}
    for name in ("samples",):
        if out[name] is not None:
            out[name] = int(out[name])
    out["disturbance_start_s"] = disturbance_start if math.isfinite(disturbance_start) else None
    return out
