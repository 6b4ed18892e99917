"""`companion bench telemetry`: what publishing telemetry costs a 250 Hz control loop.

A synthetic loop runs the shipped `improved` controller (configs/improved.toml,
its `update()`) at 250 Hz on the state consistent with the reference, and
publishes every step (state, reference and control at 250 Hz, timing at
10 Hz) through a `companion router` in another process.  For each design

* ``none``:   no telemetry (the baseline),
* ``queued``: `companion.telemetry.TelemetryPublisher` as shipped (hand-off to
  a bounded queue that a background thread drains every 10 ms, encoding and
  ``put()``ing),
* ``woken``:  the same with ``flush_interval = 0``: the hand-off also wakes the
  thread at every step (one futex call in the loop, lower delivery latency),
* ``direct``: encode and ``put()`` inside the loop (the alternative),

with 0 and with 4 subscribers (each in its own process, using the monitor's
receiving code), it reports the publish call's cost and the loop's latency
(controller + publish) p50/p90/max, overruns of the 4 ms period, and the
fraction of samples each subscriber received.
"""

from __future__ import annotations

import json
import math
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from importlib.metadata import version

import numpy as np

from slungload import flatness
from slungload.references import REF_F, REF_Z
from slungload.io.ports import free_tcp_port
from slungload.io.telemetry import (
    DEFAULT_RATES, Decimator, TelemetryConfig, control_body, encode, key_expr, reference_body, state_body, zenoh_config,
)
from companion.telemetry import LoopTiming, TelemetryPublisher

RATE_HZ = 250.0
SUBSCRIBERS = 4
STEPS_PER_REPEAT = 500  # 2 s at 250 Hz
WARMUP_STEPS = 250


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


class DirectPublisher:
    """The alternative design: encode and put() inside the loop's call (same topics, rates and payloads)."""

    def __init__(self, config: TelemetryConfig, vehicle_id: str):
        import zenoh

        self.session = zenoh.open(zenoh_config(config.mode, config.listen, config.connect))
        self.vehicle, self.run, self.seq = vehicle_id, "direct00", {}
        self.pubs = {t: self.session.declare_publisher(key_expr(vehicle_id, t),
                                                       congestion_control=zenoh.CongestionControl.DROP)
                     for t in ("state", "reference", "control", "timing")}
        self.dec = {t: Decimator(DEFAULT_RATES[t]) for t in self.pubs}
        self.steps = 0

    def _put(self, topic, t, wall, body):
        seq = self.seq.get(topic, 0)
        self.seq[topic] = seq + 1
        self.pubs[topic].put(encode(self.vehicle, topic, "companion", self.run, seq, t, wall, body))

    def publish_step(self, t, state, reference, command, timing):
        self.steps += 1
        wall = time.time()
        if self.dec["state"].due(t):
            self._put("state", t, wall, state_body(state.tolist()))
        if self.dec["reference"].due(t):
            self._put("reference", t, wall, reference_body(reference.tolist()))
        if self.dec["control"].due(t):
            self._put("control", t, wall, control_body(command))
        if self.dec["timing"].due(t):
            self._put("timing", t, wall, {"period": timing[0], "period_max": timing[0], "latency": timing[1],
                                          "latency_max": timing[1], "overruns": timing[2], "steps": self.steps,
                                          "dropped": 0})

    def close(self):
        self.session.close()


class _Proc:
    """A child process, stopped by its pid on every exit path."""

    def __init__(self, args):
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                  text=True, env=env)
        self.lines: list[str] = []
        self.err: list[str] = []
        self._t = [threading.Thread(target=lambda: self.lines.extend(self.p.stdout), daemon=True),
                   threading.Thread(target=lambda: self.err.extend(self.p.stderr), daemon=True)]
        for t in self._t:
            t.start()

    def wait_for(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred(self):
            if self.p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{what}: {''.join(self.err)[-500:] or 'timed out'}")
            time.sleep(0.05)

    def stop(self, timeout: float = 10.0) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.p.pid, signal.SIGKILL)
                self.p.wait(timeout)
        for t in self._t:
            t.join(5)


def subscriber_main(endpoint: str) -> int:
    """A subscriber process: the monitor's receiving code, until SIGTERM; prints its counts as JSON."""
    from companion.ground.board import Board
    from companion.ground.listener import Listener

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    board = Board()
    listener = Listener(board, (endpoint,))
    if not listener.wait_subscribed(30):
        return 1
    print("ready", flush=True)
    stop.wait(600)  # the bench stops us long before this
    listener.close()
    with board.lock:
        # The companion's run (the bench has one publisher per vehicle id).
        out = {name: {t: [tv.count, tv.lost] for t, tv in v.stream("companion").topics.items()}
               for name, v in board.vehicles.items() if v.stream("companion") is not None}
    print(json.dumps({"vehicles": out, "malformed": board.malformed}), flush=True)
    return 0


def _loop(ctrl, states, refs, pub, steps: int) -> dict:
    """Run `steps` control steps at 250 Hz (after a warm-up), publishing each; return the timings [s]."""
    dt = 1.0 / RATE_HZ
    n = WARMUP_STEPS + steps
    compute, publish, latency = np.empty(n), np.empty(n), np.empty(n)
    overruns = 0
    period = dt
    last_start = None
    start = time.perf_counter()
    ctrl.reset()
    for k in range(n):
        target = start + k * dt
        now = time.perf_counter()
        if target > now:
            time.sleep(target - now)
        ta = time.perf_counter()
        if last_start is not None:
            period = ta - last_start
        last_start = ta
        t = k * dt
        cmd = ctrl.update(t, states[k], refs[k])
        tb = time.perf_counter()
        if pub is not None:
            pub.publish_step(t, states[k], refs[k], cmd, LoopTiming(period, latency[k - 1] if k else 0.0, overruns))
        tc = time.perf_counter()
        compute[k], publish[k], latency[k] = tb - ta, tc - tb, tc - ta
        if tc - target > dt:
            overruns += 1
    sl = slice(WARMUP_STEPS, n)
    return {"compute": compute[sl], "publish": publish[sl], "latency": latency[sl], "overruns": overruns}


def run(args) -> int:
    from companion import config
    from companion.paths import shipped_config

    repeat = max(1, int(getattr(args, "repeat", 5)))
    steps = STEPS_PER_REPEAT * repeat
    scn = config.load(shipped_config("improved"))
    ctrl = scn.build_controller()
    n = WARMUP_STEPS + steps
    refs = scn.reference.table(np.arange(n) / RATE_HZ)
    states = np.array([flatness.state(r[REF_F:REF_F + 6], r[REF_Z], r[REF_Z + 1], scn.plant) for r in refs])
    print(f"# companion bench telemetry --repeat {repeat}")
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, python {platform.python_version()}, "
          f"eclipse-zenoh {version('eclipse-zenoh')}, numpy {np.__version__}")
    print(f"loop: {RATE_HZ:g} Hz, controller {scn.controller.type} (configs/improved.toml, update()), {steps} timed "
          f"steps per row after {WARMUP_STEPS} warm-up; publishing state, reference, control every step, timing at "
          f"{DEFAULT_RATES['timing']:g} Hz; through a `companion router` process; subscribers in their own processes")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs: list[_Proc] = []
    rows = []
    try:
        router = _Proc([sys.executable, "-m", "companion.cli", "router", "--listen", ep])
        procs.append(router)
        router.wait_for(lambda p: any("listening" in line for line in p.err), 30, "the router did not start")
        rows.append(("none", 0, _loop(ctrl, states, refs, None, steps), None))
        for n_sub in (0, SUBSCRIBERS):
            for design in ("queued", "woken", "direct"):
                subs = [_Proc([sys.executable, "-m", "companion.studies.telemetry_bench", "subscribe", ep])
                        for _ in range(n_sub)]
                procs.extend(subs)
                for s in subs:
                    s.wait_for(lambda p: "ready\n" in p.lines, 30, "a subscriber did not start")
                vehicle = f"bench-{design}-{n_sub}"
                pub = (TelemetryPublisher(TelemetryConfig(connect=(ep,)), vehicle) if design == "queued"
                       else TelemetryPublisher(TelemetryConfig(connect=(ep,), flush_interval=0.0), vehicle)
                       if design == "woken" else DirectPublisher(TelemetryConfig(connect=(ep,)), vehicle))
                if design != "direct":
                    deadline = time.monotonic() + 30
                    while not pub.stats()["connected"]:
                        if time.monotonic() > deadline:
                            raise RuntimeError("the publisher did not connect to the router")
                        time.sleep(0.05)
                time.sleep(0.5)  # let the subscribers' routes reach the publisher
                try:
                    timing = _loop(ctrl, states, refs, pub, steps)
                finally:
                    pub.close()
                time.sleep(0.5)  # the last samples in flight
                delivered = []
                for s in subs:
                    s.stop()
                    counts = json.loads(s.lines[-1])["vehicles"].get(vehicle, {})
                    got, lost = counts.get("state", [0, 0])
                    delivered.append(got / n)  # every one of the n steps (warm-up included) published a state
                rows.append((design, n_sub, timing, delivered))
    finally:
        for p in procs:
            p.stop()
    us = 1e6
    print(f"\n{'design':8s} {'subs':>4s}   {'publish call [us]':>20s}   {'loop latency [us]':>26s}   "
          f"{'overruns':>8s}   state delivered")
    print(f"{'':8s} {'':4s}   {'p50':>9s} {'p90':>10s}   {'p50':>8s} {'p90':>8s} {'max':>8s}")
    for design, n_sub, tm, delivered in rows:
        pub_txt = ("-".rjust(9) + "-".rjust(11)) if design == "none" else \
            f"{_pct(tm['publish'], 50) * us:9.1f} {_pct(tm['publish'], 90) * us:10.1f}"
        dl = "-" if delivered is None else ("n/a" if not delivered else f"min {100 * min(delivered):.1f} %")
        print(f"{design:8s} {n_sub:4d}   {pub_txt}   {_pct(tm['latency'], 50) * us:8.1f} "
              f"{_pct(tm['latency'], 90) * us:8.1f} {tm['latency'].max() * us:8.0f}   {tm['overruns']:8d}   {dl}")
    base = rows[0][2]["compute"]
    print(f"\ncontroller update() alone (baseline row): p50 {_pct(base, 50) * us:.1f} us, p90 {_pct(base, 90) * us:.1f} us")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "subscribe":
        sys.exit(subscriber_main(sys.argv[2]))
    print("usage: python -m companion.studies.telemetry_bench subscribe ENDPOINT (the bench's subscriber processes)",
          file=sys.stderr)
    sys.exit(2)
