"""Figures and animation of a run (offline or flown): the paper's Figs 2-12.

``render(run_dir)`` reads ``run_dir/log.csv`` (the columns of
`companion.metrics.LOG_COLUMNS`; flown runs add more, which are ignored) and
``summary.json`` when present, and writes ``figures/fig02_*.png`` ...
``fig11_*.png`` and ``animation.gif``; a 3D flight's log (it has ``p_e``) gets the 3D figures of
`companion.ground.report3d` instead.  A flown run's disturbances (Fig. 11)
come from the SITL's truth log beside it when there is one.  Given a telemetry recording instead
of a directory, it renders the run directories converted from it.

A run that did not finish (the companion killed: no summary.json) is rendered from what its logs hold: a
last row cut short is left out, and `render`'s notes say where log.csv and session.tlog end.
"""

from __future__ import annotations

import io
import json
import math
import sys
from pathlib import Path

import numpy as np

from slungload.errors import CompanionError, MissingExtraError
from slungload.flatness import flat_gains
from slungload.io.tlog import tlog_end
from slungload.params import PhysicalParams
from companion.ground.plotting import plot_series, with_ink
from companion.ground.report3d import is_3d, render3d
from companion.metrics import LOG_COLUMNS

GIF_FRAMES = 120
GIF_FPS = 12


def read_csv(path: Path) -> tuple[list[str], np.ndarray, bool]:
    """The header, the rows of a CSV of numbers, and whether its last row was cut short (no newline at its
    end: a log whose writer was killed); that row is left out.  FileNotFoundError, ValueError as numpy raises
    them."""
    with open(path) as fh:
        header = fh.readline().strip().split(",")
        text = fh.read()
    whole = text.rfind("\n") + 1
    rows = np.loadtxt(io.StringIO(text[:whole]), delimiter=",", ndmin=2) if whole else np.zeros((0, len(header)))
    return header, rows, whole < len(text)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """Columns of a log.csv by name."""
    return load_log(path)[0]


def load_log(path: Path) -> tuple[dict[str, np.ndarray], bool]:
    """Columns of a log.csv by name, and whether its last row was cut short (and left out)."""
    try:
        header, rows, cut = read_csv(path)
    except FileNotFoundError:
        raise CompanionError(f"no log at {path}") from None
    except ValueError as exc:
        raise CompanionError(f"{path} is not a controller log: {exc}") from None
    missing = [c for c in LOG_COLUMNS if c not in header]
    if missing:
        raise CompanionError(f"{path} lacks the columns {', '.join(missing)}")
    if rows.size == 0:
        raise CompanionError(f"{path} has no {'complete ' if cut else ''}rows")
    return {name: rows[:, i] for i, name in enumerate(header)}, cut


def log_ends(run_dir: Path, log: dict[str, np.ndarray], cut: bool, finished: bool) -> list[str]:
    """Where an unfinished run's logs end (nothing for a run that finished, with its summary.json)."""
    if finished and not cut:
        return []
    notes = [f"log ends at t = {log['t'][-1]:.2f} s, " +
             ("truncated: last row incomplete (left out)" if cut else "its last row complete")]
    if not finished:
        notes.append("no summary.json: the run did not finish (killed?)")
    tlog = run_dir / "session.tlog"
    if tlog.exists():
        end = tlog_end(tlog)
        if end.messages:
            span = f"{end.messages} messages over {end.last_s - end.first_s:.2f} s"
        else:
            span = "no complete message"
        notes.append(f"session.tlog: {span}, " + (f"truncated: last record incomplete ({end.cut_bytes} bytes "
                                                  f"left out)" if end.cut_bytes else "its last record complete"))
    return notes


DIST_COLUMNS = ("dist_fx", "dist_fz", "dist_tau")
TRUTH = Path("sitl") / "truth.csv"  # where `companion demo` puts the SITL's log (sitl --log DIR)


def disturbances(run_dir: Path, log: dict[str, np.ndarray], summary: dict) -> tuple | None:
    """(t, {column: values}) of the disturbances on the plant, or None when the run has none on record.

    An offline run logs them itself.  A flown run's log has none (the companion does not know them): they
    come from the SITL's truth in `run_dir/sitl/truth.csv` when present, on the log's time axis through the
    autopilot clock (truth ``t_boot`` = the summary's ``t0_autopilot_s`` + the log's ``t``), over the span
    the log covers.
    """
    if all(np.isfinite(log[c]).any() for c in DIST_COLUMNS):
        return log["t"], {c: log[c] for c in DIST_COLUMNS}
    return truth_series(run_dir, log, summary, DIST_COLUMNS)


def truth_series(run_dir: Path, log: dict[str, np.ndarray], summary: dict, columns) -> tuple | None:
    """(t, {column: values}) of the SITL truth's `columns` beside a flown run, on the log's time axis (truth
    ``t_boot`` = the summary's ``t0_autopilot_s`` + the log's ``t``), over the log's span; None without them."""
    t0 = summary.get("t0_autopilot_s")
    if t0 is None or not (run_dir / TRUTH).exists():
        return None
    try:
        header, rows, _ = read_csv(run_dir / TRUTH)  # a last row cut short (the SITL killed) is left out
    except ValueError:
        return None  # not a truth log: nothing to show from it
    col = {name: i for i, name in enumerate(header)}
    if rows.size == 0 or not {"t_boot", *columns} <= set(col):
        return None
    t = rows[:, col["t_boot"]] - t0
    span = (t >= log["t"][0] - 1e-9) & (t <= log["t"][-1] + 1e-9)
    if not span.any():
        return None
    return t[span], {c: rows[span, col[c]] for c in columns}


def disturbance_figure(plt, t: np.ndarray, dist: tuple | None, plant: dict, name: str):
    """Fig. 11: the disturbances (`disturbances`) over the log's time `t`, or "no disturbance data"."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), dpi=100, sharex=True)
    for ax, col, unit in zip(axes, DIST_COLUMNS, ("f_x [N]", "f_z [N]", "tau_d [N m]")):
        if dist is None:
            ax.text(0.5, 0.5, "no disturbance data", transform=ax.transAxes, ha="center", va="center")
            ax.set_yticks([])
            if t[-1] > t[0]:
                ax.set_xlim(t[0], t[-1])
        else:
            plot_series(ax, dist[0], dist[1][col])
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
    if plant and dist is not None:
        mt = plant["M"] + plant["m_c"]
        k6 = flat_gains(PhysicalParams(**plant).as_array())[1]
        axes[1].secondary_yaxis("right", functions=(lambda f: f / mt, lambda d: d * mt)).set_ylabel("d_z [m/s^2]")
        axes[2].secondary_yaxis("right", functions=(lambda q: q * k6, lambda d: d / k6)).set_ylabel("d_x [m/s^6]")
    axes[0].set_title(f"Fig. 11: external disturbances on the body ({name})", fontsize=10)
    axes[-1].set_xlabel("t [s]")
    return fig


def _figure(plt, title, ylabel):
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend; a clean error when the `plots` extra is missing."""
    try:
        import matplotlib
    except ImportError:
        raise MissingExtraError("figures (or pass --no-plots)", "matplotlib", "plots") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def render_recording(path: str | Path, animation: bool = True) -> list[Path]:
    """A telemetry recording (`companion monitor --record FILE`): convert it to run directories beside it
    (`companion.ground.recording`) and render each."""
    from companion.ground.recording import convert

    return [p for run_dir in convert(path) for p in render(run_dir, animation)]


def render(run_dir: str | Path, animation: bool = True, notes: list | None = None) -> list[Path]:
    """Write the figures (and the animation) of the run in `run_dir`; return the paths written.  Where an
    unfinished run's logs end (`log_ends`) is added to `notes`."""
    if Path(run_dir).is_file():
        return render_recording(run_dir, animation)
    plt = pyplot()

    run_dir = Path(run_dir)
    log, cut = load_log(run_dir / "log.csv")
    summary = {}
    finished = (run_dir / "summary.json").exists()
    if finished:
        try:
            summary = json.loads((run_dir / "summary.json").read_text())
        except json.JSONDecodeError:
            summary = {}
    if notes is not None:
        notes.extend(log_ends(run_dir, log, cut, finished))
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    t = log["t"]
    name = summary.get("name") or summary.get("controller") or run_dir.name
    written = []

    def save(fig, fname):
        fig.tight_layout()
        p = fig_dir / fname
        fig.savefig(p)
        plt.close(fig)
        written.append(p)

    if is_3d(log):
        return written + render3d(plt, run_dir, log, summary, name, save, animation,
                                  lambda columns: truth_series(run_dir, log, summary, columns))
    panels = [
        ("fig02_flat_output.png", "Fig. 2: flat output F and reference F_d", "F [m]", [("F", "F"), ("F_d", "F_d")]),
        ("fig03_x.png", "Fig. 3: horizontal position x", "x [m]", [("x", "x")]),
        ("fig04_e_F.png", "Fig. 4: flat-output tracking error e_F", "e_F [m]", [("e_F", "e_F")]),
        ("fig05_z.png", "Fig. 5: altitude z and reference z_d", "z [m]", [("z", "z"), ("z_d", "z_d")]),
        ("fig06_e_z.png", "Fig. 6: altitude tracking error e_z", "e_z [m]", [("e_z", "e_z")]),
        ("fig07_theta.png", "Fig. 7: pitch angle theta", "theta [rad]", [("theta", "theta")]),
        ("fig08_alpha.png", "Fig. 8: payload angle alpha", "alpha [rad]", [("alpha", "alpha")]),
        ("fig09_tau.png", "Fig. 9: pitch torque tau", "tau [N m]", [("tau", "tau")]),
        ("fig10_u1.png", "Fig. 10: total thrust u1", "u1 [N]", [("u1", "u1")]),
    ]
    for fname, title, ylabel, series in panels:
        fig, ax = _figure(plt, f"{title} ({name})", ylabel)
        for col, label in series:
            plot_series(ax, t, log[col], label=label, ls="--" if col.endswith("_d") else "-")
        if len(series) > 1:
            ax.legend(fontsize=8)
        save(fig, fname)

    plant = summary.get("plant") or {}
    fig = disturbance_figure(plt, t, disturbances(run_dir, log, summary), plant, name)
    save(fig, "fig11_disturbances.png")

    if animation:
        written.append(render_animation(log, run_dir / "animation.gif", plant.get("l"), name))
    return written


# The moving parts of Fig. 12, in RGB: they get palette entries of their own.
GIF_INK = {"trace": (255, 160, 60), "body": (31, 119, 180), "cable": (70, 70, 70), "payload": (255, 127, 14),
           "text": (0, 0, 0)}


def render_animation(log: dict[str, np.ndarray], path: Path, cable_length: float | None, name: str) -> Path:
    """Fig. 12: the quadrotor and its payload moving in the x-z plane, as a GIF.

    Matplotlib draws the axes and the reference once; Pillow draws the moving
    parts on copies of that background (redrawing the whole figure per frame
    costs ~0.1 s a frame).  The background is reduced to a palette once, with
    the moving parts' colours appended, and frames are drawn in palette
    indices: quantizing every frame instead took two thirds of the time.
    """
    import matplotlib.pyplot as plt
    from PIL import Image, ImageDraw

    t, x, z, th, al = log["t"], log["x"], log["z"], log["theta"], log["alpha"]
    if cable_length is None:
        # F = x - l alpha: recover l where alpha is not ~0.
        big = np.abs(al) > 1e-4
        cable_length = float(np.median((x[big] - log["F"][big]) / al[big])) if big.any() else 0.3
    l = cable_length
    xp = x - l * np.sin(al)
    zp = z - l * np.cos(al)
    arm = 0.2
    idx = np.unique(np.linspace(0, t.size - 1, min(GIF_FRAMES, t.size)).astype(int))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=80)
    pad = 0.5
    ax.set_xlim(min(x.min(), xp.min()) - pad, max(x.max(), xp.max()) + pad)
    ax.set_ylim(min(z.min(), zp.min()) - pad, max(z.max(), zp.max()) + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Fig. 12: quadrotor (blue), cable and payload (orange): {name}", fontsize=9)
    ax.plot(log["F_d"], log["z_d"] - l, color="0.7", lw=0.8, ls="--", label="reference (F_d, z_d - l)")
    ax.legend(fontsize=7, loc="lower right")
    fig.canvas.draw()
    background = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
    background, ink = with_ink(background, GIF_INK)
    height = background.height
    to_px = ax.transData.transform
    text_at = (float(ax.bbox.x0) + 6, float(height - ax.bbox.y1) + 6)
    plt.close(fig)

    def px(xs, zs):
        pts = to_px(np.column_stack([xs, zs]))
        return [(float(u), float(height - v)) for u, v in pts]

    frames = []
    for k in idx:
        img = background.copy()
        d = ImageDraw.Draw(img)
        trace = px(xp[: k + 1: max(1, k // 400 or 1)], zp[: k + 1: max(1, k // 400 or 1)])
        if len(trace) > 1:
            d.line(trace, fill=ink["trace"], width=1)
        c, s_ = math.cos(th[k]), math.sin(th[k])
        # Arms perpendicular to the thrust direction (sin theta, cos theta).
        d.line(px([x[k] - arm * c, x[k] + arm * c], [z[k] + arm * s_, z[k] - arm * s_]), fill=ink["body"], width=4)
        d.line(px([x[k], xp[k]], [z[k], zp[k]]), fill=ink["cable"], width=1)
        (u, v), = px([xp[k]], [zp[k]])
        d.ellipse([u - 4, v - 4, u + 4, v + 4], fill=ink["payload"])
        d.text(text_at, f"t = {t[k]:6.1f} s", fill=ink["text"])
        frames.append(img)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / GIF_FPS), loop=0)
    return path


def cmd_report(args) -> int:
    """`companion report`: re-render the figures and animation of a run directory or recording.

    An unfinished run (logs cut short by a kill) is rendered as far as its logs go, with a warning that says
    where they end; that is a success (exit 0): the report is what the logs hold.
    """
    notes: list[str] = []
    paths = render(args.dir, animation=not args.no_animation, notes=notes)
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    print(f"wrote {len(paths)} files under {args.dir}")
    return 0


def add_parser(sub) -> None:
    r = sub.add_parser("report", help="render the figures and animation of a run directory")
    r.add_argument("dir", help="run directory holding log.csv, or a telemetry recording (companion monitor --record)")
    r.add_argument("--no-animation", action="store_true")
    r.set_defaults(func=cmd_report)
