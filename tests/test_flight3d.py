"""The 3D world through MAVLink, in lockstep (issue 11): the companion flies configs/demo3d.toml against the SITL's
3D world, without a cable sensor, and is judged on the SITL's truth (companion/studies/truth3d.py)."""

import csv
import math
import shutil

import pytest

from companion.config import load as load_scenario
from companion.flightlog import FLIGHT3D_COLUMNS
from companion.studies.truth3d import TRUTH_COLUMNS, add_truth_to_log, truth_metrics3d
from tests.test_real_link import CONFIGS, fly

DEMO3D = CONFIGS / "demo3d.toml"


@pytest.fixture(scope="module")
def flown3d(tmp_path_factory):
    run = tmp_path_factory.mktemp("demo3d")
    r, summary = fly(DEMO3D, run, duration=8.0)  # before the wind (from 20 s)
    return run, r, summary


def test_the_3d_demo_tracks_both_axes_and_holds_the_yaw_on_the_truth(flown3d):
    run, r, summary = flown3d
    assert r.returncode == 0, r.stderr[-2000:]
    assert summary["outcome"]["name"] == "COMPLETED"
    m = truth_metrics3d(run, summary, load_scenario(str(DEMO3D)))
    # The reference moves 1 m North and 0.5 m East: a controller flying one axis only would be off by ~0.3 m.
    # Measured: 1.23 / 0.90 mm per axis, 1.52 mm together (demo3d.toml: the companion on the UART, the swing
    # observer and the body force fed forward).
    assert m["e_Fn_rms_m"] < 3e-3 and m["e_Fe_rms_m"] < 3e-3, m
    assert m["e_H_rms_m"] < 4e-3, m
    assert m["alpha_est_rms_rad"] < 5e-3, m  # the swing from the IMU, no cable sensor
    assert m["yaw_error_max_rad"] < 0.02, m


def test_the_3d_flight_log_has_both_channels(flown3d):
    run, _, summary = flown3d
    with open(run / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == FLIGHT3D_COLUMNS
    east = [float(row["p_e"]) for row in rows]
    assert max(east) - min(east) > 0.5  # F_e = 0.5 sin(2 pi t / 14) over 8 s: the vehicle moved East
    sigma = [float(row["alpha_sigma"]) for row in rows]
    assert all(0.0 < s < 0.05 for s in sigma[100:])  # the swing estimator's 1-sigma, finite once it runs
    assert summary["e_H_rms_m"] is not None and summary["yaw_error_max_abs_rad"] < 0.02
    # The watchdog's attitude response check judged the flight, far inside its bound (0.05 rad rms).
    assert summary["watchdog"]["verdict"] is None and summary["watchdog"]["attitude_error_rms_max_rad"] < 0.01


def test_the_demo_puts_the_truth_beside_the_estimate_in_the_log(flown3d, tmp_path):
    # What `companion demo` does after a 3D flight, on a copy of the flight (the other tests read its log as flown).
    run, _, summary = flown3d
    shutil.copytree(run, tmp_path / "run")
    scn = load_scenario(str(DEMO3D))
    assert add_truth_to_log(tmp_path / "run", summary, scn) and not add_truth_to_log(tmp_path / "run", summary, scn)
    with open(tmp_path / "run" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    with open(run / "log.csv") as fh:
        flown_rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == FLIGHT3D_COLUMNS + TRUTH_COLUMNS and len(rows) == len(flown_rows)
    assert all({k: r[k] for k in f} == f for r, f in zip(rows, flown_rows))  # the flown columns as they were
    # The truth columns are what the estimate is judged against: the same error as truth_metrics3d's.
    m = truth_metrics3d(run, summary, scn)
    kept = [r for r in rows if float(r["t"]) <= summary["flight_s"]]
    da = [float(r["alpha_n_est"]) - float(r["alpha_n_true"]) for r in kept]
    assert math.sqrt(sum(d * d for d in da) / len(da)) == pytest.approx(m["alpha_n_est_rms_rad"], rel=1e-6)
    # And the payload is where the reference wants it, to the millimetres of the flight's error.
    assert max(abs(float(r["F_n_true"]) - float(r["F_n_d"])) for r in kept[50:]) < 0.02


@pytest.mark.parametrize("tool", ["simulate", "study", "analyze"])
def test_the_offline_tools_refuse_a_3d_world_naming_the_key(tool):
    # They fly the planar model; given demo3d they used to fly its North channel and exit 0.
    from companion.config import load
    from companion.studies import analyze, batch, simulate
    from slungload.errors import ConfigError
    scn = load(str(DEMO3D), overrides={"simulation.inner_loop": "px4"})
    call = {"simulate": lambda: simulate.run(scn, duration=0.1), "study": lambda: batch.prepare([scn], 0.1),
            "analyze": lambda: analyze.analyze(scn)}[tool]
    with pytest.raises(ConfigError) as err:
        call()
    assert err.value.key == "world.model" and f"companion {tool} flies the planar model only" in str(err.value)
