"""Figures of the eval report (matplotlib, no display needed): bird's-eye-view flow, error by distance, training curves.

Flow colours are the Middlebury optical-flow wheel (Baker et al.): 55 hues in six ramps, the hue from the direction
of the x-y residual flow, white at rest, full colour at the scene's speed scale (the 90th percentile of its moving
labelled points' speed, 1 to 20 m/s, so a car and a pedestrian are two shades), darker beyond; the wheel in each
panel states the scale. It is written here (checked against the convention by tests) rather than pinned as the
``flow_vis`` package, which holds only this function.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.colors  # noqa: E402
import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from deflow_pipeline.evaluation.summary import DistanceBin  # noqa: E402
from deflow_pipeline.metrics.selection import best_validation  # noqa: E402
from deflow_pipeline.settings.metric_names import MetricName  # noqa: E402
from deflow_pipeline.store import atomic_path  # noqa: E402

BACKGROUND = "#1b1b1b"
#: End-point error on that background: grey at zero (static structure stays visible, not viridis' dark purple on
#: dark grey), through amber, to red at the scale's top.
ERROR_COLOURS = matplotlib.colors.LinearSegmentedColormap.from_list("error", ["#8c8c8c", "#ffd54f", "#ff7043", "#d50000"])
MAX_ERROR_M = 0.5  # the error scale's top: red from there on
MIN_FULL_COLOUR_SPEED_M = 0.1  # metres per pair (1 m/s): the colour scale never goes below it
MAX_FULL_COLOUR_SPEED_M = 2.0  # (20 m/s) nor above it
SCALE_PERCENTILE = 90  # of the moving points' speeds: full colour from there on
MOVING_SPEED_M = 0.05  # av2's dynamic threshold: the points whose speeds set the scale
#: The wheel's six ramps: (colours in the ramp, the channel that rises or falls, the one held at full).
_RAMPS = (15, 6, 4, 11, 13, 6)
EGO_LENGTH_M, EGO_WIDTH_M = 4.8, 2.0  # a typical car, drawn at the origin of the ego frame


def colour_wheel() -> NDArray[np.float64]:
    """The (55, 3) RGB colours of the wheel, in [0, 1], counter-clockwise from red."""
    ry, yg, gc, cb, bm, mr = _RAMPS
    rising = [np.arange(n) / n for n in _RAMPS]
    falling = [1 - r for r in rising]
    parts = [
        np.stack([np.ones(ry), rising[0], np.zeros(ry)], axis=1),  # red → yellow
        np.stack([falling[1], np.ones(yg), np.zeros(yg)], axis=1),  # yellow → green
        np.stack([np.zeros(gc), np.ones(gc), rising[2]], axis=1),  # green → cyan
        np.stack([np.zeros(cb), falling[3], np.ones(cb)], axis=1),  # cyan → blue
        np.stack([rising[4], np.zeros(bm), np.ones(bm)], axis=1),  # blue → magenta
        np.stack([np.ones(mr), np.zeros(mr), falling[5]], axis=1),  # magenta → red
    ]
    return np.concatenate(parts)


def flow_colours(flow_m: NDArray[np.floating], full_speed_m: float) -> NDArray[np.float64]:
    """RGB (N, 3) for flows (N, 2 or 3) drawn with x right and y up, full colour at ``full_speed_m``, darker beyond.
    As Middlebury's code, the angle is taken in image coordinates (down is +v): right red, up violet, left cyan, down yellow."""
    flow = np.asarray(flow_m, dtype=np.float64)
    u, v = flow[:, 0], -flow[:, 1]  # plotted y up = image v down
    wheel = colour_wheel()
    radius = np.hypot(u, v) / full_speed_m
    position = (np.arctan2(-v, -u) / np.pi + 1) / 2 * (len(wheel) - 1)
    k0 = np.floor(position).astype(int) % len(wheel)
    k1 = (k0 + 1) % len(wheel)
    fraction = (position - np.floor(position))[:, None]
    colour = (1 - fraction) * wheel[k0] + fraction * wheel[k1]
    inside = radius <= 1
    colour[inside] = 1 - radius[inside, None] * (1 - colour[inside])
    colour[~inside] *= 0.75
    return np.clip(colour, 0.0, 1.0)


def scene_speed_scale(label_flow_m: NDArray[np.floating]) -> float:
    """The speed (metres per pair) of full colour for a scene: the 90th percentile of its moving labels' speed."""
    speed = np.linalg.norm(np.asarray(label_flow_m, dtype=np.float64)[:, :2], axis=1)
    moving = speed[speed >= MOVING_SPEED_M]
    scale = np.percentile(moving, SCALE_PERCENTILE) if len(moving) else MIN_FULL_COLOUR_SPEED_M
    return float(np.clip(scale, MIN_FULL_COLOUR_SPEED_M, MAX_FULL_COLOUR_SPEED_M))


def _colour_wheel_inset(ax: Any, full_speed_m: float) -> None:
    grid = np.linspace(-1.0, 1.0, 121)
    x, y = np.meshgrid(grid, grid)
    flows = np.stack([x.ravel(), y.ravel()], axis=1) * full_speed_m
    image = flow_colours(flows, full_speed_m).reshape(len(grid), len(grid), 3)
    image[np.hypot(x, y) > 1.0] = matplotlib.colors.to_rgb(BACKGROUND)
    ax.imshow(image, origin="lower", extent=(-1, 1, -1, 1))
    ax.set_title(f"{full_speed_m * 10:.2g} m/s", fontsize=6, color="white", pad=1)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, facecolor=fig.get_facecolor(), bbox_inches="tight")
    plt.close(fig)
    return path


@dataclass(frozen=True)
class BevPanel:
    """One bird's-eye-view panel: residual flows (N, 3) coloured by the wheel, errors (N,) in metres, or the
    difference (N,) of two runs' errors in metres."""

    title: str
    values: NDArray[np.floating]
    kind: str  # "flow", "error" or "difference"
    grid_xy_m: tuple[float, float, float, float] | None = None  # the model's grid, drawn when given


#: A run-minus-run difference: blue where the first run's error is smaller, red where it is larger.
DIFFERENCE_COLOURS = plt.get_cmap("coolwarm")


def bev_comparison_rows(labels_m: NDArray[np.floating], baseline: str, runs: Sequence[tuple[str, NDArray[np.floating],
                        tuple[float, float, float, float] | None]]) -> list[list[BevPanel]]:
    """The panels of one pair: the labels once, then each run's prediction (first row); the baseline's error (it
    predicts no residual motion: its error is the labels' length), then each run's error (second row); with two runs
    or more, the first two runs' error difference (third row). ``runs``: name, predicted residual flow (N, 3), grid.
    Every title carries the pair's mean end-point error over the scored points drawn."""
    labels = np.asarray(labels_m, dtype=np.float64)
    errors = [np.linalg.norm(np.asarray(predicted, dtype=np.float64) - labels, axis=1) for _, predicted, _ in runs]
    baseline_error = np.linalg.norm(labels, axis=1)
    rows = [[BevPanel("labels (residual flow)", labels, "flow"),
             *(BevPanel(f"{name}: prediction", predicted, "flow", grid) for name, predicted, grid in runs)],
            [BevPanel(f"{baseline}: error, EPE {_mean(baseline_error):.3f} m", baseline_error, "error"),
             *(BevPanel(f"{name}: error, EPE {_mean(error):.3f} m", error, "error", grid) for (name, _, grid), error in zip(runs, errors))]]
    if len(runs) >= 2:
        (first, _, grid), (second, _, _) = runs[0], runs[1]
        rows.append([BevPanel(f"{first} − {second}: error, {_mean(errors[0] - errors[1]):+.3f} m", errors[0] - errors[1],
                              "difference", grid)])
    return rows


def _mean(values: NDArray[np.float64]) -> float:
    return float(values.mean()) if len(values) else float("nan")


ZOOM_HALF_SIDE_M = 6.0  # the zoomed inset: a 12 m square, about a car and what is around it
ZOOM_CELL_M = 4.0  # moving points are counted in cells of this side to find where most of them are


def moving_focus(points_ego0_m: NDArray[np.floating], label_flow_m: NDArray[np.floating]) -> tuple[float, float] | None:
    """The centre (x, y; metres, ego frame t0) of the cell holding the most labelled moving points: where a mover
    is, a few pixels in a 100 m view; None when nothing moves."""
    points = np.asarray(points_ego0_m, dtype=np.float64)[:, :2]
    moving = np.linalg.norm(np.asarray(label_flow_m, dtype=np.float64)[:, :2], axis=1) >= MOVING_SPEED_M
    if not moving.any():
        return None
    cells, counts = np.unique(np.floor(points[moving] / ZOOM_CELL_M).astype(np.int64), axis=0, return_counts=True)
    busiest = cells[int(np.argmax(counts))]
    inside = np.all(np.floor(points[moving] / ZOOM_CELL_M).astype(np.int64) == busiest, axis=1)
    centre = points[moving][inside].mean(axis=0)
    return float(centre[0]), float(centre[1])


def bev_flow_figure(path: Path, points_ego0_m: NDArray[np.floating], rows: Sequence[Sequence[BevPanel]], title: str,
                    full_speed_m: float, extent_m: float = 50.0, max_error_m: float = MAX_ERROR_M,
                    focus_xy_m: tuple[float, float] | None = None, unscored_ego0_m: NDArray[np.floating] | None = None) -> Path:
    """Bird's-eye views of the same points (ego frame t0, x forward, y left, metres) in rows of panels
    (:func:`bev_comparison_rows`), every panel the same size (colour bars inside, not beside, a panel); ``unscored_ego0_m``:
    the pair's points the metrics leave out (ground, out of range, no valid label), drawn dim beneath in every panel;
    with ``focus_xy_m``, each panel's zoom on that point (:func:`moving_focus`) is a panel of its own in the row below
    (an inset hid a quarter of the view), its square marked above."""
    points = np.asarray(points_ego0_m)
    unscored = np.asarray(unscored_ego0_m)[:, :2] if unscored_ego0_m is not None and len(unscored_ego0_m) else None
    columns = max(len(row) for row in rows)
    per_run = 2 if focus_xy_m is not None else 1
    fig, axes = plt.subplots(per_run * len(rows), columns, figsize=(4.4 * columns, 4.6 * per_run * len(rows)), squeeze=False,
                             facecolor=BACKGROUND)
    for r, row in enumerate(rows):
        for c in range(columns):
            ax = axes[per_run * r][c]
            if c >= len(row):
                ax.set_visible(False)
                if focus_xy_m is not None:
                    axes[per_run * r + 1][c].set_visible(False)
                continue
            _bev_panel(fig, ax, points, row[c], full_speed_m, extent_m, max_error_m, unscored)
            if focus_xy_m is not None:
                _zoom_panel(ax, axes[per_run * r + 1][c], points, row[c], full_speed_m, max_error_m, focus_xy_m, unscored)
    fig.suptitle(title, color="white", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


#: Points the metrics leave out, beneath the scored ones: visible, and never mistaken for a colour of the scale.
UNSCORED_COLOUR = "#4a4a4a"


def _bev_panel(fig: Any, ax: Any, points: NDArray[np.floating], panel: BevPanel, full_speed_m: float, extent_m: float,
               max_error_m: float, unscored: NDArray[np.floating] | None) -> None:
    ax.set_facecolor(BACKGROUND)
    if unscored is not None:
        ax.scatter(unscored[:, 0], unscored[:, 1], c=UNSCORED_COLOUR, s=0.2, linewidths=0, rasterized=True)
        ax.text(0.02, 0.98, "grey: not scored", transform=ax.transAxes, color="#9a9a9a", fontsize=6, va="top")
    if panel.kind == "flow":
        ax.scatter(points[:, 0], points[:, 1], c=flow_colours(panel.values, full_speed_m), s=0.4, linewidths=0, rasterized=True)
        _colour_wheel_inset(ax.inset_axes((0.77, 0.02, 0.21, 0.21)), full_speed_m)
    else:
        error = panel.kind == "error"
        limits = (0, max_error_m) if error else (-max_error_m / 2, max_error_m / 2)
        shown = ax.scatter(points[:, 0], points[:, 1], c=np.clip(panel.values, *limits), cmap=ERROR_COLOURS if error else DIFFERENCE_COLOURS,
                           vmin=limits[0], vmax=limits[1], s=0.4, linewidths=0, rasterized=True)
        bar = fig.colorbar(shown, cax=ax.inset_axes((0.03, 0.04, 0.03, 0.35)))  # inside: the panel keeps its width
        bar.set_label("end-point error (m)" if error else "error difference (m)", color="white", fontsize=7)
        bar.ax.tick_params(colors="white", labelsize=6)
    if panel.grid_xy_m is not None:
        x_min, x_max, y_min, y_max = panel.grid_xy_m
        ax.add_patch(mpatches.Rectangle((x_min, y_min), x_max - x_min, y_max - y_min, fill=False, ls="--", lw=0.8,
                                        ec="#d0d0d0", label="model grid"))
        ax.text(x_min + 1, y_max - 1, "model grid", color="#d0d0d0", fontsize=6, va="top")
    _ego_marker(ax)
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_aspect("equal")
    ax.set_title(panel.title, color="white", fontsize=9)
    ax.tick_params(colors="#9a9a9a", labelsize=7)
    ax.set_xlabel("x (m), forward", color="#9a9a9a", fontsize=7)
    ax.set_ylabel("y (m), left", color="#9a9a9a", fontsize=7)


def _zoom_panel(ax: Any, inset: Any, points: NDArray[np.floating], panel: BevPanel, full_speed_m: float, max_error_m: float,
                focus_xy_m: tuple[float, float], unscored: NDArray[np.floating] | None) -> None:
    """The 12 m square around ``focus_xy_m`` of panel ``ax``, drawn in ``inset`` (the panel below it)."""
    x, y = focus_xy_m
    half = ZOOM_HALF_SIDE_M
    ax.add_patch(mpatches.Rectangle((x - half, y - half), 2 * half, 2 * half, fill=False, ec="white", lw=0.7))
    near = np.all(np.abs(points[:, :2] - np.array([x, y])) <= half, axis=1)
    values = np.asarray(panel.values)[near]
    colours = (flow_colours(values, full_speed_m) if panel.kind == "flow" else ERROR_COLOURS(np.clip(values / max_error_m, 0, 1))
               if panel.kind == "error" else DIFFERENCE_COLOURS(np.clip(values / max_error_m + 0.5, 0, 1)))
    inset.set_facecolor(BACKGROUND)
    if unscored is not None:
        out = np.all(np.abs(unscored - np.array([x, y])) <= half, axis=1)
        inset.scatter(unscored[out, 0], unscored[out, 1], c=UNSCORED_COLOUR, s=3.0, linewidths=0, rasterized=True)
    inset.set_title(f"{panel.title}: the {2 * half:g} m square at ({x:.0f}, {y:.0f}) m", color="white", fontsize=8)
    inset.scatter(points[near, 0], points[near, 1], c=colours, s=6.0, linewidths=0, rasterized=True)
    inset.set_xlim(x - half, x + half)
    inset.set_ylim(y - half, y + half)
    inset.set_aspect("equal")
    inset.set_xticks([])
    inset.set_yticks([])
    for spine in inset.spines.values():
        spine.set_color("white")


def _ego_marker(ax: Any) -> None:
    """The ego vehicle at the origin, its heading +x."""
    ax.add_patch(mpatches.Rectangle((-EGO_LENGTH_M / 2, -EGO_WIDTH_M / 2), EGO_LENGTH_M, EGO_WIDTH_M, fc="none", ec="white", lw=0.8))
    ax.add_patch(mpatches.Polygon([(EGO_LENGTH_M / 2, 0), (0.5, EGO_WIDTH_M / 2), (0.5, -EGO_WIDTH_M / 2)], fc="white", ec="none"))


@dataclass(frozen=True)
class DistanceCurve:
    """One run's error by distance (per-metre bins from metrics.json) and its model's grid."""

    name: str
    bins: tuple[DistanceBin, ...]
    grid_xy_m: tuple[float, float, float, float] | None  # x_min, x_max, y_min, y_max (metres, ego frame t1)

    @property
    def grid_edge_m(self) -> tuple[float, float] | None:
        """The distances (x-y plane) at which the grid's square begins to leave points out, at its nearest side, and
        leaves every point out, past its farthest corner: between them the model predicts for part of each ring."""
        if self.grid_xy_m is None:
            return None
        x_min, x_max, y_min, y_max = self.grid_xy_m
        return float(min(-x_min, x_max, -y_min, y_max)), float(np.hypot(max(-x_min, x_max), max(-y_min, y_max)))


def rebin(bins: Sequence[DistanceBin], edges_m: Sequence[float] | NDArray[np.float64], dynamic: bool | None) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Mean EPE and point count between consecutive edges (the last may be inf); NaN where no point."""
    sums, counts = np.zeros(len(edges_m) - 1), np.zeros(len(edges_m) - 1, dtype=np.int64)
    for row in bins:
        if dynamic is not None and row.dynamic != dynamic:
            continue
        k = int(np.searchsorted(edges_m, row.from_m, side="right")) - 1
        if 0 <= k < len(counts):
            sums[k] += row.epe_m * row.points
            counts[k] += row.points
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan), counts


#: A bin of fewer points is not drawn: its mean swings by orders of magnitude beside bins of 10^4 points.
MIN_POINTS_PER_BIN = 50


def drawn_errors(bins: Sequence[DistanceBin], edges_m: NDArray[np.float64], dynamic: bool | None) -> NDArray[np.float64]:
    """The means the figure draws: NaN (a gap) for a bin of fewer than MIN_POINTS_PER_BIN points or an exact 0
    (the baseline on static points), which has no place on a log axis."""
    epe, counts = rebin(bins, edges_m, dynamic)
    epe[(epe <= 0) | (counts < MIN_POINTS_PER_BIN)] = np.nan
    return epe


#: The lines of each run: all its points, its dynamic and its static ones (a run's colour; lighter for the splits).
DISTANCE_SPLITS: tuple[tuple[bool | None, str, int], ...] = ((None, "-", 0), (True, "--", 1), (False, ":", 1))
SPLIT_NAMES = {None: "all", True: "dynamic", False: "static"}


def error_by_distance_figure(path: Path, curves: Sequence[DistanceCurve], bin_m: float, max_distance_m: float = 50.0) -> Path:
    """Mean EPE against distance (top, log axis; a run's colour, lighter dashed for its dynamic points, dotted for its
    static ones; the model grid's square as the band its sides and corners span) and points per bin (bottom), to
    ``max_distance_m``. Bins under :data:`MIN_POINTS_PER_BIN` points, empty or exactly zero, are gaps."""
    top = max((row.to_m for curve in curves for row in curve.bins), default=bin_m)
    edges = np.arange(0.0, np.ceil(top / bin_m) * bin_m + bin_m / 2, bin_m)
    centres = (edges[:-1] + edges[1:]) / 2
    fig, (ax, counts_ax) = plt.subplots(2, 1, figsize=(8.5, 5.6), sharex=True, gridspec_kw={"height_ratios": [3, 1.2]})
    palette = plt.get_cmap("tab20")
    for index, curve in enumerate(curves):
        for dynamic, style, shade in DISTANCE_SPLITS:
            epe = drawn_errors(curve.bins, edges, dynamic)
            if np.isfinite(epe).any():
                ax.plot(centres, epe, style, color=palette((2 * index + shade) % 20), marker="o", ms=3,
                        label=f"{curve.name} ({SPLIT_NAMES[dynamic]} points)")
    if curves:
        _, everything = rebin(curves[0].bins, edges, None)
        _, dynamic_counts = rebin(curves[0].bins, edges, True)
        counts_ax.bar(centres, np.where(everything > 0, everything, np.nan), width=bin_m * 0.9, color="#9a9a9a", label="all")
        counts_ax.bar(centres, np.where(dynamic_counts > 0, dynamic_counts, np.nan), width=bin_m * 0.5, color="C3", label="dynamic")
        counts_ax.axhline(MIN_POINTS_PER_BIN, color="#555555", lw=0.8, ls=":")
        counts_ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for side, corner in sorted({edge for curve in curves if (edge := curve.grid_edge_m) is not None}):
        if side > max_distance_m:
            continue
        for axis in (ax, counts_ax):  # a square grid: partly inside from its sides' distance to its corners'
            axis.axvspan(side, min(corner, max_distance_m), color="#555555", alpha=0.12, lw=0)
        ax.text(side, 1.0, f" model grid: sides at {side:g} m, corners at {corner:.0f} m", transform=ax.get_xaxis_transform(),
                fontsize=7, va="top", color="#555555")
    ax.set_xlim(0, max_distance_m)
    ax.set_ylabel("mean end-point error (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(f"Error against distance (labelled non-ground points of t0; bins of >= {MIN_POINTS_PER_BIN} points)")
    counts_ax.set_yscale("log")
    counts_ax.set_ylabel("points")
    counts_ax.set_xlabel("distance from the ego vehicle (m, x-y plane, ego frame t0)")
    counts_ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def smoothed(values: Sequence[float], weight: float = 0.9) -> NDArray[np.float64]:
    """Exponential moving average with the start bias removed (as TensorBoard's smoothing)."""
    out, average, norm = [], 0.0, 0.0
    for value in values:
        average = weight * average + (1 - weight) * value
        norm = weight * norm + (1 - weight)
        out.append(average / norm)
    return np.asarray(out)


@dataclass(frozen=True)
class TrainingCurve:
    """One run's metrics.jsonl entries, the metric its best checkpoint was chosen by and its loss function."""

    name: str
    entries: list[dict[str, Any]]
    best_metric: str  # the name of the metric best.pt was chosen by (metrics.selection.LOWER_IS_BETTER)
    loss: str = "deflow"  # its loss function: losses of two functions are not one scale

    @property
    def start_step(self) -> int:
        """0, or for a fine-tune the step of the checkpoint it started from: drawn from there on, after its parent."""
        starts = [entry for entry in self.entries if entry.get("kind") == "start"]
        return int(starts[0].get("init_step", 0)) if starts else 0

    def learning_rates(self) -> list[tuple[int, float]]:
        return [(e["step"], e["learning_rate"]) for e in self.entries if e.get("kind") == "train" and e.get("learning_rate") is not None]


def best_val_entry(curve: TrainingCurve) -> dict[str, Any] | None:
    """The validation entry best.pt was saved at, by training's own rule."""
    return best_validation(curve.entries, curve.best_metric)


def _steps_per_epoch(entries: Sequence[dict[str, Any]]) -> float | None:
    """Optimizer steps per epoch, from the train rows' step and epoch (None when they cannot tell)."""
    rows = [e for e in entries if e.get("kind") == "train" and e.get("epoch") is not None and e.get("step")]
    if not rows:
        return None
    epochs = max(int(e["epoch"]) for e in rows) + 1
    return max(int(e["step"]) for e in rows) / epochs if epochs > 0 else None


#: The validation metrics drawn in metres, on one panel; a best.pt chosen by another has a panel of its own.
METRES_PANEL = (MetricName.EPE_3WAY, MetricName.EPE_FOREGROUND_DYNAMIC)


@dataclass(frozen=True)
class CurveLayout:
    """The panels of a training-curves figure, in order: one loss panel per loss function (their values are not one
    scale), the validation metrics in metres, one per other metric a best.pt was chosen by, and the learning rate
    unless every run had one rate throughout (then the title says it)."""

    losses: tuple[str, ...]
    selection: tuple[str, ...]
    rate_panel: bool
    single_rate: float | None

    @classmethod
    def of(cls, curves: Sequence[TrainingCurve]) -> CurveLayout:
        rates = {rate for curve in curves for _, rate in curve.learning_rates()}
        return cls(tuple(dict.fromkeys(curve.loss for curve in curves)),
                   tuple(dict.fromkeys(c.best_metric for c in curves if c.best_metric not in METRES_PANEL)),
                   len(rates) > 1, next(iter(rates)) if len(rates) == 1 else None)

    def titles(self) -> list[str]:
        losses = [f"Training loss ({loss})" if len(self.losses) > 1 else "Training loss" for loss in self.losses]
        validation = "Validation (av2 metrics)" + (f"; learning rate {self.single_rate:g} throughout" if self.single_rate else "")
        return [*losses, validation, *(f"best.pt chosen by {metric}" for metric in self.selection),
                *(["Learning rate"] if self.rate_panel else [])]


def training_curves_figure(path: Path, curves: Sequence[TrainingCurve]) -> Path:
    """Training loss (smoothed; raw faint), validation metrics (best.pt starred in each run's colour, on the panel of
    the metric it was chosen by) and the learning rate where runs differ in it, against the optimizer step
    (:class:`CurveLayout`); a fine-tune from its parent's step on; the epoch on top where every run has the same steps
    per epoch and starts at 0; legends below the panels, off the data."""
    layout = CurveLayout.of(curves)
    titles = layout.titles()
    fig, grid = plt.subplots(1, len(titles), figsize=(5 * len(titles), 4.6), squeeze=False)
    axes = list(grid[0])
    loss_axes = dict(zip(layout.losses, axes))
    val_ax = axes[len(layout.losses)]
    selection_axes = dict(zip(layout.selection, axes[len(layout.losses) + 1:]))
    stars = []  # drawn last, above every line: a fine-tune's best beside its parent's
    for index, curve in enumerate(curves):
        colour, offset = f"C{index + 1}", curve.start_step
        train = [e for e in curve.entries if e.get("kind") == "train" and e.get("loss") is not None]
        steps, loss = [offset + e["step"] for e in train], [e["loss"] for e in train]
        loss_ax = loss_axes[curve.loss]
        loss_ax.plot(steps, loss, color=colour, alpha=0.25, lw=0.8)
        loss_ax.plot(steps, smoothed(loss), color=colour, label=f"{curve.name} (smoothed)" + (f", from step {offset}" if offset else ""))
        if layout.rate_panel and (rates := curve.learning_rates()):
            axes[-1].plot([offset + step for step, _ in rates], [rate for _, rate in rates], color=colour, label=curve.name)
        val = [e for e in curve.entries if e.get("kind") == "val"]
        val_steps = [offset + e["step"] for e in val]
        val_ax.plot(val_steps, [e.get(MetricName.EPE_3WAY, np.nan) for e in val], color=colour, marker="o", ms=3, label=f"{curve.name}: EPE 3-way")
        val_ax.plot(val_steps, [e.get(MetricName.EPE_FOREGROUND_DYNAMIC, np.nan) for e in val], "--", color=colour,
                    label=f"{curve.name}: EPE FD")
        chosen_ax = selection_axes.get(curve.best_metric, val_ax)
        if chosen_ax is not val_ax:
            chosen_ax.plot(val_steps, [e.get(curve.best_metric, np.nan) for e in val], color=colour, marker="o", ms=3, label=curve.name)
        if (best := best_val_entry(curve)) is not None:
            stars.append((chosen_ax, offset + best["step"], best[curve.best_metric], colour,
                          f"{curve.name}: best.pt (step {offset + best['step']}, by {curve.best_metric})"))
    for ax, step, value, colour, label in stars:
        ax.plot([step], [value], "*", color=colour, mec="black", ms=14, zorder=10, clip_on=False, label=label)
    for ax, title in zip(axes, titles):
        ax.set(xlabel="optimizer step", title=title)
    for ax in loss_axes.values():
        ax.set(ylabel="training loss")
        ax.set_yscale("log")
    val_ax.set(ylabel="metres")
    for metric, ax in selection_axes.items():
        ax.set(ylabel=metric)
    if layout.rate_panel:
        axes[-1].set(ylabel="learning rate")
    per_epoch = {_steps_per_epoch(curve.entries) for curve in curves}
    if len(per_epoch) == 1 and (spe := per_epoch.pop()) and not any(curve.start_step for curve in curves):
        for ax in axes:
            top = ax.secondary_xaxis("top", functions=(lambda step, spe=spe: step / spe, lambda epoch, spe=spe: epoch * spe))
            top.set_xlabel("epoch", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    fig.tight_layout()
    return _save(fig, path)


__all__ = [
    "BACKGROUND", "DISTANCE_SPLITS", "ERROR_COLOURS", "MAX_ERROR_M", "MIN_POINTS_PER_BIN", "BevPanel", "CurveLayout", "DistanceCurve", "TrainingCurve",
    "best_val_entry", "bev_comparison_rows", "bev_flow_figure", "colour_wheel", "drawn_errors", "error_by_distance_figure", "flow_colours",
    "moving_focus", "rebin", "scene_speed_scale", "smoothed", "training_curves_figure",
]
