"""The Pareto plot of ``lightrig bench``: run time against error per stage, log-log, as PNG.

``pareto_figure`` describes the plot (panels, their series, fronts and outliers) from the rows,
``render_figure`` draws that description with OpenCV (a dependency already; no plotting library),
``pareto_plot`` writes it. Tests read the description; the drawing is made only from it.

Each panel: one colour per method (circles: lightrig's, squares: peers and baselines), its legend,
the metric on the y axis, the front as a red step line, and outliers numbered and named.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from processing.errors import InputError
from processing.formats.image_files import write_png

# What each row's ``error_metric`` measures, as the stage modules compute it.
METRIC_NOTES = {
    "rel_rms_luminance": "RMS luminance error / mean reference luminance, against brute-force integrals",
    "rel_rms_radiance": "RMS of per-pixel luminance / true luminance - 1, against the simulated sky",
    "log_rms_after_scale": "RMS of log(estimate / true radiance) after the best global scale",
    "irradiance rel_rms vs simulator truth": "RMS irradiance luminance error / mean, against the simulated environment",
}

# An outlier's error is this many times the panel's median. (Against the front, pooled scenes make
# most points outliers: an easy scene's best point sets the front for every harder one.)
OUTLIER_FACTOR = 10.0
MAX_OUTLIERS_LISTED = 4


@dataclass
class Series:
    """One method's points in a panel: its legend label, whether it is a peer, and (seconds, error) pairs."""

    method: str
    label: str
    peer: bool
    points: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class Outlier:
    """A point whose error is far above its panel's others: its number on the plot, where it is, and its note."""

    number: int
    seconds: float
    error: float
    ratio: float  # to the panel's median error
    text: str


@dataclass
class Panel:
    """One stage's (and error metric's) panel of the Pareto plot.

    Attributes
    ----------
    title, y_label, note : str
        The panel's title, its y axis label (naming the metric) and the metric's description.
    series : list of Series
        One per method, in the order of the rows: the legend.
    front : list of (float, float)
        The non-dominated (seconds, error) points, fastest first: drawn as a step line.
    outliers : list of Outlier
        Points whose error is over ``OUTLIER_FACTOR`` times the panel's median, worst first.
    hidden_outliers : int
        Further such points, counted but not listed.
    """

    title: str
    y_label: str
    note: str
    series: list[Series]
    front: list[tuple[float, float]]
    outliers: list[Outlier]
    hidden_outliers: int = 0


def pareto_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both time and error (ties kept once), fastest first."""
    front: list[tuple[float, float]] = []
    for t, e in sorted(points):
        if not front or e < front[-1][1]:
            front.append((t, e))
    return front


def _label(r: dict) -> str:
    return r["method"] + (f" [{r['peer']}]" if r.get("peer") else "")


def _outliers(rows: list[dict]) -> list[Outlier]:
    """The points whose error is over ``OUTLIER_FACTOR`` times the panel's median error, worst first."""
    median = float(np.median([r["error"] for r in rows]))
    far = sorted(((r["error"] / median, r) for r in rows if r["error"] > OUTLIER_FACTOR * median),
                 key=lambda x: -x[0])
    out = []
    for k, (ratio, r) in enumerate(far, 1):
        params = ", ".join(f"{a}={b}" for a, b in r.get("params", {}).items())
        text = f"{k}: {r['method']} ({params}): error {r['error']:.3g}, {ratio:.0f}x the median"
        out.append(Outlier(k, r["seconds"], r["error"], ratio, text))
    return out


def _panel(title: str, metric: str | None, rows: list[dict]) -> Panel:
    series: dict[tuple, Series] = {}
    for r in rows:
        s = series.setdefault((r["method"], r.get("peer")), Series(r["method"], _label(r), bool(r.get("peer"))))
        s.points.append((r["seconds"], r["error"]))
    front = pareto_front([(r["seconds"], r["error"]) for r in rows])
    far = _outliers(rows)
    y_label = f"error: {metric} (log)" if metric else "error: metric not named (log)"
    note = METRIC_NOTES.get(metric, "") if metric else "the rows name no error metric"
    return Panel(title, y_label, note, list(series.values()), front, far[:MAX_OUTLIERS_LISTED],
                 max(0, len(far) - MAX_OUTLIERS_LISTED))


def pareto_figure(rows: list[dict]) -> list[Panel]:
    """The Pareto plot's panels: one per stage (and per error metric, where a stage has several).

    Each panel pools every scene and parameter of its stage; the table and JSON keep them apart.

    Raises
    ------
    InputError
        No row has both a run time and an error.
    """
    groups: dict[tuple[str, str | None], list[dict]] = {}
    for r in rows:
        if r.get("error") is not None and r["error"] > 0 and r["seconds"] > 0:  # a log-log plot
            groups.setdefault((r["stage"], r.get("error_metric")), []).append(r)
    if not groups:
        raise InputError("no rows with both a run time and an error to plot")
    stages = [st for st, _ in groups]
    return [_panel(st if stages.count(st) == 1 else f"{st} ({metric})", metric, rs) for (st, metric), rs in groups.items()]


FONT = cv2.FONT_HERSHEY_SIMPLEX
PANEL_W, PLOT_H = 720, 300
MARGIN_L, MARGIN_R, MARGIN_T, MARGIN_B = 80, 24, 52, 44
LINE_H = 18
# RGB (write_png takes RGB): tab10 without its red, which is the front's alone.
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194),
           (127, 127, 127), (188, 189, 34), (23, 190, 207))
FRONT_COLOUR = (214, 39, 40)
INK, GREY, GRID = (0, 0, 0), (90, 90, 90), (225, 225, 225)


def series_colour(i: int) -> tuple[int, int, int]:
    """The colour of a panel's ``i``-th series (the palette repeats past its length)."""
    return PALETTE[i % len(PALETTE)]


def _fit(text: str, scale: float, width: int) -> tuple[str, float]:
    """Text and font scale that fit ``width`` pixels: smaller type first, then an ellipsis."""
    while cv2.getTextSize(text, FONT, scale, 1)[0][0] > width and scale > 0.32:
        scale -= 0.02
    while cv2.getTextSize(text, FONT, scale, 1)[0][0] > width and len(text) > 4:
        text = text[:-4] + "..."
    return text, scale


def _text(img, text: str, org: tuple[int, int], scale: float, width: int, colour=INK) -> None:
    text, scale = _fit(text, scale, width)
    cv2.putText(img, text, org, FONT, scale, colour, 1, cv2.LINE_AA)


def _vertical_text(img, text: str, x: int, y_mid: int, scale: float, height: int) -> None:
    """Text reading bottom to top, centred on ``y_mid``, its left edge at ``x``."""
    text, scale = _fit(text, scale, height)
    (w, h), base = cv2.getTextSize(text, FONT, scale, 1)
    strip = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(strip, text, (2, h + 2), FONT, scale, INK, 1, cv2.LINE_AA)
    rot = np.rot90(strip)
    y0 = max(0, y_mid - rot.shape[0] // 2)
    region = img[y0 : y0 + rot.shape[0], x : x + rot.shape[1]]
    region[:] = np.minimum(region, rot[: region.shape[0], : region.shape[1]])  # dark ink over the page


def _marker(img, p: tuple[int, int], colour, peer: bool) -> None:
    """A filled circle for lightrig's methods, a filled square for peers and baselines."""
    if peer:
        cv2.rectangle(img, (p[0] - 4, p[1] - 4), (p[0] + 4, p[1] + 4), colour, -1)
    else:
        cv2.circle(img, p, 5, colour, -1, cv2.LINE_AA)


def _decades(values: list[float]) -> tuple[int, int]:
    """The decades an axis spans: the values' and a little more, so that no point sits on its edge."""
    lo, hi = math.floor(math.log10(min(values)) - 0.05), math.ceil(math.log10(max(values)) + 0.05)
    return lo, max(hi, lo + 1)


def panel_height(panel: Panel) -> int:
    """Pixels the panel needs: the plot, its legend (one line per series and the front) and its outlier notes."""
    notes = len(panel.outliers) + bool(panel.outliers) + bool(panel.hidden_outliers)
    return MARGIN_T + PLOT_H + MARGIN_B + LINE_H * (len(panel.series) + 1 + notes) + 8


def _draw_axes(img, panel: Panel, px, xs: tuple[int, int], ys: tuple[int, int]) -> None:
    for e in range(xs[0], xs[1] + 1):
        a, b = px(10.0**e, 10.0 ** ys[0]), px(10.0**e, 10.0 ** ys[1])
        cv2.line(img, a, b, GRID, 1)
        cv2.putText(img, f"1e{e}", (a[0] - 14, a[1] + 16), FONT, 0.38, INK, 1, cv2.LINE_AA)
    for e in range(ys[0], ys[1] + 1):
        a, b = px(10.0 ** xs[0], 10.0**e), px(10.0 ** xs[1], 10.0**e)
        cv2.line(img, a, b, GRID, 1)
        cv2.putText(img, f"1e{e}", (a[0] - 40, a[1] + 4), FONT, 0.38, INK, 1, cv2.LINE_AA)
    cv2.rectangle(img, px(10.0 ** xs[0], 10.0 ** ys[0]), px(10.0 ** xs[1], 10.0 ** ys[1]), INK, 1)
    plot_w = PANEL_W - MARGIN_L - MARGIN_R
    _text(img, "median run time (s, log)", (MARGIN_L + plot_w // 2 - 80, MARGIN_T + PLOT_H + 36), 0.42, plot_w)
    _vertical_text(img, panel.y_label, 4, MARGIN_T + PLOT_H // 2, 0.42, PLOT_H)
    _text(img, panel.title, (MARGIN_L, 20), 0.55, plot_w)
    _text(img, panel.note, (MARGIN_L, 40), 0.38, plot_w, GREY)


def _draw_front(img, panel: Panel, px, x_end: float) -> None:
    """The front as a step line: flat from each front point to the next one's time, then down to it."""
    steps = []
    for (t, e), nxt in zip(panel.front, panel.front[1:] + [(x_end, None)]):
        steps += [(t, e), (nxt[0], e)]
    pts = np.array([px(t, e) for t, e in steps], np.int32)
    cv2.polylines(img, [pts], False, FRONT_COLOUR, 2, cv2.LINE_8)  # not antialiased: one exact colour


def _draw_legend(img, panel: Panel, y: int) -> None:
    width = PANEL_W - MARGIN_L - MARGIN_R
    for i, s in enumerate(panel.series):
        _marker(img, (MARGIN_L + 6, y - 4), series_colour(i), s.peer)
        _text(img, s.label, (MARGIN_L + 18, y), 0.4, width - 18)
        y += LINE_H
    cv2.line(img, (MARGIN_L, y - 4), (MARGIN_L + 12, y - 4), FRONT_COLOUR, 2)
    _text(img, "Pareto front: no other point is both faster and lower in error", (MARGIN_L + 18, y), 0.4, width - 18)
    y += LINE_H
    if panel.outliers:
        _text(img, f"outliers (error over {OUTLIER_FACTOR:g}x the panel's median):", (MARGIN_L, y), 0.4,
              width, GREY)
        for o in panel.outliers:
            y += LINE_H
            _text(img, o.text, (MARGIN_L, y), 0.38, width, GREY)
    if panel.hidden_outliers:
        _text(img, f"and {panel.hidden_outliers} more", (MARGIN_L, y + LINE_H), 0.38, width, GREY)


def render_panel(panel: Panel) -> np.ndarray:
    """One panel as an RGB image: log-log axes, each series' points, the front, the legend and notes."""
    img = np.full((panel_height(panel), PANEL_W, 3), 255, np.uint8)
    pts = [p for s in panel.series for p in s.points]
    xs, ys = _decades([t for t, _ in pts]), _decades([e for _, e in pts])
    plot_w = PANEL_W - MARGIN_L - MARGIN_R

    def px(t: float, e: float) -> tuple[int, int]:
        fx = (math.log10(t) - xs[0]) / (xs[1] - xs[0])
        fy = (math.log10(e) - ys[0]) / (ys[1] - ys[0])
        return int(MARGIN_L + fx * plot_w), int(MARGIN_T + PLOT_H - fy * PLOT_H)

    _draw_axes(img, panel, px, xs, ys)
    _draw_front(img, panel, px, 10.0 ** xs[1])
    for i, s in enumerate(panel.series):
        for t, e in s.points:
            _marker(img, px(t, e), series_colour(i), s.peer)
    for o in panel.outliers:
        x, y = px(o.seconds, o.error)
        cv2.putText(img, str(o.number), (x + 7, y - 5), FONT, 0.4, INK, 1, cv2.LINE_AA)
    _draw_legend(img, panel, MARGIN_T + PLOT_H + MARGIN_B + LINE_H)
    return img


def render_figure(panels: list[Panel], cols: int = 3) -> np.ndarray:
    """The panels tiled ``cols`` to a row, each row as tall as its tallest panel (white between)."""
    cols = min(cols, len(panels))
    rows = [panels[i : i + cols] for i in range(0, len(panels), cols)]
    heights = [max(panel_height(p) for p in row) for row in rows]
    img = np.full((sum(heights), cols * PANEL_W, 3), 255, np.uint8)
    y = 0
    for row, h in zip(rows, heights):
        for k, p in enumerate(row):
            tile = render_panel(p)
            img[y : y + tile.shape[0], k * PANEL_W : (k + 1) * PANEL_W] = tile
        y += h
    return img


def pareto_plot(rows: list[dict], path: Path) -> list[Panel]:
    """Write the Pareto plot of the rows (time against error per stage, log-log) as PNG; return its panels."""
    panels = pareto_figure(rows)
    write_png(path, render_figure(panels))
    return panels
