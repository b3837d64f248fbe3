"""Figures of the eval report (matplotlib, no display needed): bird's-eye-view flow, error by distance, training curves.

Flow colours follow the optical-flow convention the paper's figures use: the hue is the direction of the
residual flow in the x-y plane, the saturation its speed (white = static), on a dark background so that
static points stay visible. A colour wheel in each image gives the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from deflow_pipeline.store import atomic_path  # noqa: E402
from deflow_pipeline.summary import RunSummary  # noqa: E402

BACKGROUND = "#1b1b1b"
SPEED_FOR_FULL_COLOUR_M = 1.0  # metres per pair (10 m/s): full saturation at and above


def flow_colours(flow_m: NDArray[np.floating], full_speed_m: float = SPEED_FOR_FULL_COLOUR_M) -> NDArray[np.float64]:
    """RGB (N, 3) for flows (N, 3): hue from the x-y direction, saturation from the speed."""
    flow = np.asarray(flow_m, dtype=np.float64)
    hue = (np.arctan2(flow[:, 1], flow[:, 0]) / (2 * np.pi)) % 1.0
    saturation = np.clip(np.linalg.norm(flow[:, :2], axis=1) / full_speed_m, 0.0, 1.0)
    return mcolors.hsv_to_rgb(np.stack([hue, saturation, np.ones_like(hue)], axis=1))


def _colour_wheel(ax: Any, full_speed_m: float) -> None:
    grid = np.linspace(-1.0, 1.0, 101)
    x, y = np.meshgrid(grid, grid)
    flows = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) * full_speed_m
    image = flow_colours(flows, full_speed_m).reshape(101, 101, 3)
    image[np.hypot(x, y) > 1.0] = mcolors.to_rgb(BACKGROUND)
    ax.imshow(image, origin="lower", extent=(-1, 1, -1, 1))
    ax.set_xlabel(f"edge: {full_speed_m * 10:g} m/s", fontsize=6, color="white", labelpad=1)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, facecolor=fig.get_facecolor())
    plt.close(fig)
    return path


def bev_flow_figure(
    path: Path,
    points_ego0_m: NDArray[np.floating],
    panels: list[tuple[str, NDArray[np.floating], str]],
    title: str,
    extent_m: float = 50.0,
    max_error_m: float = 0.5,
) -> Path:
    """One row of bird's-eye views of the same points; each panel is (title, values, kind).

    kind ``flow``: values are (N, 3) residual flows, coloured by the wheel; kind ``error``: values are (N,)
    end-point errors in metres, coloured from purple to yellow up to ``max_error_m``.
    """
    points = np.asarray(points_ego0_m)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.6), squeeze=False, facecolor=BACKGROUND)
    for ax, (name, values, kind) in zip(axes[0], panels):
        ax.set_facecolor(BACKGROUND)
        if kind == "flow":
            ax.scatter(points[:, 0], points[:, 1], c=flow_colours(values), s=0.4, linewidths=0, rasterized=True)
            inset = ax.inset_axes((0.76, 0.02, 0.22, 0.22))
            _colour_wheel(inset, SPEED_FOR_FULL_COLOUR_M)
        else:
            shown = ax.scatter(points[:, 0], points[:, 1], c=np.clip(values, 0, max_error_m), cmap="viridis", vmin=0,
                               vmax=max_error_m, s=0.4, linewidths=0, rasterized=True)
            bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02)
            bar.set_label("end-point error (m)", color="white", fontsize=8)
            bar.ax.tick_params(colors="white", labelsize=7)
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
        ax.set_aspect("equal")
        ax.set_title(name, color="white", fontsize=9)
        ax.tick_params(colors="#9a9a9a", labelsize=7)
        ax.set_xlabel("x (m, ego frame t0)", color="#9a9a9a", fontsize=7)
    fig.suptitle(title, color="white", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def error_by_distance_figure(path: Path, runs: list[RunSummary], bin_m: float) -> Path:
    """Mean EPE against distance from the ego vehicle, per run; dashed: labelled-dynamic points only."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for index, run in enumerate(runs):
        colour = f"C{index}"
        for dynamic, style in ((None, "-"), (True, "--")):
            bins: dict[float, list[float]] = {}
            for row in run.error_by_distance:
                if dynamic is not None and row.dynamic != dynamic:
                    continue
                entry = bins.setdefault(row.from_m + bin_m / 2, [0.0, 0.0])
                entry[0] += row.epe_m * row.points
                entry[1] += row.points
            if not bins:
                continue
            centres = sorted(bins)
            label = run.name + (" (dynamic points)" if dynamic else "")
            ax.plot(centres, [bins[c][0] / bins[c][1] for c in centres], style, color=colour, marker="o", ms=3, label=label)
    ax.set_xlabel("distance from the ego vehicle (m, x-y plane)")
    ax.set_ylabel("mean end-point error (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Error against distance (official evaluation points)")
    fig.tight_layout()
    return _save(fig, path)


def training_curves_figure(path: Path, curves: dict[str, list[dict[str, Any]]]) -> Path:
    """Training loss and validation EPE 3-way against the step, one line per run (metrics.jsonl entries)."""
    fig, (loss_ax, val_ax) = plt.subplots(1, 2, figsize=(10, 4))
    for index, (name, entries) in enumerate(curves.items()):
        train = [e for e in entries if e.get("kind") == "train"]
        val = [e for e in entries if e.get("kind") == "val" and e.get("EPE 3-Way Average") is not None]
        loss_ax.plot([e["step"] for e in train], [e["loss"] for e in train], color=f"C{index + 1}", label=name)
        val_ax.plot([e["step"] for e in val], [e["EPE 3-Way Average"] for e in val], color=f"C{index + 1}", marker="o",
                    ms=3, label=f"{name}: EPE 3-way")
        val_ax.plot([e["step"] for e in val], [e.get("EPE/Foreground/Dynamic", np.nan) for e in val], "--",
                    color=f"C{index + 1}", label=f"{name}: EPE FD")
    loss_ax.set(xlabel="optimizer step", ylabel="training loss", title="Training loss")
    val_ax.set(xlabel="optimizer step", ylabel="metres", title="Validation (av2 metrics)")
    for ax in (loss_ax, val_ax):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)
