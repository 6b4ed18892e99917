"""Child processes of the project's own programs: the command that starts the SITL, where a lockstep pair
runs, and stopping a child by its pid on every exit path.

Used by `companion demo` and `companion bench` (which start a SITL next to the flight they fly) and by the
tests (which start both programs).  It names the programs by module (``python -m sitl.cli``) and imports
neither.
"""

from __future__ import annotations

import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass

from slungload.io import affinity
from slungload.io.waiter import MIN_SHARE


def sitl_command(config, *endpoints: str, clock: str = "lockstep", log_dir=None, extra=()) -> list[str]:
    """The command line of `sitl` with this interpreter: `config`, one ``--mavlink`` per endpoint, `extra` flags."""
    cmd = [sys.executable, "-m", "sitl.cli", "--config", str(config), "--clock", clock]
    for ep in endpoints:
        cmd += ["--mavlink", ep]
    if log_dir is not None:
        cmd += ["--log", str(log_dir)]
    return cmd + list(extra)


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """Terminate a child by its pid, then kill it if it does not go."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


@contextmanager
def running(cmd: list[str], **popen):
    """`cmd` as a child process (Popen keyword arguments as given); yields the Popen, stopped on every exit path.

    The child runs in a session (and process group) of its own: Ctrl-C at a terminal signals the foreground
    group, the parent alone then, which still has its child to use while it winds down (the demo's flight
    leaves the vehicle safe through the SITL) before it stops it here.
    """
    proc = subprocess.Popen(cmd, start_new_session=True, **popen)
    try:
        yield proc
    finally:
        stop(proc)


@dataclass(frozen=True)
class LockstepPlacement:
    """Where the two lockstep main threads run, and whether they busy-poll.

    The SITL's simulation thread and the companion's control thread hand every step to each other.  A
    sleeping thread woken from another CPU costs more than the step itself on this project's virtual
    machines; two threads on one CPU pay a context switch and each other's cache misses instead.  Each on a
    CPU of its own, busy-polling for the other's next message, is the fastest by far (docs/performance.md).
    Everything else (the zenoh router, the telemetry threads) is left to the scheduler.
    """

    sitl_cpu: int | None
    control_cpu: int | None
    busy_poll: bool

    def sitl_args(self) -> list[str]:
        return self._args(self.sitl_cpu)

    def run_args(self) -> list[str]:
        return self._args(self.control_cpu)

    def _args(self, cpu: int | None) -> list[str]:
        """The `--pin-cpu`/`--busy-poll` flags, the same for `sitl` and `companion run`."""
        return ([] if cpu is None else ["--pin-cpu", str(cpu)]) + (["--busy-poll"] if self.busy_poll else [])


def lockstep_placement(share=affinity.cpu_share) -> LockstepPlacement:
    """Two CPUs of this process's set, busy-polling, when both are free: a short spin on each
    (`share(cpu)`, slungload.io.affinity.cpu_share) got at least waiter.MIN_SHARE of it.  Otherwise, and with
    one CPU (or no affinity), neither pinned nor busy: two busy-pollers on one CPU would each spin through
    the other's turn, and a spinner sharing its CPU with other work is preempted mid-spin while its peer
    waits (docs/performance.md).  Once flying, each side's waiter keeps measuring and falls back to blocking
    (slungload.io.waiter)."""
    cpus = sorted(affinity.usable_cpus() or ())
    if len(cpus) < 2:
        return LockstepPlacement(None, None, False)
    pair = cpus[-2], cpus[-1]
    if min(share(cpu) for cpu in pair) < MIN_SHARE:
        return LockstepPlacement(None, None, False)
    return LockstepPlacement(*pair, True)
