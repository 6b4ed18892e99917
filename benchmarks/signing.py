"""A signed lockstep flight under attack: the share of forged and replayed frames refused, the share of the
legit stream passed, and the flight against the same flight unsigned (docs/reliability.md, "Signing").

    .venv/bin/python benchmarks/signing.py [--forged 10000] [--duration 20] [--config improved] [--seed 0]

Flies the scenario twice in lockstep, SITL and companion as child processes: unsigned and unattacked, then
both with a fresh key (`companion keygen`) and `sitl.forgery.Forger` in the path, which passes every frame
on and sends the SITL `--forged` frames of its own (unsigned, wrongly signed, replayed; spread over the
flight).  Reports what the SITL refused by reason against what was sent, the companion's frames it accepted
against those passed on, and both flights' e_F.  The bounded version runs in tests/test_signing.py.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.forgery import Forger  # noqa: E402
from slungload.io.ports import free_udp_port  # noqa: E402
from slungload.io.processes import running, sitl_command  # noqa: E402

ENV = dict(os.environ, MAVLINK20="1", PYTHONPATH=str(ROOT))
RATE_HZ = 1000.0  # the shipped scenarios' controller rate: one legit setpoint a step


def companion_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


def flight(config: str, run_dir: Path, duration: float, key_file: Path | None = None, forged: int = 0,
           seed: int = 0) -> dict:
    """One lockstep flight; with `key_file` both sides sign and `forged` frames are sent by a `Forger` in the
    path.  Returns the companion's summary, the SITL's status and the forger's counts."""
    signing = ["--signing-key", str(key_file)] if key_file is not None else []
    port = free_udp_port()
    sitl_log = run_dir / "sitl"
    cmd = sitl_command(config, f"udpin:127.0.0.1:{port}", log_dir=sitl_log, extra=["--no-telemetry", *signing])
    steps = duration * RATE_HZ
    forger = Forger(port, forged, per_datagram=min(1.0, 1.5 * forged / steps), seed=seed)
    try:
        with running(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) as sitl:
            # Its links open before the companion's first frame: every frame passed on then reaches it.
            for line in sitl.stderr:
                if " Hz on " in line:
                    break
            else:
                raise RuntimeError(f"the SITL exited at start ({sitl.wait()})")
            companion = subprocess.Popen(
                companion_command("run", "--connect", f"udpout:127.0.0.1:{forger.port}", "--config", config,
                                  "--lockstep", "--duration", str(duration), "--log", str(run_dir / "companion"),
                                  "--no-telemetry", *signing),
                cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                forger.run(lambda: companion.poll() is not None)
                out, err = companion.communicate()
            finally:
                if companion.poll() is None:
                    companion.kill()
                    companion.wait()
            sitl.terminate()
            sitl.wait(10)
    finally:
        forger.close()
    if companion.returncode != 0:
        raise RuntimeError(f"the companion exited {companion.returncode}: {err[-2000:]}")
    return {"summary": json.loads((run_dir / "companion" / "summary.json").read_text()),
            "status": json.loads((sitl_log / "status.json").read_text()),
            "injected": dict(forger.injected), "expected": forger.expected_refusals(),
            "legit_frames": forger.legit_frames, "stdout": out, "stderr": err}


def attacked(config: str, work: Path, duration: float, forged: int, seed: int = 0) -> dict:
    """The signed flight under attack, with a fresh key in `work`: the figures of docs/reliability.md."""
    key_file = work / "signing.key"
    subprocess.run(companion_command("keygen", str(key_file)), cwd=ROOT, env=ENV, check=True,
                   stdout=subprocess.DEVNULL)
    r = flight(config, work / "signed", duration, key_file, forged, seed)
    st = r["status"]
    refused = st["signing"]["refused"]
    sent = sum(r["injected"].values())
    link = st["links"][0]
    return {**r, "key_file": key_file, "sent": sent, "refused": refused, "refused_total": sum(refused.values()),
            # Every frame the SITL accepted came from the companion (a forgery it accepted would be counted here
            # and missing from the refusals).
            "legit_accepted": link["rx_messages"], "e_F": r["summary"]["e_F_rms_before_m"]}


def frame_cost(n: int = 20000) -> dict:
    """Microseconds to pack and to check one setpoint frame, unsigned and signed (`Signing` on both ends)."""
    import time

    from sitl.harness import memory_link
    from slungload.io.dialect import mavlink
    from slungload.io.signing import Signing

    key = os.urandom(32)
    out = {}
    for signed in (False, True):
        frames = []
        tx, _ = memory_link(1, 191, frames.append)
        rx, transport = memory_link(1, 1, lambda data: None)
        if signed:
            Signing(key).attach(tx, 0)
            Signing(key).attach(rx, 0)
        msg = mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, 0.01, 0.0, 0.34, 0, 0, 0, 0])
        t0 = time.perf_counter()
        for _ in range(n):
            tx.send(msg)
        t1 = time.perf_counter()
        got = 0
        for f in frames:
            transport.incoming.append(f)
            got += len(rx.poll())
        t2 = time.perf_counter()
        assert got == n
        out["signed" if signed else "unsigned"] = (1e6 * (t1 - t0) / n, 1e6 * (t2 - t1) / n)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--forged", type=int, default=10_000, help="frames the attacker sends (default 10000)")
    p.add_argument("--duration", type=float, default=20.0, help="flight length [s] (default 20)")
    p.add_argument("--config", default="improved", help="scenario (default improved)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for what, (pack_us, check_us) in frame_cost().items():
        print(f"{what:8s} setpoint frame: send {pack_us:.1f} us, receive {check_us:.1f} us (this process)")
    config = str(ROOT / "configs" / f"{args.config}.toml") if "/" not in args.config else args.config
    with tempfile.TemporaryDirectory(prefix="signing-bench-") as tmp:
        work = Path(tmp)
        plain = flight(config, work / "plain", args.duration)
        a = attacked(config, work, args.duration, args.forged, args.seed)
    print(f"signed lockstep flight, {args.duration:g} s of {args.config}, {a['sent']} frames forged or replayed "
          f"({', '.join(f'{k} {v}' for k, v in sorted(a['injected'].items()))})")
    print(f"refused: {a['refused_total']} of {a['sent']} ({100.0 * a['refused_total'] / max(1, a['sent']):.2f} %); "
          f"by reason {a['refused']} (expected {a['expected']})")
    print(f"legit frames accepted: {a['legit_accepted']} of {a['legit_frames']} passed on "
          f"({100.0 * a['legit_accepted'] / max(1, a['legit_frames']):.2f} %)")
    e_plain = plain["summary"]["e_F_rms_before_m"]
    print(f"e_F rms: signed under attack {1e3 * a['e_F']:.6f} mm, unsigned {1e3 * e_plain:.6f} mm; "
          f"outcome {a['summary']['outcome']['name']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
