"""Waiting for input on a set of links: the one waiter the SITL server and the companion session share.

`InputWaiter(busy_poll).wait(fds, timeout)` blocks until a descriptor has input; with ``busy_poll`` it
first polls without sleeping, for up to BUSY_POLL_S.  A lockstep pair on two CPUs then sees each other's
messages at once instead of paying the wake-up of a sleeping process on another CPU, which on virtual
machines costs more than a whole simulation step (docs/performance.md).  It costs a CPU per side while it
spins: never for two busy-pollers on one CPU.
"""

from __future__ import annotations

import select
from time import monotonic, sleep

BUSY_POLL_S = 0.002  # lockstep peers answer within ~0.2 ms; past this the peer is stalled: sleep instead


class InputWaiter:
    """Waits until one of a set of descriptors has input: one `select.poll` object, rebuilt when the set
    changes (a TCP link's descriptor changes when its peer reconnects).

    With ``busy_poll`` the first BUSY_POLL_S of a wait poll without sleeping (see the module docstring).
    With no descriptor at all (a TCP listener before its client) a wait sleeps, at most ``idle_s``."""

    def __init__(self, busy_poll: bool = False, idle_s: float = 0.001):
        self.busy_s = BUSY_POLL_S if busy_poll else 0.0
        self.idle_s = idle_s
        self._fds: tuple = ()
        self._poller = None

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
        if self.busy_s > 0.0:
            start = monotonic()
            end = start + min(self.busy_s, timeout)
            now = start
            while now < end:
                if poller.poll(0):
                    return
                now = monotonic()
            timeout -= now - start
            if timeout <= 0.0:
                return
        try:
            poller.poll(timeout * 1000.0)
        except (InterruptedError, ValueError, OSError):
            pass
