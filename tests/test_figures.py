"""The report's figures, drawn from arrays alone: their scale, layout and what they leave out."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np

from deflow_pipeline.evaluation.figures import (
    MIN_POINTS_PER_BIN,
    CurveLayout,
    DistanceCurve,
    TrainingCurve,
    bev_comparison_rows,
    bev_flow_figure,
    colour_wheel,
    drawn_errors,
    error_by_distance_figure,
    flow_colours,
    moving_focus,
    scene_speed_scale,
    training_curves_figure,
)
from deflow_pipeline.evaluation.summary import DistanceBin


def test_the_colour_scale_tells_a_walking_pedestrian_from_a_car_and_keeps_the_middlebury_directions() -> None:
    rng = np.random.default_rng(0)
    cars = np.c_[rng.normal(0.8, 0.02, 900), np.zeros(900), np.zeros(900)]  # 8 m/s, a metre per pair is 10 m/s
    walkers = np.c_[rng.normal(0.1, 0.01, 100), np.zeros(100), np.zeros(100)]  # 1 m/s
    scale = scene_speed_scale(np.r_[cars, walkers, np.zeros((5000, 3))])
    assert 0.75 < scale < 0.9  # full colour at the cars' speed: the walkers a pale shade, not the same colour
    car, walker = flow_colours(np.array([[0.8, 0, 0], [0.1, 0, 0]]), scale)
    assert car[0] > 0.9 and car[1] < 0.3 and walker.min() > 0.8  # red to the right; the walker nearly white
    assert len(colour_wheel()) == 55 and np.allclose(flow_colours(np.array([[0.0, 0.0, 0.0]]), scale), 1.0)


def test_a_bev_figure_shows_the_labels_once_the_baseline_each_runs_epe_and_their_difference(tmp_path: Path) -> None:
    """Issue 44: the labels were drawn once per run, no panel gave its pair's EPE, the baseline had no row, the points
    no metric scores were not drawn, and two runs could only be compared by eye."""
    rng = np.random.default_rng(1)
    points = rng.uniform(-40, 40, (2000, 3))
    flow = rng.normal(0, 0.3, (2000, 3))
    a, b = flow * 0.9, flow * 0.5
    rows = bev_comparison_rows(flow, "ego-motion", [("a", a, None), ("b", b, (-32.0, 32.0, -32.0, 32.0))])
    assert [[panel.kind for panel in row] for row in rows] == [["flow"] * 3, ["error"] * 3, ["difference"]]
    assert [panel.title for panel in rows[0]] == ["labels (residual flow)", "a: prediction", "b: prediction"]
    error_a, error_b = np.linalg.norm(flow * 0.1, axis=1), np.linalg.norm(flow * 0.5, axis=1)
    assert rows[1][0].title == f"ego-motion: error, EPE {np.linalg.norm(flow, axis=1).mean():.3f} m"
    assert rows[1][1].title == f"a: error, EPE {error_a.mean():.3f} m" and np.allclose(rows[1][2].values, error_b)
    assert np.allclose(rows[2][0].values, error_a - error_b) and rows[2][0].title.startswith("a − b: error, -0.")
    assert len(bev_comparison_rows(flow, "ego-motion", [])) == 2  # the baseline alone: its labels and its error
    unscored = rng.uniform(-50, 50, (500, 3))
    image = matplotlib.image.imread(bev_flow_figure(tmp_path / "bev.png", points, rows, "log 1, pair 0 at 0.00 s", 0.5,
                                                    focus_xy_m=(10.0, -5.0), unscored_ego0_m=unscored))
    height, width = image.shape[:2]
    # 3 rows of panels (3, 3, 1), each with its row of zooms below: 6 rows of 3 columns
    assert 1.6 < height / width < 2.4, height / width


def test_a_zero_error_stands_out_from_the_background_and_a_large_one_from_a_small_one() -> None:
    """Near-zero errors were viridis' dark purple on the dark grey background: the static structure vanished."""
    from matplotlib.colors import to_rgb

    from deflow_pipeline.evaluation.figures import BACKGROUND, ERROR_COLOURS

    def luminance(rgb: tuple[float, ...]) -> float:
        return 0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]

    background, zero, top = to_rgb(BACKGROUND), ERROR_COLOURS(0.0)[:3], ERROR_COLOURS(1.0)[:3]
    assert luminance(zero) - luminance(background) > 0.35
    assert top[0] > 0.8 and top[1] < 0.2  # red at the scale's top, grey at its bottom


def test_the_distance_figure_leaves_out_bins_too_small_to_mean_anything(tmp_path: Path) -> None:
    bins = tuple(DistanceBin(from_m=d, to_m=d + 1, dynamic=False, points=count, epe_m=epe)
                 for d, count, epe in ((3, 10_000, 0.05), (20, 10_000, 0.08), (45, MIN_POINTS_PER_BIN - 1, 5.0)))
    drawn = drawn_errors(bins, np.arange(0.0, 51.0, 5.0), None)
    assert np.isfinite(drawn[[0, 4]]).all() and np.isnan(drawn[9])  # 49 points at 45 m: a gap, not a spike to 5 m
    path = error_by_distance_figure(tmp_path / "d.png", [DistanceCurve("a:best", bins, (-25.6, 25.6, -25.6, 25.6))], 5, max_distance_m=50)
    assert path.is_file() and matplotlib.image.imread(path).shape[1] > 500


def test_the_distance_figure_splits_static_points_and_draws_the_grid_as_the_square_it_is(tmp_path: Path, monkeypatch) -> None:
    """Its grid edge was a line at the grid's half side (32 m), as if the grid were a disc: the square's corners
    reach 45 m. And the static points, most of the error of a good model, had no line of their own."""
    from deflow_pipeline.evaluation import figures

    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    bins = tuple(DistanceBin(from_m=d, to_m=d + 1, dynamic=dynamic, points=1000, epe_m=0.01 + d / 1000 + dynamic * 0.1)
                 for d in range(0, 50) for dynamic in (False, True))
    curve = DistanceCurve("a:best", bins, (-32.0, 32.0, -32.0, 32.0))
    assert curve.grid_edge_m == (32.0, float(np.hypot(32.0, 32.0)))
    error_by_distance_figure(tmp_path / "d.png", [curve], 5)
    top = drawn[0].axes[0]
    assert [line.get_label() for line in top.get_lines()] == ["a:best (all points)", "a:best (dynamic points)", "a:best (static points)"]
    (band,) = [patch for patch in top.patches]
    x0, x1 = band.get_x(), band.get_x() + band.get_width()
    assert (x0, round(x1, 2)) == (32.0, 45.25) and "corners at 45 m" in " ".join(text.get_text() for text in top.texts)


def test_the_zoom_finds_where_most_movers_are() -> None:
    rng = np.random.default_rng(2)
    ground = rng.uniform(-50, 50, (20_000, 3))
    car = rng.normal((22.0, -7.0, 0.5), 0.6, (400, 3))  # a car's points, a few pixels in a 100 m view
    walker = rng.normal((-30.0, 12.0, 0.5), 0.2, (30, 3))
    flow = np.r_[np.zeros((20_000, 3)), np.tile([0.8, 0.0, 0.0], (400, 1)), np.tile([0.1, 0.0, 0.0], (30, 1))]
    x, y = moving_focus(np.r_[ground, car, walker], flow)  # type: ignore[misc]
    assert abs(x - 22.0) < 2.5 and abs(y + 7.0) < 2.5
    assert moving_focus(ground, np.zeros((20_000, 3))) is None


def test_the_training_curves_show_the_learning_rate_and_the_epoch(tmp_path: Path) -> None:
    entries = [{"kind": "train", "step": k, "epoch": (k - 1) // 10, "loss": 1.0 / k, "learning_rate": 2e-4 * (1 - k / 40)}
               for k in range(1, 41)] + [{"kind": "val", "step": 10 * e, "epoch": e - 1, "EPE 3-Way Average": 0.3 / e} for e in (1, 2, 3, 4)]
    path = training_curves_figure(tmp_path / "curves.png", [TrainingCurve("demo:best", entries, "EPE 3-Way Average")])
    height, width = matplotlib.image.imread(path).shape[:2]
    assert width > 2.4 * height  # three panels: loss, validation, learning rate


def _run(rate: float, loss_scale: float = 1.0, init_step: int = 0, bucketed: bool = False) -> list[dict[str, object]]:
    start = [{"kind": "start", "init_step": init_step}] if init_step else []
    return start + [{"kind": "train", "step": k, "epoch": 0, "loss": loss_scale / k, "learning_rate": rate} for k in range(1, 21)] + [
        {"kind": "val", "step": s, "EPE 3-Way Average": 0.3 / s, "EPE/Foreground/Dynamic": 0.5 / s,
         **({"Bucketed Mean Dynamic Normalized EPE": 1.0 / s} if bucketed else {})} for s in (5, 10, 15, 20)]


def test_the_training_curves_tell_runs_apart_by_rate_loss_and_the_metric_best_pt_was_chosen_by(tmp_path: Path, monkeypatch) -> None:
    """A 4e-4 run beside its 1e-4 fine-tune was titled "learning rate 0.0001 throughout"; a SeFlow loss shared the
    axis of a supervised one; the legends covered the data; a best.pt chosen by the 2024 metric was a bare line."""
    from deflow_pipeline.evaluation import figures

    two_rates = [TrainingCurve("a", _run(4e-4), "EPE 3-Way Average"), TrainingCurve("a ft", _run(1e-4, init_step=20), "EPE 3-Way Average")]
    assert CurveLayout.of(two_rates).titles() == ["Training loss", "Validation (av2 metrics)", "Learning rate"]
    one_rate = [TrainingCurve("a", _run(1e-4), "EPE 3-Way Average"), TrainingCurve("b", _run(1e-4), "EPE 3-Way Average")]
    assert CurveLayout.of(one_rate).titles() == ["Training loss", "Validation (av2 metrics); learning rate 0.0001 throughout"]
    mixed = [TrainingCurve("sup", _run(2e-4), "EPE 3-Way Average", "deflow"),
             TrainingCurve("self", _run(2e-4, 30.0, bucketed=True), "Bucketed Mean Dynamic Normalized EPE", "seflow")]
    assert CurveLayout.of(mixed).titles() == ["Training loss (deflow)", "Training loss (seflow)",
                                              "Validation (av2 metrics); learning rate 0.0002 throughout",
                                              "best.pt chosen by Bucketed Mean Dynamic Normalized EPE"]
    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    training_curves_figure(tmp_path / "c.png", mixed)
    training_curves_figure(tmp_path / "t.png", two_rates)
    selection = drawn[0].axes[3]
    (star,) = [line for line in selection.get_lines() if line.get_marker() == "*"]
    assert list(star.get_xdata()) == [20] and list(star.get_ydata()) == [1.0 / 20] and "by Bucketed" in star.get_label()
    for ax in drawn[0].axes[:4]:  # each legend below its panel, off the data
        legend = ax.get_legend()
        assert legend is not None and legend.get_window_extent().y1 <= ax.get_window_extent().y0 + 1
    fine_tune = [line for line in drawn[1].axes[1].get_lines() if line.get_marker() == "*" and "a ft" in line.get_label()]
    assert len(fine_tune) == 1 and list(fine_tune[0].get_xdata()) == [40] and fine_tune[0].get_zorder() >= 10
