"""`companion bench`: benchmarks and target checks (timings live here, never in tests).

Targets report what docs/performance.md quotes; each prints the command that
produced it.  Other layers register more targets in `TARGETS`.
"""

from __future__ import annotations

import json
import platform
import statistics
import time

CORE_TARGETS = {
    # metric: (limit, comparison, unit scale, label)
    "e_F_rms_before_m": (1e-3, "<=", 1e3, "e_F rms before t = 50 s [mm]"),
    "e_F_rms_after_m": (5e-3, "<=", 1e3, "e_F rms after t = 50 s [mm]"),
    "e_z_rms_m": (1e-3, "<=", 1e3, "e_z rms [mm]"),
    "alpha_max_abs_rad": (0.015, "<=", 1.0, "max |alpha| [rad]"),
    "u1_total_variation_N_per_s": (50.0, "<=", 1.0, "total variation of u1 [N/s]"),
}


def bench_core(args) -> int:
    """The 100 s paper scenario offline: wall time per run and the `improved` targets."""
    from companion.config import load as load_scenario
    from companion.paths import shipped_config
    from companion.studies import simulate
    from slungload.jit import backend

    print(f"# companion bench core --repeat {args.repeat}")
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}, "
          f"kernels: {backend()}")
    results = {}
    for ctrl in ("paper", "improved", "lqr"):
        scn = load_scenario(str(shipped_config("paper")), ctrl)
        t0 = time.perf_counter()
        simulate.run(scn, duration=0.01)  # JIT compile / cache load, not timed
        warm = time.perf_counter() - t0
        walls = []
        for _ in range(args.repeat):
            r = simulate.run(scn)
            walls.append(r.wall_s)
        results[ctrl] = r.summary
        walls.sort()
        p90 = walls[min(len(walls) - 1, int(round(0.9 * (len(walls) - 1))))]
        print(f"{ctrl:9s} 100 s at {scn.controller.rate_hz:g}/{scn.plant_rate_hz:g} Hz: wall p50 "
              f"{statistics.median(walls):.3f} s, p90 {p90:.3f} s, real-time factor "
              f"{100.0 / statistics.median(walls):.0f}x (first call incl. compile/cache {warm:.2f} s)")
    s = results["improved"]
    hover = scn.plant.hover_thrust  # every controller above flew the same scenario
    print("\nimproved on the paper scenario:")
    ok_all = True
    for key, (limit, op, scale, label) in CORE_TARGETS.items():
        v = s[key]
        ok = v <= limit
        ok_all &= ok
        print(f"  {label:36s} {v * scale:10.4f}   target {op} {limit * scale:g}   {'ok' if ok else 'MISSED'}")
    lo, hi = s["u1_min_N"] / hover, s["u1_max_N"] / hover
    ok = lo >= 0.5 and hi <= 2.0
    ok_all &= ok
    print(f"  {'u1 range [x hover]':36s} [{lo:.3f}, {hi:.3f}]   target within [0.5, 2]   {'ok' if ok else 'MISSED'}")
    print("\nversus lqr and paper (same run):")
    for key in ("e_F_rms_before_m", "e_F_rms_after_m", "e_z_rms_m", "alpha_max_abs_rad", "u1_total_variation_N_per_s"):
        scale = CORE_TARGETS[key][2]
        print(f"  {CORE_TARGETS[key][3]:36s} improved {s[key] * scale:10.4f}  lqr {results['lqr'][key] * scale:10.4f}"
              f"  paper {results['paper'][key] * scale:12.4f}")
    return 0 if ok_all else 1


TARGETS = {"core": bench_core}


def bench_simulate(args) -> int:
    """`companion simulate --no-plots` for the 100 s paper scenario as a whole process, run `--repeat` times
    (after one untimed run that fills numba's cache), with its kernels from the kernel library (built first
    when there is none for these sources: `companion build-kernels`) and, for comparison, compiled by numba;
    and what the lockstep CPU probe sees now."""
    import os
    import subprocess
    import sys
    import tempfile

    from companion.studies import kernel_library
    from slungload.io import affinity
    from slungload.io.processes import lockstep_placement

    cmd = [sys.executable, "-m", "companion.cli", "simulate", "--config", "paper", "--no-plots", "--progress", "off"]
    cpus = sorted(affinity.usable_cpus() or ())
    print(f"# companion bench simulate --repeat {args.repeat}")
    print(f"machine: {platform.machine()} python {platform.python_version()}, {len(cpus)} cores"
          + (", PYTHONDONTWRITEBYTECODE set (our modules compiled from source in every run)"
             if os.environ.get("PYTHONDONTWRITEBYTECODE") else ""))
    if not any(kernel_library.library_dir().glob(f"{kernel_library.MODULE_NAME}*")):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "companion.cli", "build-kernels"], check=True,
                       stdout=subprocess.DEVNULL)
        print(f"built the kernel library (companion build-kernels) in {time.perf_counter() - t0:.1f} s")
    for label, env in (("kernel library", {}), ("numba JIT", {"SLUNGLOAD_KERNEL_LIBRARY": "0"})):
        with tempfile.TemporaryDirectory() as tmp:
            walls = []
            for i in range(args.repeat + 1):
                t0 = time.perf_counter()
                subprocess.run(cmd + ["--out", f"{tmp}/run"], check=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, env=dict(os.environ, **env))
                if i:
                    walls.append(time.perf_counter() - t0)
            with open(f"{tmp}/run/summary.json") as fh:
                backend = json.load(fh)["backend"]
        walls.sort()
        p90 = walls[min(len(walls) - 1, int(round(0.9 * (len(walls) - 1))))]
        print(f"companion simulate --no-plots, 100 s paper scenario, whole process, {label}: "
              f"p50 {statistics.median(walls):.2f} s, p90 {p90:.2f} s, min {walls[0]:.2f} s   target <= 0.5 s")
        print(f"  backend: {backend}")
    shares = ", ".join(f"cpu {c} {affinity.cpu_share(c):.2f}" for c in cpus)
    print(f"lockstep CPU probe (share of a 50 ms spin): {shares}; placement: {lockstep_placement()}")
    return 0


TARGETS["simulate"] = bench_simulate


def _elsewhere(module: str, function: str, what: str):
    """A target whose code lives in `module` (imported only when the target runs)."""
    def target(args) -> int:
        import importlib

        return getattr(importlib.import_module(f"companion.studies.{module}"), function)(args)

    target.__doc__ = f"{what} (companion/studies/{module}.py)."
    return target


TARGETS["telemetry"] = _elsewhere("telemetry_bench", "run", "Telemetry publishing inside a 250 Hz control loop")
for _name in ("lockstep", "realtime", "demo"):
    TARGETS[_name] = _elsewhere("bench_flight", f"bench_{_name}", f"The MAVLink path: {_name}")
TARGETS["link"] = _elsewhere("bench_link", "bench_link", "The controllers through a real autopilot's link and loops")
TARGETS["demo3d"] = _elsewhere("bench_demo3d", "bench_demo3d", "Issue 11's 3D targets on the SITL's truth")
for _name in ("batch", "study"):
    TARGETS[_name] = _elsewhere("study", f"bench_{_name}", f"Studies: {_name}")


def add_parser(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks and target checks (see docs/performance.md)")
    b.add_argument("target", nargs="?", default="core", choices=sorted(TARGETS))
    b.add_argument("--repeat", type=int, default=5, help="timed repetitions")
    b.add_argument("--config", help="link, demo3d: the scenario (default px4, demo3d)")
    b.add_argument("--duration", type=float, default=100.0, help="link, demo3d: flight length [s] (default 100)")
    b.add_argument("--samples", type=int, default=1000, help="batch: samples in the batch (default 1000; with "
                                                            "NUMBA_NUM_THREADS=1, the per-sample figure)")
    b.add_argument("--controllers", nargs="*", default=["paper", "lqr"],
                   help="link: also fly these through the same link (default paper lqr)")
    b.add_argument("--out", help="link: also write the table to this file (docs/results/link-CONFIG.md, which "
                                 "`companion results` puts in docs/results.md)")
    b.set_defaults(func=lambda args: TARGETS[args.target](args))


