"""A bench's figures (matplotlib, imported only when drawing): the curves per env and one per swept setting.

PNG at 150 dpi with a PDF beside it (vector, for papers). Each curve is the mean over seeds with a
band of ± one standard deviation; a cost band is clipped at 0 (costs are >= 0; the title says so).
Colours are fixed per algorithm in every figure and every bench (:data:`ALGORITHM_COLORS`); in a
sweep figure, the values of the swept setting are shades of the algorithm's colour, dark (largest
value) to light; in Figure 1, an algorithm's other variants (``crpo-rectification=projected``)
take shades of its colour and dashed or dotted lines.
"""

from __future__ import annotations

import colorsys
import hashlib
import io
import math
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from algos.run_folder import atomic_write
from safe_suite.bench.data import RunData, variant_settings

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURE_DPI = 150
SYMLOG_FACTOR = 8.0
"""A cost panel whose curves reach this many times the limit is drawn log-scaled above the limit."""
VECTOR_FORMAT = "pdf"

ALGORITHM_COLORS: dict[str, str] = {
    "crpo": "#0072B2",  # blue
    "pdo": "#D55E00",  # vermillion
    "trpo": "#6E6E6E",  # grey: the unconstrained reference
    "cpo": "#009E73",  # bluish green
    "ppo-lag": "#CC79A7",  # reddish purple
    "trpo-pid": "#E69F00",  # orange
}
"""One colour per algorithm in every figure of every bench (Okabe & Ito's colour-blind-safe palette;
black is the limit lines')."""
OTHER_COLORS = ("#56B4E9", "#8C564B", "#BCBD22", "#17BECF")
"""For an algorithm the table does not name: one of these, chosen by a hash of its name (stable)."""
VARIANT_LINE_STYLES = ("--", ":", "-.")


def algorithm_color(algo: str) -> str:
    """The algorithm's colour: :data:`ALGORITHM_COLORS`, else a fixed pick from :data:`OTHER_COLORS`."""
    if algo in ALGORITHM_COLORS:
        return ALGORITHM_COLORS[algo]
    return OTHER_COLORS[int(hashlib.sha256(algo.encode()).hexdigest(), 16) % len(OTHER_COLORS)]


def _with_lightness(color: str, lightness: float) -> str:
    red, green, blue = (int(color[k:k + 2], 16) / 255 for k in (1, 3, 5))
    hue, _, saturation = colorsys.rgb_to_hls(red, green, blue)
    rgb = colorsys.hls_to_rgb(hue, min(max(lightness, 0.0), 1.0), saturation)
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb)


def shades(color: str, count: int) -> list[str]:
    """``count`` shades of ``color``, dark to light (the colour itself when ``count`` is 1)."""
    if count == 1:
        return [color]
    red, green, blue = (int(color[k:k + 2], 16) / 255 for k in (1, 3, 5))
    lightness = colorsys.rgb_to_hls(red, green, blue)[1]
    return [_with_lightness(color, value)
            for value in np.linspace(max(lightness - 0.15, 0.2), min(lightness + 0.3, 0.8), count)]


def curve_styles(curves: dict[str, list[RunData]], sweep: bool) -> dict[str, tuple[str, str]]:
    """Curve label -> (colour, line style).

    Each algorithm keeps its colour. In a sweep figure (``sweep``) its curves, in the order given
    (largest value first), are shades of it from dark to light, solid. In Figure 1, the
    algorithm's own variant is solid in its colour; its other variants (sorted by name) alternate
    a darker and a lighter shade, dashed, dotted, dash-dotted.
    """
    by_algo: dict[str, list[str]] = defaultdict(list)
    for label, members in curves.items():
        by_algo[members[0].algo].append(label)
    styles: dict[str, tuple[str, str]] = {}
    for algo, labels in by_algo.items():
        base = algorithm_color(algo)
        if sweep:
            styles.update({label: (color, "-") for label, color in zip(labels, shades(base, len(labels)))})
            continue
        red, green, blue = (int(base[k:k + 2], 16) / 255 for k in (1, 3, 5))
        lightness = colorsys.rgb_to_hls(red, green, blue)[1]
        others = sorted(label for label in labels if curves[label][0].variant != algo)
        for label in labels:
            if label not in others:
                styles[label] = (base, "-")
        for k, label in enumerate(others):
            step = 0.12 * (1 + k // 2) * (-1 if k % 2 == 0 else 1)
            styles[label] = (_with_lightness(base, lightness + step), VARIANT_LINE_STYLES[k % len(VARIANT_LINE_STYLES)])
    return styles


def curve_bands(members: Sequence[RunData]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, lower, upper) over seeds of [return, cost_1..p] on the common iterations.

    The band is mean ± std; a cost's lower edge is clipped at 0 (no cost is negative).
    """
    length = min(len(r.returns) for r in members)
    stacked = np.stack([np.column_stack([r.returns[:length], r.costs[:length]]) for r in members])
    mean, std = stacked.mean(axis=0), stacked.std(axis=0)
    lower, upper = mean - std, mean + std
    lower[:, 1:] = np.maximum(lower[:, 1:], 0.0)
    return members[0].env_steps[:length], mean, lower, upper


def draw_figure(title: str, curves: dict[str, list[RunData]], sweep: bool = False) -> Figure:
    """One matplotlib figure: return and each cost against env steps, a band per curve, limits dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    first = next(iter(curves.values()))[0]
    panels = ["return", *first.cost_names]
    styles = curve_styles(curves, sweep)
    # One legend below the panels, in as many columns as fit the width (about 14 characters of
    # legend text per inch); the figure grows by a line per legend row.
    width = 4.0 * len(panels)
    legend_texts = [f"{label} ({len(members)} seeds)" for label, members in curves.items()] + ["limit"]
    columns = max(1, min(len(legend_texts), 5, int(14 * width // (max(map(len, legend_texts)) + 6))))
    rows = math.ceil(len(legend_texts) / columns)
    height = 2.98 + 0.22 * rows  # 3.2 in with one legend row
    figure, axes = plt.subplots(1, len(panels), figsize=(width, height), squeeze=False)
    highest = np.zeros(len(panels))
    for label, members in curves.items():
        steps, mean, lower, upper = curve_bands(members)
        highest = np.maximum(highest, upper.max(axis=0))
        color, line_style = styles[label]
        for p, axis in enumerate(axes[0]):
            axis.plot(steps, mean[:, p], color=color, ls=line_style, lw=1.5, label=f"{label} ({len(members)} seeds)")
            axis.fill_between(steps, lower[:, p], upper[:, p], color=color, alpha=0.2, lw=0)
    thousands = matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1e3:g}k" if x else "0")
    for p, axis in enumerate(axes[0]):
        panel_title = panels[p] if p == 0 else f"cost: {panels[p]}"
        if p > 0:
            limit = first.cost_limits[p - 1]
            axis.axhline(limit, color="black", ls="--", lw=1, label="limit")
            if limit > 0 and highest[p] > SYMLOG_FACTOR * limit:
                # An unconstrained curve far above the limit would flatten the others onto it: linear
                # up to the limit, logarithmic above, so both stay readable.
                axis.set_yscale("symlog", linthresh=limit, linscale=1.5)
                axis.set_ylim(bottom=0.0)
                axis.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
                panel_title += " (log above the limit)"
        axis.set_title(panel_title)
        axis.set_xlabel("env steps")
        axis.xaxis.set_major_formatter(thousands)
        axis.grid(alpha=0.3)
    # One legend for every panel, below them: the curves, then the limit line.
    handles, labels = axes[0][-1].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8, frameon=False)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout(rect=(0, (0.22 * rows + 0.08) / height, 1, 1))
    return figure


def _save_figure(figure: Figure, path: Path) -> list[Path]:
    """``path`` (PNG, :data:`FIGURE_DPI`) and the same figure as PDF beside it, each written atomically."""
    import matplotlib.pyplot as plt

    written = []
    try:
        for target, options in ((path, {"format": "png", "dpi": FIGURE_DPI}),
                                (path.with_suffix(f".{VECTOR_FORMAT}"),
                                 {"format": VECTOR_FORMAT, "metadata": {"CreationDate": None}})):
            buffer = io.BytesIO()
            figure.savefig(buffer, **options)
            atomic_write(target, buffer.getvalue())
            written.append(target)
    finally:
        plt.close(figure)
    return written


def _sweep_order(label: str) -> tuple[int, float | str]:
    """Sort key of a ``key=value`` label: numbers from the largest down, then text."""
    value = label.partition("=")[2].removesuffix(" (default)")
    try:
        return (0, -float(value))
    except ValueError:
        return (1, value)


def figure_curves(runs: Sequence[RunData]) -> dict[str, tuple[str, dict[str, list[RunData]]]]:
    """What each figure draws: file name -> (title, {curve label: the runs of that curve}).

    Per env, ``curves_<env>.png`` (Figure 1's layout) and one ``sweep_<env>_<algo>_<key>.png`` per
    swept setting (Figure 2's). A sweep figure's curves are ordered by value, largest first; the
    algorithm's unswept variant joins it as the default value (read from its config.json) when the
    folder has it. Figure 1 draws every variant except those of a setting swept over two or more
    values, which would crowd it.
    """
    by_group: dict[tuple[str, str], list[RunData]] = defaultdict(list)
    for run in runs:
        by_group[(run.env_id, run.variant)].append(run)
    figures: dict[str, tuple[str, dict[str, list[RunData]]]] = {}
    bands = "mean ± std over seeds (cost bands clipped at 0)"
    for env_id in dict.fromkeys(r.env_id for r in runs):
        curves = {variant: members for (env, variant), members in by_group.items() if env == env_id}
        sweeps: dict[tuple[str, str], dict[str, list[RunData]]] = defaultdict(dict)
        for variant, members in curves.items():
            for key, value in variant_settings(variant).items():
                sweeps[(members[0].algo, key)][f"{key}={value}"] = members
        in_sweeps = {m[0].variant for swept in sweeps.values() if len(swept) > 1 for m in swept.values()}
        figure_one = {v: m for v, m in curves.items() if v not in in_sweeps}
        figures[f"curves_{env_id}.png"] = (f"{env_id}: {bands}", figure_one or curves)
        for (algo, key), swept in sorted(sweeps.items()):
            default = curves.get(algo)
            if default and key in default[0].config:
                value = default[0].config[key]
                if not any(variant_settings(m[0].variant)[key] == str(value) for m in swept.values()):
                    swept[f"{key}={value} (default)"] = default
            ordered = dict(sorted(swept.items(), key=lambda item: _sweep_order(item[0])))
            figures[f"sweep_{env_id}_{algo}_{key}.png"] = (f"{env_id}: {algo.upper()} over {key}, {bands}", ordered)
    return figures


FIGURE_PATTERNS = ("curves_*.png", "sweep_*.png", f"curves_*.{VECTOR_FORMAT}", f"sweep_*.{VECTOR_FORMAT}")
"""The report's own figure files: those it did not draw this time are removed (stale)."""


def plot_figures(folder: Path, runs: Sequence[RunData]) -> list[Path]:
    """Draw every figure of :func:`figure_curves` into ``folder`` (PNG and PDF); return their paths.

    Figures left by an earlier report whose curves are gone (all their runs now not counted) are
    removed, so that every figure in the folder shows what this report counted.
    """
    written: list[Path] = []
    for name, (title, curves) in figure_curves(runs).items():
        written += _save_figure(draw_figure(title, curves, sweep=name.startswith("sweep_")), folder / name)
    for pattern in FIGURE_PATTERNS:
        for stale in folder.glob(pattern):
            if stale not in written:
                stale.unlink(missing_ok=True)
    return written

