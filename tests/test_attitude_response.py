"""The watchdog's attitude response check (attitude-level commands: the cascade, planar and 3D) and the SITL's
autopilot that accepts SET_ATTITUDE_TARGET without applying it ([sitl.faults] ignore_attitude_target_from_s).

In process: the check fed a synthetic autopilot that flies the commanded tilts (never judged) or holds level (judged
ignored, named); the SITL vehicle counting unapplied setpoints as accepted while it holds.  End to end, in lockstep:
a planar and a 3D cascade flight against that autopilot end with exit 9 and the check's reason, where without the
check they were flown to exit 0 (the healthy flights of both are tests/test_real_link.py's and test_flight3d.py's).
"""

import json
import math
import os

os.environ.setdefault("MAVLINK20", "1")

import pytest

from companion.mission import Outcome
from companion.mavlink.watchdog import SetpointsIgnored, Watchdog
from sitl.config import load as load_sitl
from sitl.vehicle import Vehicle
from slungload.io.dialect import mavlink
from slungload.io.ports import free_udp_port
from slungload.io.processes import stop
from slungload.io.schema import WatchdogSettings
from tests.procs import companion, sitl
from tests.test_real_link import CONFIGS
from tests.test_watchdog import P

W_A, DELAY, DT = 6.5, 0.08, 0.004  # the modelled attitude loop [1/s], its delay [s], the control period [s]


def judged(flies: bool, channels: int = 1, seconds: float = 4.0, start_ignoring: float = 1.0, heartbeats: bool = True,
           **settings):
    """A watchdog fed a vehicle whose tilts follow the commanded ones through the modelled loop (or, with `flies`
    False, stay where they are from `start_ignoring` on), under a commanded tilt that moves as the cascade's does;
    returns (the watchdog, the time it was told to end the flight or None)."""
    wd = Watchdog(WatchdogSettings(**settings), P, True)
    wd.expect_attitude(W_A, DELAY)
    wd.engage("OFFBOARD")
    tilt = [0.0] * channels
    queue = []  # (when it acts, setpoints, feedforwards): the vehicle's own delay, a little off the model's
    cmd = None
    for k in range(int(seconds / DT)):
        t = k * DT
        sp = [0.1 * math.sin(2 * math.pi * t / (3.0 + i)) for i in range(channels)]
        ff = [0.1 * 2 * math.pi / (3.0 + i) * math.cos(2 * math.pi * t / (3.0 + i)) for i in range(channels)]
        while queue and queue[0][0] <= t:
            cmd = queue.pop(0)[1:]
        if cmd is not None and (flies or t < start_ignoring):
            tilt = [th + DT * (W_A * (s - th) + f) for th, s, f in zip(tilt, *cmd)]
        wd.on_attitude_command(t, t, tuple(tilt), tuple(sp), tuple(ff))
        queue.append((t + DELAY * 1.2, sp, ff))
        if heartbeats and k % 250 == 0:
            wd.on_heartbeat("OFFBOARD", True, mavlink.MAV_STATE_ACTIVE)
            if wd.tripped:
                return wd, t
    return wd, None


@pytest.mark.parametrize("channels", [1, 2], ids=["planar", "3d"])
def test_an_autopilot_that_flies_the_tilts_is_not_judged(channels):
    wd, t = judged(True, channels)
    assert t is None and not wd.tripped
    assert wd.as_dict()["attitude_error_max_rad"] < 0.01  # the model's own error: a fifth of the bound


@pytest.mark.parametrize("channels", [1, 2], ids=["planar", "3d"])
def test_an_autopilot_that_holds_the_tilt_is_setpoints_ignored(channels):
    wd, t = judged(False, channels)
    assert isinstance(wd.verdict, SetpointsIgnored) and "attitude_error_max_rad = 0.05" in str(wd.verdict)
    assert 1.0 < t <= 3.0  # the error's rms over attitude_window_s beyond the bound, then the next heartbeat


def test_the_tilt_error_is_judged_over_its_window():
    # The autopilot that stops flying the tilts, judged over a window longer than the flight: no verdict yet.
    wd, t = judged(False, 1, attitude_window_s=10.0)
    assert t is None and wd.as_dict()["attitude_error_max_rad"] > 0.05
    # A short error (a gust, a glitch of the estimator: 0.15 rad for 40 ms) is no autopilot ignoring the setpoints.
    wd = Watchdog(WatchdogSettings(), P, True)
    wd.expect_attitude(W_A, 0.0)
    wd.engage("OFFBOARD")
    for k in range(500):
        wd.on_attitude_command(k * DT, k * DT, (0.15 if 200 <= k < 210 else 0.0,), (0.0,), (0.0,))
    wd.on_heartbeat("OFFBOARD", True, mavlink.MAV_STATE_ACTIVE)
    assert not wd.tripped and 0.03 < wd.as_dict()["attitude_error_rms_max_rad"] < 0.05


def test_evidence_found_after_the_last_heartbeat_is_pronounced_when_the_flight_disengages():
    # The autopilot stops flying the tilts late in the flight: the flight is over before another heartbeat.
    wd, t = judged(False, 1, seconds=1.9, start_ignoring=1.0)
    assert t is None and not wd.tripped
    wd.disengage()  # Flight.leave, before its own mode change
    assert isinstance(wd.verdict, SetpointsIgnored) and "attitude_error_max_rad" in str(wd.verdict)
    wd, _ = judged(True, 1, seconds=1.9)
    wd.disengage()
    assert not wd.tripped
    # A lockstep flight so fast that no heartbeat came after the mode was accepted: the evidence still counts
    # (the mode is the one accepted), where it was dropped and the flight ended with exit 0.
    wd, _ = judged(False, 1, seconds=1.9, heartbeats=False)
    wd.disengage()
    assert isinstance(wd.verdict, SetpointsIgnored) and "in OFFBOARD" in str(wd.verdict)
    # But a heartbeat in another mode is someone else's: that is a takeover, no evidence against the autopilot.
    wd, _ = judged(False, 1, seconds=1.9, heartbeats=False)
    wd.on_heartbeat("POSCTL", True, mavlink.MAV_STATE_ACTIVE)
    wd.disengage()
    assert not isinstance(wd.verdict, SetpointsIgnored)


# --- the SITL's autopilot that accepts attitude targets without applying them --------------------------------------

@pytest.mark.parametrize("as_", ["hold", "last"])
def test_the_sitl_accepts_unapplied_attitude_targets(as_):
    cfg = load_sitl("paper", {"sitl.start": "airborne", "sitl.faults.ignore_attitude_target_from_s": 0.2,
                              "sitl.faults.ignore_attitude_target_as": as_})
    v = Vehicle(cfg.world, cfg.settings, 250.0)
    level = (1.0, 0.0, 0.0, 0.0)
    assert v.offer_attitude(0, level, (0.0, 0.0, 0.0), v.hover_throttle)[0] == "ignored"  # LOITER: as ever
    assert v.set_mode(v.pers.by_name("OFFBOARD"))[0]
    for _ in range(100):  # 0.4 s: applied for 0.2 s, then accepted but not applied
        assert v.offer_attitude(0, level, (0.0, 0.0, 0.0), v.hover_throttle)[0] == "applied"
        v.tick()
    cmd = v.cmd
    pitched = (math.cos(0.15), 0.0, math.sin(0.15), 0.0)  # nose up 0.3 rad
    for _ in range(250):
        assert v.offer_attitude(0, pitched, (0.0, 0.0, 0.0), v.hover_throttle)[0] == "applied"
        v.tick()
    assert v.mode.name == "OFFBOARD" and v.counters["setpoints_accepted"] == 350
    assert v.counters["setpoints_unapplied"] == 300 and v.cmd is cmd  # the last applied setpoint is in force
    assert abs(v.state[4]) < 0.05 and not v.crashed  # the vehicle did not pitch to 0.3 rad
    assert v.unapplied_hold == (as_ == "hold")


# --- end to end: exit 9 where the flight was flown to exit 0 --------------------------------------------------------

FAULT = ("sitl.faults.ignore_attitude_target_from_s=0.3", "mission.preroll_s=1.05")


def test_e2e_cascade_flights_against_an_autopilot_that_ignores_them_are_setpoints_ignored(tmp_path):
    # The planar cascade (configs/px4.toml, rates setpoints) and the 3D one (demo3d.toml, with its swing estimated
    # from the IMU), each against a SITL that accepts and does not apply SET_ATTITUDE_TARGET from 0.3 s on: flown at
    # once, in lockstep (each on its own clock), to save the wall time of two start-ups.
    args = [a for kv in FAULT for a in ("--set", kv)]
    configs = {"planar": CONFIGS / "px4.toml", "3d": CONFIGS / "demo3d.toml"}
    ports = {name: free_udp_port() for name in configs}
    with sitl(configs["planar"], f"udpin:127.0.0.1:{ports['planar']}", extra=args), \
            sitl(configs["3d"], f"udpin:127.0.0.1:{ports['3d']}", extra=args):
        procs = {}
        try:
            for name, cfg in configs.items():
                procs[name] = companion("run", "--connect", f"udpout:127.0.0.1:{ports[name]}", "--config", str(cfg),
                                        "--lockstep", "--log", str(tmp_path / name), "--duration", "8", *args,
                                        background=True)
            errs = {name: p.communicate(timeout=120)[1] for name, p in procs.items()}
        finally:
            for p in procs.values():
                stop(p)
    for name, p in procs.items():
        s = json.loads((tmp_path / name / "summary.json").read_text())
        assert p.returncode == Outcome.SETPOINTS_IGNORED.exit_code, (name, errs[name][-2000:])
        assert s["outcome"]["name"] == "SETPOINTS_IGNORED" and "attitude_error_max_rad" in s["outcome"]["reason"], \
            (name, s["outcome"])
        # Found within a window (0.5 s) of the fault (0.3 s), and pronounced at the next heartbeat in the engaged
        # mode, which comes on the SITL's wall clock (1 Hz): how much flight time that takes depends on the lockstep's
        # speed (4.2 to 7.4 s were seen), so the flight's end is bounded only by the 8 s asked for.
        found = s["watchdog"]["attitude_ignored_at_s"] - s["t0_autopilot_s"]
        assert 0.3 < found < 1.5, (name, found)
        assert s["flight_s"] < 8.0 and "switched to" in s["left_vehicle"], (name, s)
