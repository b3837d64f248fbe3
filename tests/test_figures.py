"""The report's figures, drawn from arrays alone: their scale, layout and what they leave out."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np

from deflow_pipeline.evaluation.figures import (
    MIN_POINTS_PER_BIN,
    BevPanel,
    DistanceCurve,
    TrainingCurve,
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


def test_a_bev_figure_has_a_row_per_run_and_panels_of_one_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-40, 40, (2000, 3))
    flow = rng.normal(0, 0.3, (2000, 3))
    runs = [[BevPanel("labels", flow, "flow"), BevPanel(f"{name}: prediction", flow * 0.9, "flow"),
             BevPanel(f"{name}: error", np.linalg.norm(flow * 0.1, axis=1), "error")] for name in ("a", "b")]
    image = matplotlib.image.imread(bev_flow_figure(tmp_path / "bev.png", points, runs, "log 1, pair 0 at 0.00 s", 0.5,
                                                    focus_xy_m=(10.0, -5.0)))
    height, width = image.shape[:2]
    # 2 runs of 3 panels, each with its row of zooms below (an inset once hid a quarter of every panel): 4 rows
    assert 1.1 < height / width < 1.7, height / width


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
    path = error_by_distance_figure(tmp_path / "d.png", [DistanceCurve("a:best", bins, 25.6)], 5, max_distance_m=50)
    assert path.is_file() and matplotlib.image.imread(path).shape[1] > 500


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
    assert width > 2.8 * height  # three panels: loss, validation, learning rate
