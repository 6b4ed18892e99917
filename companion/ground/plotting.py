"""Drawing helpers shared by the figures and animations of `companion report` (report.py, report3d.py) and the
studies: honest long series with a legend for their envelope, the disturbance-onset marker, captions that carry
the paper's figure numbers, plain tick labels, the output formats (`--format`, `--dpi`), and palette images
whose moving parts keep their colours.

Imports no plotting library: the commands that take `--format` import this module to build their parsers.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

MAX_POINTS = 4000  # per plotted line; longer logs are shown as a min/max envelope
ENVELOPE_PT = 2.0  # [pt] a band wider than the mean's line (1 pt) by this much shows: it is drawn ...
ENVELOPE_SHARE = 0.01  # ... when it shows in more than this share of its windows (not just at a step)
GIF_COLORS = 64
GIF_FRAMES = 120  # per animation
GIF_FPS = 12
REFERENCE_POINTS = 2000  # an animation's reference path, redrawn on every frame, decimated to at most these
FORMATS = ("png", "svg", "pdf")
DEFAULT_FORMATS = ("png",)
DEFAULT_DPI = 150
CAPTION_GID = "caption"
ONSET_GID = "disturbance onset"
CAPTION_IN = 0.3  # [in] the strip under the axes that holds a one-line caption


def plot_series(ax, t, y, label=None, **kw):
    """Plot y(t); a long series becomes its mean per window with the min/max envelope of each window as a band
    (so chattering stays visible and honest), both in the legend: "LABEL, mean per 25 ms" and "LABEL, min/max
    per 25 ms".  `legend` leaves out a band no wider than a line at the axes' final scale: the mean is then the
    series, under its plain label."""
    n = t.size
    if n <= MAX_POINTS:
        return ax.plot(t, y, label=label, lw=1.0, **kw)
    b = int(math.ceil(n / MAX_POINTS))
    m = (n // b) * b
    tb = t[:m].reshape(-1, b)[:, 0]
    yb = y[:m].reshape(-1, b)
    lo, hi = yb.min(axis=1), yb.max(axis=1)
    finite = np.isfinite(lo) & np.isfinite(hi)
    if not finite.any():
        return ax.plot(tb, yb.mean(axis=1), label=label, lw=1.0, **kw)
    window = f"{1e3 * (t[b] - t[0]):.3g} ms"
    named = "" if label is None else f"{label}, "
    lines = ax.plot(tb, yb.mean(axis=1), label=f"{named}mean per {window}", lw=1.0, **kw)
    band = ax.fill_between(tb, lo, hi, color=lines[0].get_color(), alpha=0.3, lw=0,
                           label=f"{named}min/max per {window}")
    band.envelope = (np.where(finite, hi - lo, 0.0), lines[0], label)  # for `legend`
    return lines


def legend(ax, minimum: int = 1, **kw) -> None:
    """A legend of the axes' labelled artists when there are at least `minimum` of them; first, the envelope
    bands that would not show at the axes' scale (wider than ENVELOPE_PT in at most ENVELOPE_SHARE of their
    windows) are removed, their mean lines taking the series' plain label: an invisible band is not announced."""
    lo, hi = ax.get_ylim()
    box = ax.get_window_extent()
    pt_per_unit = box.height / ax.figure.dpi * 72 / max(abs(hi - lo), 1e-300)
    for band in [c for c in ax.collections if hasattr(c, "envelope")]:
        widths, line, label = band.envelope
        if np.mean(widths * pt_per_unit > ENVELOPE_PT) <= ENVELOPE_SHARE:
            band.remove()
            line.set_label("_nolegend_" if label is None else label)
    if len(ax.get_legend_handles_labels()[0]) >= minimum:
        ax.legend(fontsize=8, **kw)


def disturbance_onset(t: np.ndarray, values) -> float | None:
    """When the first disturbance starts: the first time any of `values` (arrays on `t`) is non-zero, if that is
    inside the run (after its first sample); None for a run without disturbance or disturbed from its start."""
    active = np.zeros(t.size, dtype=bool)
    for v in values:
        active |= np.nan_to_num(v) != 0.0
    if not active.any() or active[0]:
        return None
    return float(t[np.argmax(active)])


def mark_onset(axes, onset: float | None) -> None:
    """A vertical dotted line at the disturbance onset on every axes of `axes`, labelled at the top of the first.

    The line is an open polygon (a patch, gid ONSET_GID) added as an artist: not one of the axes' data lines or
    collections, it changes neither the data limits nor what a figure's series are."""
    if onset is None:
        return
    from matplotlib.patches import Polygon

    for i, ax in enumerate(axes):
        ax.add_artist(Polygon([(onset, 0), (onset, 1)], closed=False, fill=False, transform=ax.get_xaxis_transform(),
                              edgecolor="0.35", ls=":", lw=1.0, gid=ONSET_GID))
        if i == 0:
            ax.text(onset, 1.0, f" disturbance onset, t = {onset:g} s", transform=ax.get_xaxis_transform(),
                    ha="left", va="bottom", fontsize=7, color="0.25", gid=ONSET_GID)


def scaled_ticks(axis, factor: float) -> None:
    """Tick labels of `axis` in a unit `factor` times the data's (1e3: metres shown in mm); the data stay SI.
    A factor of 1 keeps the plain formatter (`plain_ticks`)."""
    from matplotlib.ticker import FuncFormatter

    if factor == 1.0:
        return
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{factor * v:.6g}".replace("-", "\N{MINUS SIGN}")))


def caption(fig, text: str) -> None:
    """The figure's caption ("Fig. 3: ..."), under the axes: `finish` leaves room for it."""
    fig.text(0.5, 0.08 / fig.get_figheight(), text, ha="center", va="bottom", fontsize=9, wrap=True,
             gid=CAPTION_GID)


def plain_ticks(fig) -> None:
    """Tick labels as plain numbers on every axes (and secondary axes): no offset or x1e-5 text, which the
    units (mm, mN m) make unnecessary."""
    from matplotlib.ticker import ScalarFormatter

    for ax in fig.axes + [c for ax in fig.axes for c in ax.child_axes]:
        for axis in (ax.xaxis, ax.yaxis):
            fmt = axis.get_major_formatter()
            if isinstance(fmt, ScalarFormatter):
                fmt.set_useOffset(False)
                fmt.set_scientific(False)


def finish(fig, rect=(0, 0, 1, 1)) -> None:
    """Plain ticks, and the layout within `rect` with room for the caption at the bottom."""
    plain_ticks(fig)
    x0, y0, x1, y1 = rect
    if any(a.get_gid() == CAPTION_GID for a in fig.texts):
        y0 = max(y0, CAPTION_IN / fig.get_figheight())
    fig.tight_layout(rect=(x0, y0, x1, y1))


def save_figure(fig, path: Path, formats=DEFAULT_FORMATS, dpi: int = DEFAULT_DPI) -> list[Path]:
    """Write `fig` as `path` with each suffix of `formats` (png at `dpi`; svg and pdf are vector), the same bytes
    for the same figure on every run (`REPRODUCIBLE`); the paths."""
    import matplotlib

    written = []
    for fmt in formats:
        p = Path(path).with_suffix(f".{fmt}")
        with matplotlib.rc_context({"svg.hashsalt": "slungload"}):  # the SVG's ids the same on every run
            fig.savefig(p, dpi=dpi, format=fmt, metadata=REPRODUCIBLE[fmt])
        written.append(p)
    return written


# savefig metadata without what would change the same figure's file from run to run (date, software version).
REPRODUCIBLE = {"png": {"Software": None}, "svg": {"Date": None, "Creator": None},
                "pdf": {"CreationDate": None, "Producer": None, "Creator": None}}


def formats_arg(text: str) -> tuple[str, ...]:
    """`--format png,svg,pdf`: the formats, each one of FORMATS."""
    names = tuple(dict.fromkeys(s.strip().lower() for s in text.split(",") if s.strip()))
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{', '.join(bad) or repr(text)}: formats are {', '.join(FORMATS)}")
    return names


def dpi_arg(text: str) -> int:
    """`--dpi N`: a resolution from 20 to 1200 dots per inch."""
    try:
        dpi = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of dots per inch") from None
    if not 20 <= dpi <= 1200:
        raise argparse.ArgumentTypeError(f"{dpi} is outside 20..1200 dots per inch")
    return dpi


def add_figure_arguments(parser) -> None:
    """`--format` and `--dpi` of the commands that write figures."""
    parser.add_argument("--format", type=formats_arg, default=DEFAULT_FORMATS, metavar="png,svg,pdf",
                        help="figure file formats, comma-separated (default png)")
    parser.add_argument("--dpi", type=dpi_arg, default=DEFAULT_DPI,
                        help=f"resolution of the PNG figures [dots per inch] (default {DEFAULT_DPI})")


def with_ink(image, ink: dict):
    """`image` (RGB) as a palette image of GIF_COLORS colours, the last len(ink) of them `ink`'s; and the
    palette index of each ink."""
    base = image.quantize(colors=GIF_COLORS - len(ink))
    palette = base.getpalette()[: 3 * (GIF_COLORS - len(ink))]
    n = len(palette) // 3
    index = {}
    for i, (key, rgb) in enumerate(ink.items()):
        index[key] = n + i
        palette += list(rgb)
    base.putpalette(palette)
    return base, index


def cross(d, u: float, v: float, fill: int) -> None:
    """The reference's mark in an animation: a thin cross, larger than the payload's dot."""
    d.line([(u - 7, v), (u + 7, v)], fill=fill, width=1)
    d.line([(u, v - 7), (u, v + 7)], fill=fill, width=1)


def ink_legend(fig, labels: dict, **kw):
    """A figure legend whose entries for the animated parts (`labels`: ink key -> label) are invisible
    placeholders that `gif_background` draws over in the frames' inks (matplotlib's samples would be reduced to
    the background's palette)."""
    from matplotlib.lines import Line2D

    proxies = [Line2D([], [], alpha=0.0, lw=4, label=label) for label in labels.values()]
    return fig.legend(handles=proxies, fontsize=8, frameon=False, **kw)


def gif_background(fig, ink: dict, legend, keys, widths: dict):
    """The drawn figure `fig` as the animation's palette background (`with_ink`) with the legend's samples of
    the animated parts (`keys`, in the order of `ink_legend`'s labels) stamped in their inks: "payload" a dot,
    "reference" a cross, the others a line of `widths[key]` pixels; the background, the palette index of each
    ink and the image's height."""
    from PIL import Image, ImageDraw

    fig.canvas.draw()
    background = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
    background, index = with_ink(background, ink)
    height = background.height
    renderer = fig.canvas.get_renderer()
    d = ImageDraw.Draw(background)
    for key, handle in zip(keys, legend.legend_handles):
        box = handle.get_window_extent(renderer)
        u, v, half = float(box.x0 + box.x1) / 2, float(height - (box.y0 + box.y1) / 2), float(box.width) / 2
        fill = index[_ink_of(key)]
        if key == "payload":
            d.ellipse([u - 4, v - 4, u + 4, v + 4], fill=fill)
        elif key == "reference":
            cross(d, u, v, fill)
        else:
            d.line([(u - half, v), (u + half, v)], fill=fill, width=widths.get(key, 1))
    return background, index, height


def _ink_of(key: str) -> str:
    """The ink of a legend entry: the reference path is drawn in the reference's."""
    return "reference" if key == "reference_path" else key


def save_gif(frames: list, path: Path) -> Path:
    """Write the frames as a looping GIF at GIF_FPS."""
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / GIF_FPS), loop=0)
    return path
