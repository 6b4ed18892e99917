"""Waiting for input on a set of links: the one waiter the SITL server and the companion session share.

`InputWaiter(busy_poll).wait(fds, timeout)` blocks until a descriptor has input; with ``busy_poll`` it
first polls without sleeping, for up to BUSY_POLL_S.  A lockstep pair on two CPUs then sees each other's
messages at once instead of paying the wake-up of a sleeping process on another CPU, which on virtual
machines costs more than a whole simulation step (docs/performance.md).  It costs a CPU per side while it
spins: never for two busy-pollers on one CPU.

Spinning only pays while the spinner has its CPU to itself.  When other work competes for it (other
processes, a loaded host), the spinner is preempted mid-spin and its peer waits for it; blocking is then
several times faster (docs/performance.md: 76.5 s against 11.8 s for the demo under load).  So a busy-polling
waiter measures, over each SHARE_WINDOW_S of wall time it did not sleep, the share of it its thread was on
a CPU (`time.thread_time`); below MIN_SHARE the CPU is contended and it blocks instead, trying to spin again
after RETRY_S (doubled after each retry that fails, up to 8x).  Falling back also lets a thread pinned to
one CPU (`--pin-cpu`) run on every CPU it could when the waiter was made: a pinned thread cannot move off a
CPU that other work holds (docs/performance.md, at a load average of 10-13 on 2 CPUs: the 100 s demo
flight took 271 s falling back pinned, 99 s falling back unpinned, 94 s blocking); a retry pins it again.
"""

from __future__ import annotations

import select
from time import monotonic, sleep, thread_time

from slungload.io import affinity

BUSY_POLL_S = 0.002  # lockstep peers answer within ~0.2 ms; past this the peer is stalled: sleep instead
SHARE_WINDOW_S = 0.5  # wall time (not slept) over which a spinner's share of its CPU is measured
MIN_SHARE = 0.6  # below: something else runs on the spinner's CPU (one other runnable thread leaves it 0.5)
RETRY_S = 10.0  # after a fall-back, blocking this long before spinning is tried again for one window
RETRY_MAX_DOUBLINGS = 3  # consecutive failed retries wait 20, 40, then 80 s


class InputWaiter:
    """Waits until one of a set of descriptors has input: one `select.poll` object, rebuilt when the set
    changes (a TCP link's descriptor changes when its peer reconnects).

    With ``busy_poll`` the first BUSY_POLL_S of a wait poll without sleeping, while the thread gets its CPU
    (see the module docstring; `spinning` says which it does now, `fallbacks` counts the switches to
    blocking).  With no descriptor at all (a TCP listener before its client) a wait sleeps, at most
    ``idle_s``.  `clock` and `cpu_clock` (wall and this thread's CPU time) are for tests."""

    def __init__(self, busy_poll: bool = False, idle_s: float = 0.001, *, clock=monotonic, cpu_clock=thread_time):
        self.busy_poll = busy_poll
        self.spinning = busy_poll
        self.fallbacks = 0
        self.idle_s = idle_s
        self._clock = clock
        self._cpu_clock = cpu_clock
        self._fds: tuple = ()
        self._poller = None
        self._window = None  # (wall, cpu time) at the start of the share window, while spinning
        self._slept = 0.0  # wall time slept in the window
        self._retry_at = 0.0
        self._failed_retries = 0  # fall-backs since spinning last held for a whole window
        self._cpus = affinity.thread_cpus()  # where the thread may run before anyone pins it
        self._pinned = None  # its CPUs when it fell back, to pin it again on a retry

    def wait(self, fds, timeout: float) -> None:
        """Return when a descriptor of `fds` is readable or `timeout` s have passed."""
        timeout = max(0.0, timeout)
        fds = tuple(fds)
        if not fds:
            sleep(min(timeout, self.idle_s))
            return
        if fds != self._fds:
            self._poller = select.poll()
            for fd in fds:
                self._poller.register(fd, select.POLLIN)
            self._fds = fds
        poller = self._poller
        if self.busy_poll:
            now = self._clock()
            if self.spinning:
                if self._check_share(now):
                    if self._spin(poller, now, timeout):
                        return
                    after = self._clock()
                    timeout -= after - now
                    if timeout <= 0.0:
                        return
                    self._block(poller, timeout)
                    self._slept += self._clock() - after
                    return
            elif now >= self._retry_at:
                self.spinning = True
                self._window = None
                if self._pinned is not None:
                    affinity.set_thread_cpus(self._pinned)
                    self._pinned = None
        self._block(poller, timeout)

    def _spin(self, poller, start: float, timeout: float) -> bool:
        """Poll without sleeping for up to BUSY_POLL_S (and `timeout`); True when input came."""
        end = start + min(BUSY_POLL_S, timeout)
        clock = self._clock
        now = start
        while now < end:
            if poller.poll(0):
                return True
            now = clock()
        return False

    def _check_share(self, now: float) -> bool:
        """Whether to go on spinning: False (and blocking until RETRY_S) when the last window's CPU share
        was below MIN_SHARE."""
        if self._window is None:
            self._window = (now, self._cpu_clock())
            self._slept = 0.0
            return True
        wall0, cpu0 = self._window
        awake = now - wall0 - self._slept
        if awake < SHARE_WINDOW_S:
            return True
        cpu = self._cpu_clock()
        self._window = (now, cpu)
        self._slept = 0.0
        if (cpu - cpu0) >= MIN_SHARE * awake:
            self._failed_retries = 0
            return True
        self.spinning = False
        self.fallbacks += 1
        self._retry_at = now + RETRY_S * 2 ** min(self._failed_retries, RETRY_MAX_DOUBLINGS)
        self._failed_retries += 1
        pinned = affinity.thread_cpus()
        if self._cpus is not None and pinned is not None and pinned != self._cpus:
            affinity.set_thread_cpus(self._cpus)
            self._pinned = pinned
        return False

    def stats(self) -> dict:
        """For a run's summary: whether it busy-polls, spins now, and how often it fell back to blocking."""
        return {"busy_poll": self.busy_poll, "spinning": self.spinning, "fallbacks": self.fallbacks}

    @staticmethod
    def _block(poller, timeout: float) -> None:
        try:
            poller.poll(timeout * 1000.0)
        except (InterruptedError, ValueError, OSError):
            pass
