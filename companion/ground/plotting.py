"""Drawing helpers shared by the figures and animations of `companion report` (report.py, report3d.py) and the
studies: honest long series, and palette images whose moving parts keep their colours."""

from __future__ import annotations

import math

MAX_POINTS = 4000  # per plotted line; longer logs are shown as a min/max envelope
GIF_COLORS = 64


def plot_series(ax, t, y, label=None, **kw):
    """Plot y(t); a long series becomes its min/max envelope so chattering stays visible and honest."""
    n = t.size
    if n <= MAX_POINTS:
        return ax.plot(t, y, label=label, lw=1.0, **kw)
    b = int(math.ceil(n / MAX_POINTS))
    m = (n // b) * b
    tb = t[:m].reshape(-1, b)[:, 0]
    yb = y[:m].reshape(-1, b)
    lines = ax.plot(tb, yb.mean(axis=1), label=label, lw=1.0, **kw)
    ax.fill_between(tb, yb.min(axis=1), yb.max(axis=1), color=lines[0].get_color(), alpha=0.3, lw=0)
    return lines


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
