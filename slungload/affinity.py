"""CPU placement of a program's main thread (`--pin-cpu`), shared by `sitl` and `companion run`.

Only the calling thread is pinned: threads started before (the telemetry sender, zenoh's runtime) keep the
other CPUs.  docs/performance.md says why the lockstep pair is placed as it is.
"""

from __future__ import annotations

import argparse
import os
import threading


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


def pin_this_thread(cpu: int) -> set[int]:
    """Run the calling thread on `cpu` only; return its previous CPU set (to restore it)."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(threading.get_native_id(), {cpu})
    return before


def unpin_this_thread(cpus: set[int]) -> None:
    os.sched_setaffinity(threading.get_native_id(), cpus)
