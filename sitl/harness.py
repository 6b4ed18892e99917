"""Run a SITL child process and talk to it: the support code of the SITL tests and benchmark.

`SitlProcess` starts ``python -m sitl.cli`` and stops it by its own pid on
every exit path (a context manager).  Its telemetry is off unless the test
asks for it with an endpoint of its own (`sitl_arguments`): a test must never
publish on the default zenoh endpoint, where a user's ``companion monitor``
would show it.  `Client` is a small pymavlink client
on `slungload.io.link` that keeps every message it receives and whose every
wait has a deadline that raises with what it did see.  `memory_link` is a
`Link` on an in-memory datagram transport and `FakeWallClock` a wall clock
that moves only when the SITL waits, for a real-time SITL run in the test's
own process (tests/test_sitl_cli.py, tests/test_sitl_fuzz.py).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

from sitl.autopilot import STATUSTEXT_CHUNK
from slungload.io.dialect import mavlink
from slungload.io.endpoints import parse_mavlink_endpoint
from slungload.io.link import Link, open_link

ROOT = Path(__file__).resolve().parent.parent
STATE_TYPES = frozenset(("LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "DEBUG_VECT"))


def sitl_arguments(args: list[str], telemetry: bool = False) -> list[str]:
    """`args` for ``sitl`` with telemetry off; with `telemetry`, `args` must name a private ``--zenoh-connect``."""
    if not telemetry:
        return [*args, "--no-telemetry"]
    if "--zenoh-connect" not in args:
        raise ValueError("a test SITL publishes telemetry only to an endpoint of its own (--zenoh-connect)")
    return list(args)


class SitlProcess:
    """``sitl`` as a child process; `stop()` (or leaving the `with`) ends it by pid.  `telemetry`: see
    `sitl_arguments`."""

    def __init__(self, args: list[str], env: dict | None = None, telemetry: bool = False):
        self.args = sitl_arguments(args, telemetry)
        self._err = tempfile.TemporaryFile(mode="w+")
        full_env = dict(os.environ)
        full_env.setdefault("MAVLINK20", "1")
        full_env["PYTHONPATH"] = str(ROOT) + os.pathsep + full_env.get("PYTHONPATH", "")
        if env:
            full_env.update(env)
        self.proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", *self.args], cwd=ROOT, env=full_env,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._err)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr(self) -> str:
        self._err.seek(0)
        return self._err.read()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait; SIGKILL if it does not go.  Returns the exit code."""
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout)
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        self._err.close()


class MemoryTransport:
    """pymavlink's UDP transport, in memory: `recv` returns the datagrams queued in `incoming`, one a call;
    every `write` goes to `on_write(data)`."""

    def __init__(self, source_system: int, source_component: int, on_write):
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.incoming: deque = deque()
        self.on_write = on_write

    def recv(self) -> bytes:
        return self.incoming.popleft() if self.incoming else b""

    def write(self, data) -> None:
        self.on_write(bytes(data))

    def close(self) -> None:
        pass


def memory_link(source_system: int, source_component: int, on_write) -> tuple[Link, MemoryTransport]:
    """A datagram `Link` (as ``udpin``) on a `MemoryTransport`; queue input in the transport's `incoming`."""
    conn = MemoryTransport(source_system, source_component, on_write)
    return Link(parse_mavlink_endpoint("udpin:127.0.0.1:0"), conn, None), conn


class Client:
    """A MAVLink peer (ground station or companion) that keeps what it receives."""

    def __init__(self, endpoint: str, source_system: int = 255, source_component: int = 190, tlog=None,
                 baud: int = 115200):
        self.link = open_link(endpoint, source_system=source_system, source_component=source_component, tlog=tlog,
                              baud=baud)
        self.mav = self.link.mav
        self.inbox: list = []
        self.target = (1, 1)
        self.proc: SitlProcess | None = None  # if set, waits fail at once when it has died

    @property
    def port(self) -> int:
        return self.link.local_address()[1]

    def close(self) -> None:
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def send(self, msg) -> None:
        self.link.send(msg)

    def pump(self, timeout: float = 0.0) -> int:
        """Receive what has arrived (waiting up to `timeout` for the first bytes)."""
        fd = self.link.fileno()
        if timeout > 0 and fd is not None:
            import select

            select.select([fd], [], [], timeout)
        n = 0
        while True:  # drain: poll() reads at most 64 datagrams a call
            got = self.link.poll()
            if not got:
                return n
            self.inbox.extend(got)
            n += len(got)

    def clear(self) -> None:
        """Forget what was received (later waits see only newer messages)."""
        self.pump()
        self.inbox.clear()

    def wait(self, mtype: str | tuple, cond=None, timeout: float = 10.0, consume: bool = True):
        """First received message of `mtype` (and `cond(msg)`), within `timeout` s, else TimeoutError.

        The match is taken out of the inbox (with `consume`); the messages around it stay.
        """
        types = (mtype,) if isinstance(mtype, str) else tuple(mtype)
        deadline = time.monotonic() + timeout
        i = 0
        while True:
            while i < len(self.inbox):
                m = self.inbox[i]
                if m.get_type() in types and (cond is None or cond(m)):
                    if consume:
                        del self.inbox[i]
                    return m
                i += 1
            left = deadline - time.monotonic()
            self._check_alive()
            if left <= 0:
                seen = sorted({m.get_type() for m in self.inbox})
                raise TimeoutError(f"no {'/'.join(types)} within {timeout} s; received {len(self.inbox)}: {seen}")
            self.pump(min(left, 0.05))

    def wait_text(self, cond, timeout: float = 10.0) -> str:
        """The first STATUSTEXT whose first chunk satisfies `cond(text)`, its chunks (MAVLink 2 `id`, `chunk_seq`;
        a chunk shorter than the field ends it) joined."""
        first = self.wait("STATUSTEXT", lambda s: s.chunk_seq == 0 and cond(s.text), timeout)
        text = [first.text]
        while first.id and len(text[-1]) == STATUSTEXT_CHUNK:
            nxt = self.wait("STATUSTEXT", lambda s: s.id == first.id and s.chunk_seq == len(text), timeout)
            text.append(nxt.text)
        return "".join(text)

    def _check_alive(self) -> None:
        if self.proc is not None and not self.proc.alive():
            raise RuntimeError(f"the SITL exited ({self.proc.proc.returncode}): {self.proc.stderr()[-2000:]}")

    def all(self, mtype: str) -> list:
        return [m for m in self.inbox if m.get_type() == mtype]

    def wait_heartbeat(self, timeout: float = 20.0, cond=None):
        hb = self.wait("HEARTBEAT", cond, timeout)
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        return hb

    def command(self, command: int, *params: float, timeout: float = 10.0, target=None, use_int: bool = False):
        """COMMAND_LONG (or COMMAND_INT) and its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = target or self.target
        if use_int:
            msg = mavlink.MAVLink_command_int_message(ts, tc, 0, command, 0, 0, p[0], p[1], p[2], p[3], int(p[4]),
                                                      int(p[5]), p[6])
        else:
            msg = mavlink.MAVLink_command_long_message(ts, tc, command, 0, *p)
        self.send(msg)
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout)

    def set_mode_px4(self, main: int, sub: int = 0, timeout: float = 10.0):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                            timeout=timeout)

    def set_mode_ardupilot(self, number: int, timeout: float = 10.0):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number,
                            timeout=timeout)

    def param(self, name: str, timeout: float = 10.0):
        ts, tc = self.target
        self.send(mavlink.MAVLink_param_request_read_message(ts, tc, name.encode(), -1))
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout)

    def set_param(self, name: str, value: float, ptype: int = mavlink.MAV_PARAM_TYPE_REAL32, timeout: float = 10.0):
        ts, tc = self.target
        self.send(mavlink.MAVLink_param_set_message(ts, tc, name.encode(), value, ptype))
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout)

    def set_interval(self, msg_id: int, interval_us: float, timeout: float = 10.0):
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us, timeout=timeout)

    def actuator(self, pitch: float, throttle: float, target=None) -> None:
        ts, tc = target or self.target
        self.send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, ts, tc,
                                                                      [0.0, pitch, 0.0, throttle, 0, 0, 0, 0]))

    def attitude(self, q, thrust: float, type_mask: int = 0b00000111, pitch_rate: float = 0.0, target=None) -> None:
        ts, tc = target or self.target
        self.send(mavlink.MAVLink_set_attitude_target_message(0, ts, tc, type_mask, list(q), 0.0, pitch_rate, 0.0,
                                                              thrust))

    def wait_state_set(self, timeout: float = 10.0) -> dict:
        """The messages of one complete state set (up to and including its PAYLOAD DEBUG_VECT), by type.

        They are taken out of the inbox; other messages (STATUSTEXT, COMMAND_ACK...) stay for `wait`.
        """
        deadline = time.monotonic() + timeout
        out = {}
        while True:
            keep = []
            inbox = self.inbox
            for i, m in enumerate(inbox):
                t = m.get_type()
                if t in STATE_TYPES:
                    out[t] = m
                    if t == "DEBUG_VECT":
                        self.inbox = keep + inbox[i + 1:]
                        return out
                else:
                    keep.append(m)
            self.inbox = keep
            left = deadline - time.monotonic()
            self._check_alive()
            if left <= 0:
                raise TimeoutError(f"no complete state set within {timeout} s; partial: {sorted(out)}")
            self.pump(min(left, 0.05))

    def lockstep(self, n: int, controls=None, timeout: float = 10.0) -> dict:
        """`n` lockstep steps: a setpoint per state set, `controls(state_set) -> (pitch, throttle)`."""
        last = {}
        for _ in range(n):
            pitch, throttle = controls(last) if controls else (0.0, 0.0)
            self.actuator(pitch, throttle)
            last = self.wait_state_set(timeout)
        return last


class FakeWallClock:
    """The wall clock of an in-process real-time SITL: it moves only when the SITL waits (by the time it asked
    to wait) or when the test makes the SITL stall; `script(t, fds)` runs at each wait with the time since boot."""

    def __init__(self, server, script, stalls=(), until=3.0):
        self.t = 1000.0
        self.boot = self.t
        self.server = server
        self.script = script
        self.stalls = sorted(stalls)  # (time since boot at which the SITL stalls [s], for how long [s])
        self.until = until
        self.link_reads = []  # autopilot time [us] each time the SITL's loop came back to its links

    def __call__(self) -> float:
        return self.t

    def wait(self, fds, timeout) -> None:
        self.link_reads.append(self.server.ap.t_us)
        self.t += max(0.0, timeout)
        if self.stalls and self.t - self.boot >= self.stalls[0][0]:
            self.t += self.stalls.pop(0)[1]  # the process was not scheduled: the wait returns late
        self.script(self.t - self.boot, fds)
        if self.t - self.boot >= self.until:
            self.server.stop()


def write_config(path, base: str = "paper", sitl: str = "", overrides=None) -> str:
    """The shipped scenario `base` (resolved) with its [sitl] section replaced by `sitl` (TOML text of [sitl] and
    its subtables) and `overrides` (dotted keys, `slungload.io.config.apply_overrides`) applied, written to
    `path` unvalidated (tests of the SITL's own config errors write bad values through it)."""
    import tomllib

    import tomli_w

    from slungload.io.config import apply_overrides, read_document

    doc = read_document(base)
    doc.pop("sitl", None)
    doc.update(tomllib.loads(sitl))
    path = Path(path)
    path.write_text(tomli_w.dumps(apply_overrides(doc, overrides)))
    return str(path)


def start(tmp_path, sitl: str = "", base: str = "paper", extra: tuple = (), client_endpoint: str = "udpin:127.0.0.1:0",
          log: bool = False):
    """A Client on a free port and a SitlProcess sending to it: (client, process, log dir or None)."""
    cfg = write_config(Path(tmp_path) / "scenario.toml", base, sitl)
    client = Client(client_endpoint)
    args = ["--config", cfg, "--mavlink", f"udpout:127.0.0.1:{client.port}", *extra]
    log_dir = None
    if log:
        log_dir = Path(tmp_path) / "log"
        args += ["--log", str(log_dir)]
    try:
        proc = SitlProcess(args)
    except BaseException:
        client.close()
        raise
    client.proc = proc
    return client, proc, log_dir
