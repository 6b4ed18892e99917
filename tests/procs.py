"""Test helpers: start the SITL and the companion as real processes on loopback, and always stop them.

The SITL's command line and stopping a child come from slungload/io/processes.py, which `companion demo`
and `companion bench` use too; ports from slungload/io/ports.py.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from slungload.io.processes import sitl_command, stop

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")


@contextmanager
def sitl(config, *endpoints: str, clock: str = "lockstep", extra=(), log_dir=None):
    """A SITL child process; yields the Popen; stopped by its pid on every exit path.  Telemetry off unless
    `extra` names a private ``--zenoh-connect`` (never the default endpoint a user's monitor listens on)."""
    if "--zenoh-connect" not in extra:
        extra = [*extra, "--no-telemetry"]
    cmd = sitl_command(config, *endpoints, clock=clock, log_dir=log_dir, extra=extra)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.3)
        if proc.poll() is not None:
            raise RuntimeError(f"the SITL exited at start: {proc.stderr.read()}")
        yield proc
    finally:
        stop(proc)


def companion(*args: str, timeout: float = 300.0, background: bool = False):
    """Run `companion ARGS`; return the CompletedProcess (or the Popen with background=True).

    `run` and `demo` publish no telemetry unless the test names a private ``--zenoh-connect``: a test must
    never publish on the default endpoint, where a user's `companion monitor` would show its data.
    """
    if args and args[0] in ("run", "demo") and "--zenoh-connect" not in args and "--no-telemetry" not in args:
        args = (*args, "--no-telemetry")
    cmd = [sys.executable, "-m", "companion.cli", *args]
    if background:
        return subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)


@contextmanager
def pty_pair():
    """Two linked ptys from socat: yields (path_a, path_b); socat is killed on every exit path."""
    proc = subprocess.Popen(["socat", "-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"], stderr=subprocess.PIPE,
                            text=True)
    try:
        paths = []
        deadline = time.monotonic() + 10
        while len(paths) < 2:
            if time.monotonic() > deadline:
                raise RuntimeError("socat did not report its ptys")
            line = proc.stderr.readline()
            m = re.search(r"PTY is (\S+)", line)
            if m:
                paths.append(m.group(1))
        yield paths[0], paths[1]
    finally:
        stop(proc)
