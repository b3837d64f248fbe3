"""The pair builder and the full-flow export at library level: a raw AV2 log in, arrays out, no store."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import VAL_LOG, VAL_LOG_ID

from deflow_pipeline.av2_rigid import rigid_flow_float32
from deflow_pipeline.contracts.av2log import LIDAR_SUBDIR, AV2Log, read_lidar_sweep
from deflow_pipeline.contracts.pairs import FramePair, iter_pairs, write_log_pairs
from deflow_pipeline.geometry import SE3, SweepRows
from deflow_pipeline.labelling.frame_pairs import iter_log_pairs
from deflow_pipeline.specs import PreprocessConfig
from deflow_pipeline.submission import full_flow


@pytest.fixture(scope="module")
def built() -> FramePair:
    (pair,) = list(iter_log_pairs(AV2Log.open(VAL_LOG, labelled=True), PreprocessConfig(dataset="av2-sample", split="val")))
    return pair


def test_the_builder_makes_a_whole_labelled_pair_and_the_contract_keeps_it_as_it_is(built: FramePair, tmp_path: Path) -> None:
    pair = built
    assert pair.labels is not None and pair.av2_truth is not None and pair.challenge2024 is not None
    sweep = read_lidar_sweep(VAL_LOG / LIDAR_SUBDIR / f"{pair.sweep0.timestamp_ns}.feather", pair.sweep0.timestamp_ns)
    assert pair.sweep0.num_points_raw == sweep.num_points_raw and 0.2 * sweep.num_points_raw < len(pair.pc0_index) < sweep.num_points_raw
    assert np.all(np.diff(pair.pc0_index) > 0)  # sweep-file order, as av2's masks
    moved = SE3.from_matrix(pair.ego1_SE3_ego0).transform_points(pair.pc0_ego0_m.astype(np.float64))
    np.testing.assert_allclose(pair.pc0_ego1_m, moved, atol=1e-4)  # pc0 in the ego frame of t1
    # av2's float32 composition of the same poses: its float32 city translations move it by up to ~1 mm (av2's SE3_from_frame casts city poses to float32)
    assert 0 < np.abs(pair.ego1_SE3_ego0_av2 - pair.ego1_SE3_ego0).max() < 2e-3

    write_log_pairs(tmp_path / "log.h5", {"log_id": VAL_LOG_ID}, [pair])
    (stored,) = list(iter_pairs(tmp_path / "log.h5"))
    for name in ("pc0_ego0_m", "pc0_ego1_m", "pc1_ego1_m", "pc0_index", "pc1_index", "ego1_SE3_ego0", "ego1_SE3_ego0_av2"):
        np.testing.assert_array_equal(getattr(stored, name), getattr(pair, name), err_msg=name)
    for part in ("labels", "av2_truth", "challenge2024"):
        for field in dataclasses.fields(getattr(pair, part)):
            np.testing.assert_array_equal(getattr(getattr(stored, part), field.name), getattr(getattr(pair, part), field.name),
                                          err_msg=f"{part}.{field.name}")


def test_full_flow_gives_every_raw_row_av2s_rigid_flow_and_the_kept_points_their_residual(built: FramePair, tmp_path: Path) -> None:
    """From the store's whole sweep alone: the raw sweep file is read here only to hold it to av2's own arithmetic."""
    write_log_pairs(tmp_path / "log.h5", {"log_id": VAL_LOG_ID}, [built])
    (pair,) = list(iter_pairs(tmp_path / "log.h5", parts=()))
    residual = np.zeros((len(pair.pc0_index), 3), np.float32)
    residual[:, 0] = 0.25
    full = full_flow(pair, residual)
    sweep = read_lidar_sweep(VAL_LOG / LIDAR_SUBDIR / f"{pair.sweep0.timestamp_ns}.feather", pair.sweep0.timestamp_ns)
    rigid = np.full((sweep.num_points_raw, 3), np.nan, np.float32)
    rigid[sweep.row_index] = rigid_flow_float32(pair.ego1_SE3_ego0_av2, sweep.xyz_ego_m, SweepRows(sweep.row_index, sweep.num_points_raw))
    kept = np.zeros(sweep.num_points_raw, bool)
    kept[pair.pc0_index] = True
    assert full.shape == (sweep.num_points_raw, 3) and full.dtype == np.float32 and (~kept).sum() > 1000
    np.testing.assert_array_equal(full[~kept], rigid[~kept])  # ground points: av2's float32 rigid flow, as its files
    np.testing.assert_array_equal(full[kept], rigid[kept] + residual)  # the kept points: plus the prediction
