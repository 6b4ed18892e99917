"""Figures and animation of a 3D run (`[world] model = "3d"`): top and side views, both channels, yaw, the swing.

A 3D flight's log.csv has `companion.flightlog.FLIGHT3D_COLUMNS` (the planar columns hold the North channel;
`p_e` and the other East, yaw and setpoint columns follow), and `companion.ground.report.render` hands it here
when it has the `p_e` column.  ``render3d`` writes ``figures/fig3d_*.png`` and ``animation.gif``:

- ``fig3d_01_top.png``: the top view (North-East) of the vehicle's and the payload's paths and the reference
  (F_n_d, F_e_d);
- ``fig3d_02_side_north.png``, ``fig3d_03_side_east.png``: the side views (altitude against North, East);
- ``fig3d_04_errors.png``: e_F (North), e_Fe (East) and the horizontal |e| over time;
- ``fig3d_05_altitude.png``: z, z_d and e_z; ``fig3d_06_yaw.png``: yaw and yaw_d;
- ``fig3d_07_tilts.png``: the thrust's tilts theta_n, theta_e and their setpoints;
- ``fig3d_08_commands.png``: the thrust u1 and the body rates sent or fed forward;
- ``fig3d_09_cable.png``: the cable angles the controller acted on, alpha_n_est and alpha_e_est (asin of the
  cable vector's north and east components) with their 1-sigma bands where finite, and the SITL's truth
  (``sitl/truth.csv``: asin c_n, asin c_e) when it is beside the log;
- ``fig3d_10_disturbances.png``: the external forces on the vehicle and on the payload (NED) from that truth
  (``fext_*``, ``fL_*``), or "no disturbance data".

The payload's position is the vehicle's plus l c, c the unit cable vector of the per-axis paper angles
(alpha_pn = atan2(-c_n, c_d) is the log's `alpha`, alpha_pe its `alpha_pe`: c is parallel to
(-tan alpha_pn, -tan alpha_pe, 1)); l is the summary's plant cable length.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from companion.ground.plotting import (
    GIF_FRAMES, REFERENCE_POINTS, caption, cross, disturbance_onset, finish, gif_background, ink_legend, legend,
    mark_onset, plot_series, save_gif, scaled_ticks,
)

FIGURES_3D = ("fig3d_01_top.png", "fig3d_02_side_north.png", "fig3d_03_side_east.png", "fig3d_04_errors.png",
              "fig3d_05_altitude.png", "fig3d_06_yaw.png", "fig3d_07_tilts.png", "fig3d_08_commands.png",
              "fig3d_09_cable.png", "fig3d_10_disturbances.png")
FORCES = (("fext_n", "fext_e", "fext_d"), ("fL_n", "fL_e", "fL_d"))  # the SITL truth's, on vehicle and payload
# The moving parts of the 3D animation, in RGB: each gets a palette entry of its own, and the legend says which.
# As in the planar one, the payload's trail is light and wide, the reference path drawn over it thin and green.
INK3D = {"vehicle": (31, 119, 180), "cable": (70, 70, 70), "payload": (255, 127, 14), "reference": (44, 160, 44),
         "trace": (255, 200, 150), "text": (0, 0, 0)}
LEGEND3D = {"vehicle": "vehicle", "cable": "cable", "payload": "payload", "reference": "reference (now)",
            "trace": "payload's path", "reference_path": "reference path"}
ARM = 0.2  # drawn arm length [m] (centre to rotor)


def is_3d(log: dict) -> bool:
    """Whether a log.csv is a 3D flight's (it has the East channel)."""
    return "p_e" in log


def cable_vectors(log: dict) -> np.ndarray:
    """The unit cable vectors (vehicle to payload, NED), one row per log row, of the per-axis paper angles."""
    v = np.column_stack([-np.tan(log["alpha"]), -np.tan(log["alpha_pe"]), np.ones_like(log["alpha"])])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def cable_length(log: dict, summary: dict) -> float:
    """The summary's plant (or model) cable length; else recovered from F = p_n + l c_n where the cable is off
    the vertical; else 0.3 m."""
    for section in ("plant", "model"):
        l = (summary.get(section) or {}).get("l")
        if l:
            return float(l)
    c_n = cable_vectors(log)[:, 0]
    big = np.abs(c_n) > 1e-4
    return float(np.median((log["F"][big] - log["x"][big]) / c_n[big])) if big.any() else 0.3


def paths(log: dict, l: float) -> dict:
    """Vehicle and payload positions as (north, east, up) arrays [m]."""
    c = cable_vectors(log)
    n, e, up = log["x"], log["p_e"], log["z"]
    return {"vehicle": (n, e, up), "payload": (n + l * c[:, 0], e + l * c[:, 1], up - l * c[:, 2])}


def truth_angles(truth) -> tuple | None:
    """(t, asin c_n, asin c_e) of the SITL's truth (`truth(columns)`, see `figures3d`), or None."""
    got = truth(("c_n", "c_e"))
    if got is None:
        return None
    t, c = got
    return t, np.arcsin(np.clip(c["c_n"], -1, 1)), np.arcsin(np.clip(c["c_e"], -1, 1))


def _panels(plt, n: int, text: str, height: float = 2.4):
    """`n` time-series axes, one above the other, with the caption `text` under them."""
    fig, axes = plt.subplots(n, 1, figsize=(7, 0.9 + height * n), sharex=True, squeeze=False)
    axes = axes[:, 0]
    caption(fig, text)
    axes[-1].set_xlabel("$t$ [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, axes


def _lines(ax, t, log, series, ylabel, scale: float = 1.0):
    """Plot the columns of `series` ((column, label)) that the log has with a finite value; '_d'/'_sp' dashed;
    the ticks `scale` times the log's unit (1e3: mm)."""
    for col, label in series:
        if col in log and np.isfinite(log[col]).any():
            plot_series(ax, t, log[col], label=label, ls="--" if col.endswith(("_d", "_sp")) else "-")
    ax.set_ylabel(ylabel)
    scaled_ticks(ax.yaxis, scale)
    legend(ax, minimum=2)


def _view(plt, text, xlabel, ylabel, traces):
    fig, ax = plt.subplots(figsize=(6.5, 5.8))
    for (h, v), label, kw in traces:
        ax.plot(h, v, label=label, lw=1.0, **kw)
    caption(fig, text)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _rgb(key: str) -> tuple:
    return tuple(c / 255 for c in INK3D[key])


def figures3d(plt, log: dict, summary: dict, name: str, save, truth) -> None:
    """Draw the FIGURES_3D; `save(fig, filename)` writes and closes each.  `truth(columns)` is the SITL's truth
    beside a flown run, ``(t, {column: values})`` on the log's time axis, or None
    (`companion.ground.report.truth_series`)."""
    t = log["t"]
    l = cable_length(log, summary)
    p = paths(log, l)
    (vn, ve, vu), (pn, pe, pu) = p["vehicle"], p["payload"]
    ref_up = log["z_d"] - l
    vehicle = {"color": _rgb("vehicle")}
    payload = {"color": _rgb("payload")}
    ref = {"color": _rgb("reference"), "ls": "--"}
    save(_view(plt, f"Top view (North-East) of the paths and the reference ({name})", "East [m]", "North [m]", [
        ((ve, vn), "vehicle", vehicle), ((pe, pn), "payload", payload),
        ((log["F_e_d"], log["F_n_d"]), "reference (F_e_d, F_n_d)", ref)]), FIGURES_3D[0])
    for fname, h_v, h_p, h_r, axis in ((FIGURES_3D[1], vn, pn, log["F_n_d"], "North"),
                                        (FIGURES_3D[2], ve, pe, log["F_e_d"], "East")):
        save(_view(plt, f"Side view ({axis}-up) of the paths and the reference ({name})", f"{axis} [m]",
                   "altitude $z$ [m]", [((h_v, vu), "vehicle", vehicle), ((h_p, pu), "payload", payload),
                                        ((h_r, ref_up), "reference (F_d, z_d - l)", ref)]), fname)
    forces = [truth(cols) for cols in FORCES]
    got = [f for f in forces if f is not None]  # the vehicle's and the payload's: one truth log, one clock
    onset = disturbance_onset(got[0][0], [v for f in got for v in f[1].values()]) if got else None

    fig, axes = _panels(plt, 3, f"Flat-output (payload) tracking errors, North and East (cf. Fig. 4) ({name})")
    _lines(axes[0], t, log, [("e_F", "e_F (North)")], r"$e_{\mathcal{F},n}$ [mm]", 1e3)
    _lines(axes[1], t, log, [("e_Fe", "e_Fe (East)")], r"$e_{\mathcal{F},e}$ [mm]", 1e3)
    plot_series(axes[2], t, np.hypot(log["e_F"], log["e_Fe"]), label="|e| horizontal")
    axes[2].set_ylabel(r"$|e_\mathcal{F}|$ [mm]")
    scaled_ticks(axes[2].yaxis, 1e3)
    legend(axes[2])
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[3])

    fig, axes = _panels(plt, 2, f"Altitude $z$, its reference $z_d$ and the error $e_z$ (cf. Figs 5, 6) ({name})")
    _lines(axes[0], t, log, [("z", "z"), ("z_d", "z_d")], "$z$ [m]")
    _lines(axes[1], t, log, [("e_z", "e_z")], "$e_z$ [mm]", 1e3)
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[4])

    fig, axes = _panels(plt, 1, rf"Heading $\psi$ and its reference $\psi_d$ ({name})", 3.0)
    _lines(axes[0], t, log, [("yaw", "yaw"), ("yaw_d", "yaw_d")], r"$\psi$ [rad]")
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[5])

    fig, axes = _panels(plt, 2, rf"Thrust tilts $\theta_n$, $\theta_e$ and their setpoints (cf. Fig. 7) ({name})")
    _lines(axes[0], t, log, [("theta", "theta_n (toward North)"), ("theta_sp", "theta_n_sp")], r"$\theta_n$ [rad]")
    _lines(axes[1], t, log, [("theta_e", "theta_e (toward East)"), ("theta_e_sp", "theta_e_sp")],
           r"$\theta_e$ [rad]")
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[6])

    fig, axes = _panels(plt, 2, f"Thrust $u_1$ (cf. Fig. 10) and body-rate commands ({name})")
    _lines(axes[0], t, log, [("u1", "u1")], "$u_1$ [N]")
    _lines(axes[1], t, log, [("p_cmd", "p (roll rate)"), ("q_cmd", "q (pitch rate)"), ("r_cmd", "r (yaw rate)")],
           "$p$, $q$, $r$ [rad/s]")
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[7])

    angles = truth_angles(truth)
    fig, axes = _panels(plt, 2, rf"Cable angles acted on ($\arcsin c$), 1-$\sigma$ band where known (cf. Fig. 8) "
                                rf"({name})")
    for k, (ax, col, sig, axis) in enumerate(zip(axes, ("alpha_n_est", "alpha_e_est"), ("alpha_sigma",
                                                                                          "alpha_e_sigma"),
                                                 ("North", "East"))):
        lines = plot_series(ax, t, log[col], label=f"{col}")
        s = log.get(sig)
        if s is not None and np.isfinite(s).any():
            ok = np.isfinite(s) & np.isfinite(log[col])
            ax.fill_between(t, np.where(ok, log[col] - s, np.nan), np.where(ok, log[col] + s, np.nan),
                            color=lines[0].get_color(), alpha=0.25, lw=0, label="1 sigma")
        if angles is not None:
            plot_series(ax, angles[0], angles[1 + k], label="truth", color="k", ls=":")
        ax.set_ylabel(rf"$\alpha_{axis[0].lower()}$ [rad]")
        legend(ax, minimum=2)
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[8])

    fig, axes = _panels(plt, 2, f"External forces (NED) from the SITL's truth (cf. Fig. 11) ({name})")
    for ax, cols, got, what in zip(axes, FORCES, forces, ("vehicle", "payload")):
        if got is None:
            ax.text(0.5, 0.5, "no disturbance data", transform=ax.transAxes, ha="center", va="center")
            ax.set_yticks([])
        else:
            for col in cols:
                plot_series(ax, got[0], got[1][col], label=col)
            legend(ax)
        ax.set_ylabel(f"on the {what} [N]")
    mark_onset(axes, onset)
    save(fig, FIGURES_3D[9])


def render3d(plt, run_dir: Path, log: dict, summary: dict, name: str, save, animation: bool, truth) -> list[Path]:
    """Draw the 3D figures of the run in `run_dir` (`figures3d`) and write the animation; return [the
    animation's path] (or [])."""
    figures3d(plt, log, summary, name, save, truth)
    if not animation:
        return []
    return [render_animation3d(plt, log, run_dir / "animation.gif", cable_length(log, summary), name)]


def render_animation3d(plt, log: dict, path: Path, l: float, name: str) -> Path:
    """The vehicle, its cable, the payload and the reference seen from above (North-East) and from the side
    (North-up), side by side, as a GIF.

    As for the planar animation (companion.ground.report's `render_animation`), matplotlib draws the axes, the
    legend and the caption once and Pillow draws the moving parts on copies of that background (the payload's
    trail, the reference path over it, vehicle, cable, payload, the current reference over the payload), in
    palette entries of their own (`INK3D`).  The vehicle is drawn as its two arms, turned by the yaw in the top
    view and tilted by theta_n in the side view.
    """
    from PIL import ImageDraw

    t = log["t"]
    p = paths(log, l)
    (vn, ve, vu), (pn, pe, pu) = p["vehicle"], p["payload"]
    rn, re_, ru = log["F_n_d"], log["F_e_d"], log["z_d"] - l
    yaw = np.nan_to_num(log["yaw"])
    th = np.nan_to_num(log["theta"])
    idx = np.unique(np.linspace(0, t.size - 1, min(GIF_FRAMES, t.size)).astype(int))
    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 5.4), dpi=100)
    pad = 0.5

    def limits(ax, h, v):
        h = np.concatenate([a[np.isfinite(a)] for a in h])
        v = np.concatenate([a[np.isfinite(a)] for a in v])
        ax.set_xlim(h.min() - pad, h.max() + pad)
        ax.set_ylim(v.min() - pad, v.max() + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)

    limits(top, (ve, pe, re_), (vn, pn, rn))
    limits(side, (vn, pn, rn), (vu, pu, ru))
    top.set_xlabel("East [m]")
    top.set_ylabel("North [m]")
    top.set_title("top view", fontsize=9)
    side.set_xlabel("North [m]")
    side.set_ylabel("altitude $z$ [m]")
    side.set_title("side view (North-up)", fontsize=9)
    keys = tuple(LEGEND3D)
    legend = ink_legend(fig, LEGEND3D, loc="lower center", ncol=6, bbox_to_anchor=(0.5, 0.06))
    caption(fig, f"The 3D flight from above and from the side (cf. Fig. 12) ({name})")
    finish(fig, rect=(0, 0.1, 1, 1))
    background, ink, height = gif_background(fig, INK3D, legend, keys, {"vehicle": 4, "trace": 3})
    to_top, to_side = top.transData.transform, side.transData.transform
    text_at = (float(top.bbox.x0) + 6, float(height - top.bbox.y1) + 6)
    plt.close(fig)

    def px(to, hs, vs):
        return [(float(u), float(height - v)) for u, v in to(np.column_stack([hs, vs]))]

    every = max(1, t.size // REFERENCE_POINTS)
    reference = [px(to_top, re_[::every], rn[::every]), px(to_side, rn[::every], ru[::every])]
    frames = []
    for k in idx:
        img = background.copy()
        d = ImageDraw.Draw(img)
        step = max(1, k // 400)
        for to, h, v in ((to_top, pe, pn), (to_side, pn, pu)):
            trace = px(to, h[: k + 1: step], v[: k + 1: step])
            if len(trace) > 1:
                d.line(trace, fill=ink["trace"], width=3)
        for path_px in reference:
            d.line(path_px, fill=ink["reference"], width=1)
        # Top view: an X frame (arms at +-45 degrees from the nose), turned by the yaw.
        for a in (yaw[k] + math.pi / 4, yaw[k] - math.pi / 4):
            dn, de = ARM * math.cos(a), ARM * math.sin(a)
            d.line(px(to_top, [ve[k] - de, ve[k] + de], [vn[k] - dn, vn[k] + dn]), fill=ink["vehicle"], width=4)
        # Side view: the arms perpendicular to the thrust (sin theta_n, cos theta_n).
        c, s_ = math.cos(th[k]), math.sin(th[k])
        d.line(px(to_side, [vn[k] - ARM * c, vn[k] + ARM * c], [vu[k] + ARM * s_, vu[k] - ARM * s_]),
               fill=ink["vehicle"], width=4)
        for to, (h0, v0), (h1, v1), (hr, vr) in ((to_top, (ve[k], vn[k]), (pe[k], pn[k]), (re_[k], rn[k])),
                                                  (to_side, (vn[k], vu[k]), (pn[k], pu[k]), (rn[k], ru[k]))):
            d.line(px(to, [h0, h1], [v0, v1]), fill=ink["cable"], width=1)
            (u, v), = px(to, [h1], [v1])
            d.ellipse([u - 4, v - 4, u + 4, v + 4], fill=ink["payload"])
            (u, v), = px(to, [hr], [vr])
            cross(d, u, v, ink["reference"])  # over the payload: a payload on its reference shows both
        d.text(text_at, f"t = {t[k]:6.1f} s", fill=ink["text"])
        frames.append(img)
    return save_gif(frames, path)
