"""Busy-polling only while it helps (slungload.io.waiter, slungload.io.processes.lockstep_placement): a spinner
whose CPU is contended falls back to blocking and tries again later; time slept waiting for a stalled peer is
not taken for contention; the lockstep placement blocks when the start-up probe finds the CPUs busy.  Fake
clocks: nothing here depends on how loaded the machine is."""

import os
import socket

import pytest

from slungload.io import affinity
from slungload.io.processes import LockstepPlacement, lockstep_placement
from slungload.io.waiter import RETRY_S, InputWaiter


class FakeClocks:
    """Wall time that moves 1 ms per reading (a spin ends), and this thread's CPU time that moves `share` of it."""

    def __init__(self, share: float):
        self.wall = 0.0
        self.cpu = 0.0
        self.share = share

    def clock(self) -> float:
        self.wall += 0.001
        self.cpu += 0.001 * self.share
        return self.wall

    def cpu_clock(self) -> float:
        return self.cpu


@pytest.fixture
def idle_socket():
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sk.bind(("127.0.0.1", 0))
    yield sk
    sk.close()


@pytest.fixture
def fake_sleep(monkeypatch):
    """The blocking poll as a sleep of the whole timeout on the fake wall clock (no input ever comes)."""
    clocks = []

    def block(poller, timeout):
        clocks[0].wall += timeout

    monkeypatch.setattr(InputWaiter, "_block", staticmethod(block))
    return clocks


def waiter_on(clocks: FakeClocks, fake_sleep) -> InputWaiter:
    fake_sleep[:] = [clocks]
    return InputWaiter(True, clock=clocks.clock, cpu_clock=clocks.cpu_clock)


def test_a_spinner_with_its_cpu_to_itself_keeps_spinning(idle_socket, fake_sleep):
    clocks = FakeClocks(share=0.95)
    w = waiter_on(clocks, fake_sleep)
    while clocks.wall < 5.0:
        w.wait([idle_socket.fileno()], 0.0015)
    assert w.spinning and w.fallbacks == 0


def test_a_spinner_on_a_contended_cpu_blocks_then_tries_again(idle_socket, fake_sleep):
    clocks = FakeClocks(share=0.3)  # preempted most of the time
    w = waiter_on(clocks, fake_sleep)
    while clocks.wall < 1.0:
        w.wait([idle_socket.fileno()], 0.0015)
    assert not w.spinning and w.fallbacks == 1
    while clocks.wall < RETRY_S / 2:  # blocking now, the whole retry interval
        w.wait([idle_socket.fileno()], 0.0015)
        assert not w.spinning
    clocks.share = 1.0  # the other work is gone
    clocks.wall += RETRY_S
    w.wait([idle_socket.fileno()], 0.0015)
    assert w.spinning
    while clocks.wall < RETRY_S * 2 + 5.0:
        w.wait([idle_socket.fileno()], 0.0015)
    assert w.spinning and w.fallbacks == 1


def test_waiting_for_a_stalled_peer_is_not_contention(idle_socket, fake_sleep):
    """Each wait spins its 2 ms and sleeps the rest (the peer answers late): the sleep is not counted as a
    CPU the spinner did not get."""
    clocks = FakeClocks(share=1.0)
    w = waiter_on(clocks, fake_sleep)
    while clocks.wall < 5.0:
        w.wait([idle_socket.fileno()], 0.05)
    assert w.spinning and w.fallbacks == 0


def test_a_blocking_waiter_never_spins(idle_socket, fake_sleep):
    clocks = FakeClocks(share=1.0)
    fake_sleep[:] = [clocks]
    w = InputWaiter(False, clock=clocks.clock, cpu_clock=clocks.cpu_clock)
    w.wait([idle_socket.fileno()], 0.05)
    assert not w.spinning and clocks.wall == pytest.approx(0.05)  # no clock read: no spin


def test_the_placement_blocks_when_the_probe_finds_the_cpus_contended(monkeypatch):
    monkeypatch.setattr(affinity, "usable_cpus", lambda: {0, 1, 2})
    asked = []

    def probe(share):
        return lambda cpu: asked.append(cpu) or share

    assert lockstep_placement(probe(1.0)) == LockstepPlacement(1, 2, True)
    assert sorted(asked) == [1, 2]
    assert lockstep_placement(probe(0.3)) == LockstepPlacement(None, None, False)
    monkeypatch.setattr(affinity, "usable_cpus", lambda: {0})
    assert lockstep_placement(probe(1.0)) == LockstepPlacement(None, None, False)


def test_the_probe_restores_the_threads_cpus():
    before = os.sched_getaffinity(0)
    share = affinity.cpu_share(min(before), seconds=0.01)
    assert os.sched_getaffinity(0) == before
    assert 0.0 <= share <= 1.5  # CPU time and wall time are read by different clocks


def test_a_pinned_spinner_is_unpinned_when_it_falls_back_and_pinned_again_to_retry(idle_socket, fake_sleep,
                                                                                    monkeypatch):
    where = [{0, 1}]  # the thread's CPUs as the fake OS sees them
    monkeypatch.setattr(affinity, "thread_cpus", lambda: set(where[0]))
    monkeypatch.setattr(affinity, "set_thread_cpus", lambda cpus: where.__setitem__(0, set(cpus)))
    clocks = FakeClocks(share=0.3)
    w = waiter_on(clocks, fake_sleep)  # made before the pinning, as `sitl` and `companion run` make it
    where[0] = {1}  # --pin-cpu 1
    while w.spinning:
        w.wait([idle_socket.fileno()], 0.0015)
    assert where[0] == {0, 1}  # blocking, free to run where the scheduler finds room
    clocks.wall += RETRY_S
    w.wait([idle_socket.fileno()], 0.0015)
    assert w.spinning and where[0] == {1}
    while w.spinning:  # still contended: the next retry waits twice as long
        w.wait([idle_socket.fileno()], 0.0015)
    assert where[0] == {0, 1} and w.fallbacks == 2
    clocks.wall += RETRY_S
    w.wait([idle_socket.fileno()], 0.0015)
    assert not w.spinning
    clocks.wall += RETRY_S
    w.wait([idle_socket.fileno()], 0.0015)
    assert w.spinning
