"""Publication-grade figures: the formats and resolution asked for, math labels, errors in mm without offset
text, the disturbance onset marked only when it is inside the run, legends for envelopes, the paper's figure
numbers in captions (not titles), an animation whose vehicle, cable, payload and reference are distinct and
named in a legend, and a docs/results.md that holds no wall time.

One offline flight of the paper scenario (60 s: the disturbances start at 50 s, the paper controller's thrust
chatters) is rendered through `companion simulate`; its figures are caught as `render` saves them.
"""

import re

import numpy as np
import pytest
from PIL import Image

from companion.cli import main
from companion.ground import plotting, report
from companion.ground.plotting import CAPTION_GID, ONSET_GID, disturbance_onset
from companion.paths import DOCS

PLANAR = ("fig02_flat_output", "fig03_x", "fig04_e_F", "fig05_z", "fig06_e_z", "fig07_theta", "fig08_alpha",
          "fig09_tau", "fig10_u1", "fig11_disturbances")
ONSET = 50.0  # [s] configs/paper.toml's disturbances start


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["simulate", "--config", "paper", "--duration", "60", "--out", str(out),
                 "--format", "png,svg,pdf", "--dpi", "60"]) == 0
    return out


def caught(monkeypatch, module=report):
    """Figures by file name, as `module`'s renderer saves them (laid out, ticks made plain), instead of files."""
    figs = {}
    monkeypatch.setattr(module, "save_figure", lambda fig, path, formats, dpi: figs.setdefault(path.name, fig) and [])
    return figs


@pytest.fixture
def planar(run_dir, monkeypatch):
    figs = caught(monkeypatch)
    report.render(run_dir, animation=False)
    return figs


def onset_marks(ax):
    return [a for a in ax.get_children() if a.get_gid() == ONSET_GID]


def test_each_format_is_written_and_the_png_has_the_pixels_of_its_dpi(run_dir):
    names = sorted(p.name for p in (run_dir / "figures").iterdir())
    assert names == sorted(f"{n}.{ext}" for n in PLANAR for ext in ("png", "svg", "pdf"))
    for n in PLANAR:
        assert (run_dir / "figures" / f"{n}.pdf").read_bytes()[:5] == b"%PDF-"
        assert b"<svg" in (run_dir / "figures" / f"{n}.svg").read_bytes()[:1000]
    with Image.open(run_dir / "figures" / "fig03_x.png") as im:
        assert im.format == "PNG" and im.size == (7 * 60, round(3.5 * 60))
    with Image.open(run_dir / "figures" / "fig11_disturbances.png") as im:
        assert im.size == (7 * 60, round(6.3 * 60))


def test_the_default_is_todays_png_names_at_the_default_dpi(run_dir, tmp_path):
    (tmp_path / "log.csv").write_bytes((run_dir / "log.csv").read_bytes())
    assert main(["report", str(tmp_path), "--no-animation"]) == 0
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(f"{n}.png" for n in PLANAR)
    with Image.open(tmp_path / "figures" / "fig04_e_F.png") as im:
        assert im.size == (7 * plotting.DEFAULT_DPI, round(3.5 * plotting.DEFAULT_DPI))


def test_a_format_that_is_not_one_is_refused_on_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["report", str(tmp_path), "--format", "png,gif"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--format" in err and "gif" in err and "Traceback" not in err


def test_the_labels_are_mathtext_and_the_errors_are_in_mm(planar):
    label = {name: fig.axes[0].get_ylabel() for name, fig in planar.items()}
    assert label["fig02_flat_output.png"] == r"$\mathcal{F}$ [m]"
    assert label["fig04_e_F.png"] == r"$e_\mathcal{F}$ [mm]"
    assert label["fig06_e_z.png"] == "$e_z$ [mm]"
    assert label["fig07_theta.png"] == r"$\theta$ [rad]"
    assert label["fig08_alpha.png"] == r"$\alpha$ [rad]"
    assert label["fig10_u1.png"] == "$u_1$ [N]"
    assert all(ax.get_xlabel() == "$t$ [s]" for fig in planar.values() for ax in fig.axes[-1:])
    assert planar["fig02_flat_output.png"].axes[0].get_legend_handles_labels()[1] == [r"$\mathcal{F}$",
                                                                                      r"$\mathcal{F}_d$"]
    # The log's metres shown in mm: the tick at 0.002 m reads 2.
    assert planar["fig04_e_F.png"].axes[0].yaxis.get_major_formatter()(0.002, 0) == "2"


def test_no_axis_has_offset_text(planar):
    for name, fig in planar.items():
        fig.canvas.draw()
        for ax in fig.axes + [c for ax in fig.axes for c in ax.child_axes]:
            for axis in (ax.xaxis, ax.yaxis):
                assert axis.get_offset_text().get_text() == "", (name, axis)


def test_the_disturbance_onset_is_marked_when_it_is_inside_the_run(planar):
    for name, fig in planar.items():
        marks = [m for ax in fig.axes for m in onset_marks(ax)]
        lines = [m for m in marks if not hasattr(m, "get_text")]
        assert len(lines) == len(fig.axes), name  # a line on every axes ...
        assert all(np.allclose(m.get_xy()[:, 0], ONSET) for m in lines), name
        labels = [m.get_text() for m in marks if hasattr(m, "get_text")]
        assert labels == [" disturbance onset, t = 50 s"], name  # ... labelled once


@pytest.mark.parametrize("span", [(0.0, 40.0), (50.0, 60.0)], ids=["before the disturbances", "disturbed from t0"])
def test_no_onset_marker_when_the_disturbance_does_not_start_inside_the_run(run_dir, span):
    log = report.read_log(run_dir / "log.csv")
    keep = (log["t"] >= span[0]) & (log["t"] < span[1])
    log = {k: v[keep] for k, v in log.items()}
    figs, plt = {}, report.pyplot()
    report.figures(plt, run_dir, log, {}, "cut", lambda fig, fname: figs.setdefault(fname, fig))
    for fig in figs.values():
        plt.close(fig)
    assert sorted(figs) == sorted(f"{n}.png" for n in PLANAR)
    assert not [m for fig in figs.values() for ax in fig.axes for m in onset_marks(ax)]


def test_disturbance_onset_is_the_first_non_zero_sample_after_the_first():
    t = np.arange(10.0)
    assert disturbance_onset(t, [np.where(t >= 4, 0.3, 0.0), np.where(t >= 6, -1.0, 0.0)]) == 4.0
    assert disturbance_onset(t, [np.zeros(10)]) is None
    assert disturbance_onset(t, [np.ones(10)]) is None
    assert disturbance_onset(t, [np.where(t >= 4, 0.3, np.nan)]) == 4.0


def test_the_chattering_thrust_is_a_band_with_a_legend_entry_and_a_smooth_series_none(planar):
    ax = planar["fig10_u1.png"].axes[0]
    handles, labels = ax.get_legend_handles_labels()
    assert labels == ["mean per 15 ms", "min/max per 15 ms"]
    (band,) = [c for c in ax.collections if c.get_label() == labels[1]]
    ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert ys.min() == pytest.approx(0.0) and ys.max() == pytest.approx(20.0)  # the actuator limits
    assert ax.get_legend() is not None
    assert [t.get_text() for t in ax.get_legend().get_texts()] == labels
    x = planar["fig03_x.png"].axes[0]  # smooth: the band would be thinner than the line, so none
    assert not x.collections and x.get_legend() is None


def test_captions_carry_the_paper_figure_numbers_and_there_are_no_titles(planar):
    for name, fig in planar.items():
        (cap,) = [t for t in fig.texts if t.get_gid() == CAPTION_GID]
        number = int(re.match(r"fig(\d+)_", name).group(1))
        assert cap.get_text().startswith(f"Fig. {number}: "), name
        assert cap.get_text().endswith("(paper)"), name
        assert all(ax.get_title() == "" for ax in fig.axes), name
        assert fig.get_suptitle() == "", name


def test_the_animation_shows_vehicle_cable_payload_and_reference_distinct_with_a_legend(run_dir):
    ink = {k: report.GIF_INK[k] for k in ("body", "cable", "payload", "reference")}
    assert len(set(ink.values())) == 4 and report.GIF_INK["trace"] not in ink.values()
    assert [report.GIF_LEGEND[k] for k in ink] == ["vehicle", "cable", "payload", "reference (now)"]
    with Image.open(run_dir / "animation.gif") as gif:
        assert gif.size == (800, 600)
        frames = []
        for k in (0, gif.n_frames - 1):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")).astype(int))
    height = frames[0].shape[0]

    def pixels(frame, rgb, legend):
        rows, cols = np.nonzero((frame == rgb).all(axis=2))
        keep = rows >= 0.85 * height if legend else rows < 0.85 * height
        return set(zip(rows[keep], cols[keep]))

    for key, rgb in ink.items():
        assert pixels(frames[0], rgb, legend=True), key  # its sample in the legend, in its own colour
        assert pixels(frames[0], rgb, legend=False) and pixels(frames[-1], rgb, legend=False), key
    # The payload's trail has grown over the reference path by the last frame, which is drawn on top: the
    # reference pixels of the first frame are still there, but for the current reference's cross, which moved.
    first, last = (pixels(f, ink["reference"], legend=False) for f in frames)
    assert len(pixels(frames[-1], report.GIF_INK["trace"], legend=False)) > 1000
    assert len(first & last) >= 0.9 * len(first)


def test_the_results_figure_has_captioned_numbers_the_onset_and_envelope_legends(monkeypatch, tmp_path):
    from companion.config import load
    from companion.studies import results, simulate

    figs = {}
    real = plotting.save_figure
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path, formats, dpi: figs.setdefault(path.name, fig)
                        and real(fig, path, formats, dpi))
    runs = {c: simulate.run(load("paper", c), duration=60) for c in results.CONTROLLERS}
    written = results._fig(runs, "paper", tmp_path / "paper", ("png", "svg"), 50)
    assert [p.name for p in written] == ["paper.png", "paper.svg"]
    with Image.open(written[0]) as im:
        assert im.size == (8 * 50, round(10.5 * 50))
    fig = figs["paper"]
    (cap,) = [t.get_text() for t in fig.texts if t.get_gid() == CAPTION_GID]
    assert all(f"(Fig. {n})" in cap for n in (4, 6, 8, 9, 10))
    assert [ax.get_ylabel() for ax in fig.axes] == [r"$e_\mathcal{F}$ [mm]", "$e_z$ [mm]", r"$\alpha$ [rad]",
                                                    "$u_1$ [N]", r"$\tau$ [N m]"]
    assert all(len([m for m in onset_marks(ax) if not hasattr(m, "get_text")]) == 1 for ax in fig.axes)
    u1 = fig.axes[3].get_legend()
    assert "paper, min/max per 15 ms" in [t.get_text() for t in u1.get_texts()]
    assert "improved" in [t.get_text() for t in u1.get_texts()]  # smooth: no band announced


def test_docs_results_md_holds_no_wall_time_and_captions_each_figure():
    text = (DOCS / "results.md").read_text()
    assert not re.search(r"wall|real[ -]time|\d+(\.\d+)?x real|elapsed|took \d", text, re.IGNORECASE)
    figures = re.findall(r"!\[[^]]*\]\((results/[^)]+)\)\n\n\*([^\n]+)\*", text)
    assert figures and len(figures) == text.count("![")
    for path, cap in figures:
        assert (DOCS / path).exists(), path
        assert "(Fig. 4)" in cap and "(Fig. 10)" in cap, path


def test_the_same_figure_is_the_same_bytes_in_every_format(tmp_path):
    plt = report.pyplot()
    files = []
    for run in ("a", "b"):
        fig, ax = plt.subplots(figsize=(3, 2))
        plotting.plot_series(ax, np.arange(10.0), np.arange(10.0) ** 2, label="$x^2$")
        plotting.caption(fig, "Fig. 1: a parabola")
        plotting.finish(fig)
        (tmp_path / run).mkdir()
        files.append(plotting.save_figure(fig, tmp_path / run / "f.png", ("png", "svg", "pdf"), 40))
        plt.close(fig)
    assert [p.name for p in files[0]] == ["f.png", "f.svg", "f.pdf"]
    for a, b in zip(*files):
        assert a.read_bytes() == b.read_bytes(), a.name
