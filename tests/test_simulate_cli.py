"""`companion simulate` and `companion report` write the documented run directory."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.metrics import LOG_COLUMNS

ROOT = Path(__file__).resolve().parent.parent
FIGS = [f"fig{n:02d}" for n in range(2, 12)]


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600, **kw)


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    r = run("simulate", "--config", "configs/paper.toml", "--out", str(out), "--duration", "60")
    assert r.returncode == 0, r.stderr
    return out


def test_log_columns_and_rows(sim_dir):
    with open(sim_dir / "log.csv") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == LOG_COLUMNS
    log = np.loadtxt(sim_dir / "log.csv", delimiter=",", skiprows=1)
    assert log.shape == (60000, len(LOG_COLUMNS))
    np.testing.assert_allclose(np.diff(log[:, 0]), 1e-3, atol=1e-9)  # one row per controller step
    c = {n: i for i, n in enumerate(LOG_COLUMNS)}
    # Disturbances start at 50 s, in physical units: torque d_x / K6 and vertical force (M + m_c) d_z.
    assert np.all(log[log[:, 0] < 50.0, c["dist_tau"]] == 0.0)
    after = log[log[:, 0] >= 50.0]
    K6 = 9.8**2 * 0.7 / (0.5 * 0.3 * 0.1)
    assert np.abs(after[:, c["dist_tau"]]).max() <= 0.3 / K6 + 1e-12
    assert np.abs(after[:, c["dist_fz"]]).max() <= 0.7 + 1e-12
    assert np.unique(after[:, c["dist_fz"]]).size == 100  # a new value every 0.1 s
    np.testing.assert_allclose(log[:, c["e_F"]], log[:, c["F"]] - log[:, c["F_d"]], atol=1e-9)


def test_summary_has_the_metrics(sim_dir):
    s = json.loads((sim_dir / "summary.json").read_text())
    for key in ("e_F_rms_before_m", "e_F_max_before_m", "e_F_rms_after_m", "e_F_max_after_m", "e_z_rms_before_m",
                "e_z_rms_after_m", "alpha_max_abs_rad", "theta_max_abs_rad", "u1_min_N", "u1_max_N",
                "tau_max_abs_Nm", "u1_total_variation_N_per_s", "tau_total_variation_Nm_per_s", "wall_time_s",
                "real_time_factor"):
        assert s[key] is not None, key
    assert s["controller"] == "paper" and s["simulated_s"] == 60.0


def test_figures_and_animation(sim_dir):
    names = sorted(p.name for p in (sim_dir / "figures").glob("*.png"))
    assert [n[:5] for n in names] == FIGS
    gif = sim_dir / "animation.gif"
    assert gif.read_bytes()[:6] == b"GIF89a"
    from PIL import Image

    from companion.ground.report import GIF_INK

    with Image.open(gif) as im:
        assert im.n_frames > 50
        for k in (0, im.n_frames // 2, im.n_frames - 1):  # every frame shows the vehicle and its payload
            im.seek(k)
            colours = {rgb for _, rgb in im.convert("RGB").getcolors(maxcolors=4096)}
            assert GIF_INK["body"] in colours and GIF_INK["payload"] in colours and GIF_INK["cable"] in colours, k


def test_report_rerenders_a_run(sim_dir):
    for p in (sim_dir / "figures").glob("*.png"):
        p.unlink()
    r = run("report", str(sim_dir), "--no-animation")
    assert r.returncode == 0, r.stderr
    assert len(list((sim_dir / "figures").glob("*.png"))) == 10


def test_report_of_a_missing_run_is_a_clean_error(tmp_path):
    r = run("report", str(tmp_path))
    assert r.returncode == 1 and "no log" in r.stderr and "Traceback" not in r.stderr


def test_controller_override_and_no_plots(tmp_path):
    r = run("simulate", "--config", "configs/transport.toml", "--controller", "lqr", "--out", str(tmp_path),
            "--no-plots", "--duration", "2")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["controller"] == "lqr"
    assert not (tmp_path / "figures").exists()
