"""Lockstep throughput of the SITL: steps/s with the full state set streamed every step.

    .venv/bin/python benchmarks/sitl_lockstep.py [--steps 20000] [--repeat 5] [--rate 500] [--personality px4]
                                                 [--cpu 0 | --cpu -1]

Starts `sitl` as a child process (lockstep, udpout to this process), then
plays a minimal pymavlink responder: it asks for LOCAL_POSITION_NED,
ATTITUDE, ATTITUDE_QUATERNION, HIGHRES_IMU and DEBUG_VECT every step, and
answers each complete state set (PAYLOAD last) with one
SET_ACTUATOR_CONTROL_TARGET (a hover).  Both processes are pinned to one
core by default (`--cpu -1`: let the scheduler spread them over the cores).
Reports steps/s at the p50 and p90 of the time per step over the repeats.  Timings are for docs/performance.md, never for tests.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import select
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from slungload.io.schema import STATE_STREAMS  # noqa: E402
from sitl.harness import SitlProcess  # noqa: E402
from sitl.streams import STREAM_MSG  # noqa: E402
from slungload.jit import backend  # noqa: E402
from slungload.io.dialect import mavlink  # noqa: E402
from slungload.io.link import open_link  # noqa: E402

STATE_IDS = tuple(STREAM_MSG[k] for k in STATE_STREAMS)  # the state set, PAYLOAD (DEBUG_VECT) last


def run(args) -> list[float]:
    if args.cpu >= 0:
        # Both processes on one core (the child inherits the mask): the hand-over is a context switch, with no
        # cross-core wake-up; and it measures what one core delivers.
        os.sched_setaffinity(0, {args.cpu})
    link = open_link("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = link.local_address()[1]
    cmd = ["--config", args.config, "--mavlink", f"udpout:127.0.0.1:{port}", "--rate", str(args.rate),
           "--personality", args.personality]
    results = []
    with SitlProcess(cmd) as sitl:
        mav = link.mav
        deadline = time.monotonic() + 60
        while not any(m.get_type() == "HEARTBEAT" for m in link.poll()):
            if time.monotonic() > deadline or not sitl.alive():
                raise SystemExit(f"no heartbeat from the SITL: {sitl.stderr()}")
            select.select([link.fileno()], [], [], 0.1)
        period_us = int(1e6 / args.rate)
        for mid in STATE_IDS:
            link.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                                           period_us, 0, 0, 0, 0, 0))
        hover = 0.343
        sp = mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, 0.0, 0.0, hover, 0, 0, 0, 0])
        sock = link.conn.port
        sock.settimeout(5.0)  # blocking receive: one system call per reply
        parse = mav.parse_buffer
        for r in range(args.repeat + 1):  # the first run warms up (JIT cache, caches) and is not counted
            n = 0
            t0 = time.perf_counter()
            link.send(sp)
            while n < args.steps:
                data, addr = sock.recvfrom(65535)
                link.conn.clients.add(addr)
                msgs = parse(data) or ()
                if any(m._header.msgId == STATE_IDS[-1] for m in msgs):
                    n += 1
                    sock.sendto(sp.pack(mav), addr)
                    mav.seq = (mav.seq + 1) & 0xFF
            dt = time.perf_counter() - t0
            if r:
                results.append(args.steps / dt)
            time.sleep(0.05)
            sock.setblocking(False)
            while link.poll():
                pass
            sock.settimeout(5.0)
    link.close()
    return results


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--personality", default="px4", choices=("px4", "ardupilot"))
    ap.add_argument("--cpu", type=int, default=0, help="pin SITL and responder to this core (-1: no pinning)")
    args = ap.parse_args()
    rates = run(args)
    # Percentiles of the time per step over the repeats: p90 is the slow side.
    per_step = sorted(1.0 / r for r in rates)
    p50 = statistics.median(per_step)
    p90 = per_step[min(len(per_step) - 1, int(math.ceil(0.9 * len(per_step))) - 1)]
    pin = f"pinned to cpu {args.cpu}" if args.cpu >= 0 else "not pinned"
    print(f"machine: {platform.machine()}  python {platform.python_version()}, kernels: {backend()}, "
          f"{os.cpu_count()} cores, both processes {pin}")
    print(f"sitl lockstep {args.rate:g} Hz ({args.personality}), full state set every step, "
          f"{args.steps} steps x {args.repeat}: steps/s p50 {1 / p50:.0f}, p90 {1 / p90:.0f} "
          f"(step p50 {p50 * 1e6:.0f} us, p90 {p90 * 1e6:.0f} us); real-time factor at p50 "
          f"{1 / p50 / args.rate:.1f}x")

if __name__ == "__main__":
    main()
