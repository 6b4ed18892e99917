"""CPU placement of a program's main thread (`--pin-cpu`, `--busy-poll`), shared by `sitl` and `companion run`.

Only the calling thread is pinned: threads started before (the telemetry sender, zenoh's runtime) keep the
other CPUs.  docs/performance.md says why the lockstep pair is placed as it is.
"""

from __future__ import annotations

import argparse
import os
import threading
import time


def usable_cpus() -> set[int] | None:
    """The CPUs this process may run on, or None where the OS has no affinity call."""
    try:
        return os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return None


def cpu_index(text: str) -> int:
    """argparse type of `--pin-cpu`: a CPU this process may run on (checked before anything is opened)."""
    try:
        cpu = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a CPU number, got {text!r}") from None
    cpus = usable_cpus()
    if cpus is None:
        raise argparse.ArgumentTypeError("this system cannot pin threads to CPUs")
    if cpu not in cpus:
        raise argparse.ArgumentTypeError(f"CPU {cpu} is not one this process may run on "
                                         f"({', '.join(str(c) for c in sorted(cpus))})")
    return cpu


def add_arguments(parser: argparse.ArgumentParser, thread: str, waits_for: str) -> None:
    """`--pin-cpu N` (the `thread` on CPU N) and `--busy-poll` (lockstep: spin for `waits_for`)."""
    parser.add_argument("--pin-cpu", type=cpu_index, metavar="N", help=f"run the {thread} on CPU N (docs/performance.md)")
    parser.add_argument("--busy-poll", action="store_true",
                        help=f"lockstep only: poll for {waits_for} without sleeping (for up to 2 ms) instead of "
                             "blocking; with the SITL and the companion both busy-polling, pinned to two different "
                             "CPUs, the fastest lockstep (docs/performance.md)")


def thread_cpus() -> set[int] | None:
    """The CPUs the calling thread may run on (None where the OS has no affinity call)."""
    try:
        return os.sched_getaffinity(threading.get_native_id())
    except (AttributeError, OSError):
        return None


def pin_this_thread(cpu: int) -> set[int]:
    """Run the calling thread on `cpu` only; return its previous CPU set (to restore it)."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(threading.get_native_id(), {cpu})
    return before


def set_thread_cpus(cpus: set[int]) -> None:
    """Let the calling thread run on `cpus` (after `pin_this_thread`, the waiter's fall-back and retry); a
    refusal leaves it as it was."""
    try:
        os.sched_setaffinity(threading.get_native_id(), cpus)
    except OSError:
        pass


def cpu_share(cpu: int, seconds: float = 0.05) -> float:
    """The share of `seconds` of wall time the calling thread, spinning on `cpu`, was on it (1.0: the CPU was
    free; about 0.5 with one other runnable thread there).  The start-up probe of `lockstep_placement`."""
    before = pin_this_thread(cpu)
    try:
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        end = wall0 + seconds
        while (now := time.perf_counter()) < end:
            pass
        return (time.thread_time() - cpu0) / (now - wall0)
    finally:
        set_thread_cpus(before)
