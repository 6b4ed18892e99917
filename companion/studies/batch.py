"""Many scenario samples of the offline simulator in one compiled call, with their metrics computed on the fly.

Each sample is a whole scenario (`companion.config.Scenario`): plant and model, controller and its gains,
references, disturbances, link delay and inner loops may all differ.  `prepare` turns the scenarios into
per-sample parameter arrays (reference tables, disturbance signals and arrival tables shared by the samples whose
configs give the same ones); `run_batch` flies every sample with the very step of `companion simulate`
(`simulate.control_step`, the same floating-point operations in the same order), the samples shared out
among numba's threads (`prange`), and keeps no log: it takes the extrema of `companion.metrics.summarize`
step by step and keeps only its sums' terms (e_F^2, e_z^2 and the thrust's and torque's |steps|: 4 doubles a
step, `metrics_row_kept`).

Bit for bit: numpy sums an array pairwise (blocks of 128 summed with 8 accumulators, halves added up;
`numpy/_core/src/umath/loops_utils.h.src`), and so does `companion.metrics.pairwise_sum` over the kept terms at
the end of each sample, over the rows it flew: every sample's metrics equal summarize's of its log, also for a
sample whose state stopped being finite and ended early.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from slungload.autopilot_loops import AM_SIZE, AP_SIZE, LINK_WIDTH
from slungload.jit import njit, prange, set_threads
from slungload.scenario import DIVIDE, MULTIPLY, disturbance_input, disturbance_signal

from companion.config import Scenario
from companion.controllers.base import MEM_SIZE, OUT_SIZE, WORK_SIZE
from companion.metrics import (
    ACC_SIZE, LOG_COLUMNS, PW_DEPTH, SUMMARY_METRICS, metrics_out_kept, metrics_row_kept, metrics_start_kept,
)
from companion.studies.simulate import (
    arrival_table, control_step, inner_loop, kernel_id, require_planar, state_finite,
)

# What the batch returns per sample: summarize's metrics (same names, same order) and the run's own.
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
    row = np.zeros(len(LOG_COLUMNS))
    sat = np.zeros(2)
    kid = kernel_ids[i]
    n_sub = ints[i, I_SUB]
    inner = ints[i, I_INNER]
    dt_plant = floats[i, F_DT_PLANT]
    u1_lim = floats[i, F_U1_MAX]
    tau_lim = floats[i, F_TAU_MAX]
    # The extrema of summarize (companion.metrics) row by row, its sums' terms kept and summed at the end.
    terms = np.empty((4, max(n, 1)))
    stack = np.zeros((4, PW_DEPTH))
    acc = np.zeros(ACC_SIZE)
    metrics_start_kept(acc, start)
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
                     row, sat, inner, gains, ap_mem, link, link_at, arrivals[a_i, k], held, work, ctrl_out)
        metrics_row_kept(acc, terms, row)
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
    metrics_out_kept(acc, terms, (k - 1) * dt_ctrl, o, stack)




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


def prepare(scenarios: list[Scenario], duration: float | None = None, reuse: bool = False) -> Batch:
    """The per-sample arrays of `scenarios`, each flown for `duration` (default: its own), as `simulate.run`
    builds them; the reference tables, the disturbance sources' signals and the arrival tables are made once for
    the samples that share them.  `reuse`: the signals' table (one row of every step per varied seed, 51 MB for
    a chunk of 63 samples of 100 s) goes into this thread's buffer, which the next `reuse` call on the thread
    overwrites (for a batch flown at once, as `run` does: fresh memory each time cost a study's task 0.14 s
    of page faults, 7 % of its time)."""
    for scn in scenarios:
        require_planar(scn, "study")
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
            # The signal itself is made into the stacked table at the end (`_stack_signals`): a recipe here.
            sources[i, j] = (_shared(tables["signal"], (d, n, rate), lambda: (d, grid())), column, how)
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
    stacked = {"ref": _stack(list(tables["ref"].values())), "arrival": _stack(list(tables["arrival"].values())),
               "signal": _stack_signals(list(tables["signal"].values()), _thread_buffer() if reuse else None)}
    args = (kernel_ids, cps, p_ctrls, mem0, p_plants, s0, stacked["ref"], of["ref"], stacked["signal"], sources,
            source_scale, stacked["arrival"], of["arrival"], ints, floats, ap_gains, ap_mem0)
    return Batch(args=args, size=size, simulated_s=simulated)


def _shared(table: dict, key, make) -> int:
    """The index of `key`'s array in `table`, made by `make()` the first time."""
    if key not in table:
        table[key] = make()
    return list(table).index(key)


_BUFFERS = threading.local()


def _thread_buffer() -> dict:
    """This thread's reusable memory for `_stack` (a holder of one flat array, grown as needed)."""
    if not hasattr(_BUFFERS, "holder"):
        _BUFFERS.holder = {"flat": np.empty(0)}
    return _BUFFERS.holder


def _stack(arrays: list[np.ndarray]) -> np.ndarray:
    """The arrays (rows of different lengths) as one zero-padded array (one row of zeros for none)."""
    if not arrays:
        return np.zeros((1, 1))
    rows = max(a.shape[0] for a in arrays)
    out = np.zeros((len(arrays), rows, *arrays[0].shape[1:]))
    for j, a in enumerate(arrays):
        out[j, :a.shape[0]] = a
    return out


def _stack_signals(recipes: list[tuple], holder: dict | None = None) -> np.ndarray:
    """The disturbance signals of `recipes` ((source, time grid) each) as the rows of one zero-padded table
    (one row of zeros for none), made in place: in `holder`'s flat array when given (grown when too small)."""
    if not recipes:
        return np.zeros((1, 1))
    shape = (len(recipes), max(t.size for _, t in recipes))
    if holder is None:
        out = np.zeros(shape)
    else:
        size = shape[0] * shape[1]
        if holder["flat"].size < size:
            holder["flat"] = np.empty(size)
        out = holder["flat"][:size].reshape(shape)
    for j, (d, t) in enumerate(recipes):
        disturbance_signal(d, t, out=out[j, :t.size])
        out[j, t.size:] = 0.0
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
    batch = prepare(scenarios, duration, reuse=True)  # flown at once, before this thread prepares another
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
