"""`companion report` of a 3D flight: top and side views, both channels, yaw, the swing estimate, and the
two-view animation; a planar run still gets today's figures.

No 3D flight is flown here: `write_run3d` makes the run directory a 3D flight leaves (log.csv in
FLIGHT3D_COLUMNS, summary.json, sitl/truth.csv) from analytic motions (demo3d's reference, a payload swinging
in both axes under it, the vehicle where the cable puts it).
"""

import json
import math

import numpy as np
import pytest
from PIL import Image

from companion.flightlog import FLIGHT3D_COLUMNS, FLIGHT_COLUMNS
from companion.ground.report import pyplot, read_log, render, truth_series
from companion.ground.report3d import FIGURES_3D, INK3D, cable_length, cable_vectors, figures3d
from companion.runlog import write_log

L = 0.3
PLANAR_FIGURES = ["fig02_flat_output.png", "fig03_x.png", "fig04_e_F.png", "fig05_z.png", "fig06_e_z.png",
                  "fig07_theta.png", "fig08_alpha.png", "fig09_tau.png", "fig10_u1.png", "fig11_disturbances.png"]
SIGMA_FROM = 2.0  # [s] the synthetic estimator's sigma is unknown (NaN) before this


def motion(t: np.ndarray) -> dict:
    """A plausible 3D flight of demo3d's reference: the payload near it, swinging in both axes, the vehicle above."""
    w = 2 * math.pi
    c = {"t": t, "F_n_d": np.sin(w * t / 20), "F_e_d": 0.5 * np.sin(w * t / 14), "z_d": 2 + 0.5 * np.sin(w * t / 20)}
    c["e_F"], c["e_Fe"], c["e_z"] = 0.002 * np.sin(w * t / 5), 0.001 * np.cos(w * t / 7), 1e-4 * np.sin(w * t / 3)
    c["F"], c["F_e"], c["F_d"] = c["F_n_d"] + c["e_F"], c["F_e_d"] + c["e_Fe"], c["F_n_d"]
    c["alpha"], c["alpha_pe"] = 0.05 * np.sin(w * t / 3), -0.03 * np.sin(w * t / 4)
    cable = np.column_stack([-np.tan(c["alpha"]), -np.tan(c["alpha_pe"]), np.ones_like(t)])
    cable /= np.linalg.norm(cable, axis=1, keepdims=True)
    c["x"], c["p_e"], c["z"] = c["F"] - L * cable[:, 0], c["F_e"] - L * cable[:, 1], c["z_d"] + c["e_z"]
    c["xd"], c["v_e"], c["zd"] = np.gradient(c["x"], t), np.gradient(c["p_e"], t), np.gradient(c["z"], t)
    c["theta"], c["theta_e"] = 0.05 * np.cos(w * t / 3), 0.03 * np.cos(w * t / 4)
    c["theta_sp"], c["theta_e_sp"] = c["theta"] + 0.002, c["theta_e"] - 0.002
    c["yaw"], c["yaw_d"] = 0.01 * np.sin(w * t / 10), 0 * t
    c["u1"] = 6.86 + 0.1 * np.sin(w * t / 20)
    c["p_cmd"], c["q_cmd"], c["r_cmd"] = 0.02 * np.sin(w * t / 4), 0.03 * np.sin(w * t / 3), 0 * t
    c["alpha_n_est"] = np.arcsin(cable[:, 0]) + 0.001 * np.sin(w * t / 2)
    c["alpha_e_est"] = np.arcsin(cable[:, 1]) - 0.001 * np.sin(w * t / 2)
    c["alpha_sigma"] = np.where(t >= SIGMA_FROM, 0.002, np.nan)
    c["alpha_e_sigma"] = np.full(t.size, np.nan)  # the East angle's uncertainty unknown: no band drawn
    c["tau"] = np.full(t.size, np.nan)  # attitude-level: the torque is the autopilot's
    c["_cable"] = cable
    return c


def write_run3d(run_dir, duration: float = 20.0, dt: float = 0.02, truth: bool = True, t0: float = 1.5) -> dict:
    """A 3D flight's run directory (log.csv in FLIGHT3D_COLUMNS, summary.json, sitl/truth.csv); its columns."""
    run_dir.mkdir(parents=True, exist_ok=True)
    c = motion(np.arange(0.0, duration, dt))
    rows = np.full((c["t"].size, len(FLIGHT3D_COLUMNS)), np.nan)
    for i, name in enumerate(FLIGHT3D_COLUMNS):
        if name in c:
            rows[:, i] = c[name]
    write_log(run_dir / "log.csv", rows, FLIGHT3D_COLUMNS)
    (run_dir / "summary.json").write_text(json.dumps({
        "name": "demo3d (synthetic)", "t0_autopilot_s": t0,
        "plant": {"M": 0.5, "m_c": 0.2, "l": L, "g": 9.8, "I_theta": 0.1}}))
    if truth:
        (run_dir / "sitl").mkdir()
        cable = c["_cable"]
        wind = np.where(c["t"] >= 10.0, 0.2, 0.0)  # on the body from t = 10 s, both horizontal axes
        zero = 0 * c["t"]
        write_log(run_dir / "sitl" / "truth.csv",
                  np.column_stack([c["t"], c["x"], c["p_e"], -c["z"], cable, wind, -wind, zero, zero, zero, zero,
                                   c["t"] + t0]),
                  ("t", "p_n", "p_e", "p_d", "c_n", "c_e", "c_d", "fext_n", "fext_e", "fext_d", "fL_n", "fL_e", "fL_d",
                   "t_boot"))
    return c


def write_run_planar(run_dir, duration: float = 10.0, dt: float = 0.02) -> None:
    """A planar flight's run directory (the North channel alone, FLIGHT_COLUMNS)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    c = motion(np.arange(0.0, duration, dt))
    c["tau"] = 0 * c["t"]
    rows = np.column_stack([c.get(name, np.full(c["t"].size, np.nan)) for name in FLIGHT_COLUMNS])
    write_log(run_dir / "log.csv", rows, FLIGHT_COLUMNS)
    (run_dir / "summary.json").write_text(json.dumps({"name": "planar", "plant": {"l": L}}))


def test_a_3d_run_gets_the_3d_figures_and_the_animation(tmp_path):
    write_run3d(tmp_path)
    written = render(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in written] == \
        [f"figures/{f}" for f in FIGURES_3D] + ["animation.gif"]
    assert all(p.stat().st_size > 1000 for p in written)
    assert not list((tmp_path / "figures").glob("fig0*"))  # not the planar set


def test_a_planar_run_still_gets_todays_figures(tmp_path):
    write_run_planar(tmp_path)
    written = render(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in written] == \
        [f"figures/{f}" for f in PLANAR_FIGURES] + ["animation.gif"]


@pytest.fixture
def figures(tmp_path):
    """The 3D figures of a synthetic run, open, by file name (and the run's columns)."""
    c = write_run3d(tmp_path)
    plt = pyplot()
    figs = {}
    log, summary = read_log(tmp_path / "log.csv"), json.loads((tmp_path / "summary.json").read_text())
    figures3d(plt, log, summary, "x", lambda fig, fname: figs.setdefault(fname, fig),
              lambda columns: truth_series(tmp_path, log, summary, columns))
    yield figs, c
    for fig in figs.values():
        plt.close(fig)


def _line(ax, label):
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == label]
    return line.get_xdata(), line.get_ydata()


def test_the_top_and_side_views_place_vehicle_payload_and_reference(figures):
    figs, c = figures
    assert sorted(figs) == sorted(FIGURES_3D)
    top = figs["fig3d_01_top.png"].axes[0]
    # The payload at the vehicle plus l c (the cable of the log's two paper angles) is the flat output.
    east, north = _line(top, "payload")
    np.testing.assert_allclose(north, c["F"], atol=1e-8)
    np.testing.assert_allclose(east, c["F_e"], atol=1e-8)
    east, north = _line(top, "vehicle")
    np.testing.assert_allclose(north, c["x"], atol=1e-8)
    east, north = _line(top, "reference (F_e_d, F_n_d)")
    np.testing.assert_allclose(east, c["F_e_d"], atol=1e-8)
    side = figs["fig3d_03_side_east.png"].axes[0]
    east, up = _line(side, "payload")
    np.testing.assert_allclose(up, c["z"] - L * c["_cable"][:, 2], atol=1e-8)
    np.testing.assert_allclose(east, c["F_e"], atol=1e-8)
    _, up = _line(side, "reference (F_d, z_d - l)")
    np.testing.assert_allclose(up, c["z_d"] - L, atol=1e-8)
    errors = figs["fig3d_04_errors.png"].axes
    _, e = _line(errors[2], "|e| horizontal")
    np.testing.assert_allclose(e, np.hypot(c["e_F"], c["e_Fe"]), atol=1e-8)


def test_the_cable_angles_show_their_band_where_the_sigma_is_known_and_the_truth(figures):
    figs, c = figures
    north, east = figs["fig3d_09_cable.png"].axes
    labels = lambda ax: ax.get_legend_handles_labels()[1]  # noqa: E731
    assert labels(north) == ["alpha_n_est", "1 sigma", "truth"]
    assert labels(east) == ["alpha_e_est", "truth"]  # alpha_e_sigma all NaN: no band
    (band,) = north.collections
    # The band spans the estimate +- sigma from SIGMA_FROM on, nothing before.
    verts = np.concatenate([p.vertices for p in band.get_paths()])
    assert verts[:, 0].min() >= SIGMA_FROM - 1e-9
    assert np.ptp(verts[:, 1]) == pytest.approx(np.ptp(c["alpha_n_est"][c["t"] >= SIGMA_FROM]) + 0.004, rel=1e-6)
    t, truth = _line(north, "truth")
    np.testing.assert_allclose(truth, np.arcsin(c["_cable"][:, 0]), atol=1e-9)
    yaw = figs["fig3d_06_yaw.png"].axes[0]
    assert [ln.get_label() for ln in yaw.get_lines()] == ["yaw", "yaw_d"]
    tilts = figs["fig3d_07_tilts.png"].axes
    assert [ln.get_label() for ln in tilts[1].get_lines()] == ["theta_e (toward East)", "theta_e_sp"]


def test_the_forces_come_from_the_truth_on_the_logs_clock(figures):
    figs, c = figures
    vehicle, payload = figs["fig3d_10_disturbances.png"].axes
    t, f_e = _line(vehicle, "fext_e")
    np.testing.assert_allclose(t, c["t"], atol=1e-9)
    np.testing.assert_array_equal(f_e, np.where(c["t"] >= 10.0, -0.2, 0.0))
    assert [ln.get_label() for ln in payload.get_lines()] == ["fL_n", "fL_e", "fL_d"]


def test_no_truth_beside_the_log_no_truth_line_and_no_disturbance_data(tmp_path):
    write_run3d(tmp_path, truth=False)
    figs = {}
    log, summary = read_log(tmp_path / "log.csv"), {"plant": {"l": L}, "t0_autopilot_s": 1.5}
    figures3d(pyplot(), log, summary, "x", lambda fig, fname: figs.setdefault(fname, fig),
              lambda columns: truth_series(tmp_path, log, summary, columns))
    assert "truth" not in figs["fig3d_09_cable.png"].axes[0].get_legend_handles_labels()[1]
    forces = figs["fig3d_10_disturbances.png"].axes
    assert [x.get_text() for ax in forces for x in ax.texts] == ["no disturbance data"] * 2
    assert not any(ax.lines for ax in forces)


def _ink_pixels(frame: Image.Image) -> dict:
    """Per moving part, the (row, col) positions drawn in its colour."""
    rgb = np.asarray(frame.convert("RGB")).astype(int)
    return {key: {tuple(p) for p in np.argwhere((rgb == color).all(axis=2))} for key, color in INK3D.items()
            if key in ("vehicle", "cable", "payload", "reference")}


def test_the_animation_shows_vehicle_cable_payload_and_reference_in_both_views_and_they_move(tmp_path):
    write_run3d(tmp_path)
    render(tmp_path)
    gif = Image.open(tmp_path / "animation.gif")
    assert gif.n_frames >= 100
    colors = [INK3D[k] for k in ("vehicle", "cable", "payload", "reference")]
    assert len(set(colors)) == 4
    width, height = gif.size
    views = lambda pixels: {k: {p for p in v if p[0] < 0.85 * height} for k, v in pixels.items()}  # noqa: E731
    gif.seek(0)
    legend = {k: v - views(_ink_pixels(gif))[k] for k, v in _ink_pixels(gif).items()}
    first = views(_ink_pixels(gif))
    gif.seek(gif.n_frames // 3)
    later = views(_ink_pixels(gif))
    for key in first:
        assert legend[key], key  # its sample in the legend, in its own colour
        assert first[key] and later[key], key
        cols = [c for _, c in later[key]]
        assert max(cols) > width / 2, key  # in the side view (right)
        if key != "cable":  # seen from above, the cable hangs under the vehicle (a few mm at these angles)
            assert min(cols) < width / 2, key  # and in the top view (left)
        assert first[key] != later[key], key  # drawn per frame: it moved


def test_companion_report_renders_a_3d_run_from_the_command_line(tmp_path, capsys):
    from companion.cli import main

    write_run3d(tmp_path, duration=5.0)
    assert main(["report", str(tmp_path), "--no-animation"]) == 0
    assert f"wrote {len(FIGURES_3D)} files" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(FIGURES_3D)


def test_the_cable_vector_of_the_paper_angles_is_the_spec_s(tmp_path):
    # alpha_pn = atan2(-c_n, c_d), alpha_pe = atan2(-c_e, c_d) (docs/model.md, SPEC): back to the angles.
    c = motion(np.linspace(0, 10, 50))
    v = cable_vectors({"alpha": c["alpha"], "alpha_pe": c["alpha_pe"]})
    np.testing.assert_allclose(np.arctan2(-v[:, 0], v[:, 2]), c["alpha"], atol=1e-12)
    np.testing.assert_allclose(np.arctan2(-v[:, 1], v[:, 2]), c["alpha_pe"], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)


def test_a_recording_of_a_3d_flight_converts_to_a_3d_log_that_renders_in_3d(tmp_path):
    from companion.ground.recording import convert, header_line
    from companion.telemetry import control3d_body, reference3d_body, state3d_body
    from slungload import frames
    from slungload.io.telemetry import encode

    c = motion(np.arange(0.0, 8.0, 0.02))
    lines = [header_line("slungload/*/*", ["tcp/127.0.0.1:7447"])]
    for k, t in enumerate(c["t"]):
        at = {name: float(v[k]) for name, v in c.items() if name != "_cable"}
        cable = c["_cable"][k]
        s3 = [at["x"], at["p_e"], -at["z"], at["xd"], at["v_e"], -at["zd"],
              *frames.quaternion_from_euler(0.0, 0.0, at["yaw"]), 0.0, 0.0, 0.0, *cable, 0.0, 0.0, 0.0]
        north = (at["x"], at["xd"], at["z"], at["zd"], at["theta"], 0.0, at["alpha"], 0.0)
        east = (at["p_e"], at["v_e"], at["z"], at["zd"], at["theta_e"], 0.0, at["alpha_pe"], 0.0)
        bodies = {
            "state": state3d_body(s3, north, east, at["yaw"], 0.0, {"alpha_n": at["alpha_n_est"],
                                                                    "alpha_n_sigma": at["alpha_sigma"]}),
            "reference": reference3d_body({"F_n": at["F_n_d"], "F_e": at["F_e_d"], "z": at["z_d"],
                                           "yaw": at["yaw_d"]}),
            "control": control3d_body({"thrust": at["u1"], "rates": (at["p_cmd"], at["q_cmd"], at["r_cmd"]),
                                       "theta_n_sp": at["theta_sp"], "theta_e_sp": at["theta_e_sp"]},
                                      {"e_Fn": at["e_F"], "e_Fe": at["e_Fe"], "e_z": at["e_z"]})}
        lines += [encode("uav1", topic, "companion", "r3", k, float(t), 1.7e9 + t, body).decode()
                  for topic, body in bodies.items()]
    rec = tmp_path / "flight3d.jsonl"
    rec.write_text("\n".join(lines) + "\n")
    (run_dir,) = convert(rec)
    log = read_log(run_dir / "log.csv")
    assert tuple(open(run_dir / "log.csv").readline().strip().split(","))[:len(FLIGHT3D_COLUMNS)] == \
        FLIGHT3D_COLUMNS
    for column in ("x", "p_e", "z", "alpha", "alpha_pe", "theta_e", "F", "F_e", "F_n_d", "F_e_d", "e_Fe", "yaw",
                   "theta_sp", "theta_e_sp", "q_cmd", "alpha_sigma"):
        np.testing.assert_allclose(log[column], c[column], atol=1e-8, err_msg=column)
    np.testing.assert_allclose(log["alpha_n_est"], np.arcsin(c["_cable"][:, 0]), atol=1e-9)  # the angle acted on
    assert np.isnan(log["latency_s"]).all() and np.isnan(log["alpha_e_sigma"]).all()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert "plant" not in summary and cable_length(log, summary) == pytest.approx(L, rel=1e-6)  # from F - x
    written = render(rec, animation=False)  # companion report FILE
    assert sorted(p.name for p in written) == sorted(FIGURES_3D)
