"""The one scaffold of the per-log HDF5 files (pairs, predictions, pseudo-labels), at library level: no store."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from deflow_pipeline.contracts.logfile import LogFileFormat
from deflow_pipeline.contracts.pairs import PAIRS_FILE
from deflow_pipeline.contracts.predictions import (
    PREDICTIONS_FILE,
    PairPrediction,
    open_predictions_file,
    read_prediction,
    write_log_predictions,
)
from deflow_pipeline.contracts.pseudolabels import PSEUDOLABELS_FILE
from deflow_pipeline.errors import InputError
from deflow_pipeline.settings.formats import PAIRS_SCHEMA_VERSION, PREDICTIONS_SCHEMA_VERSION, PSEUDOLABELS_SCHEMA_VERSION

BLOSC2_FILTER_ID = "32026"  # HDF5's registered filter id of Blosc2: the default codec of every per-log file


@pytest.mark.parametrize("fmt", [PAIRS_FILE, PREDICTIONS_FILE, PSEUDOLABELS_FILE], ids=lambda fmt: fmt.what)
def test_every_per_log_file_has_the_same_frame_codec_and_version_check(fmt: LogFileFormat, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    arrays = {"points": rng.normal(size=(500, 3)).astype(np.float32), "empty": np.zeros((0, 3), np.float32)}
    paths = [tmp_path / "a.h5", tmp_path / "b.h5"]
    for path in paths:
        with fmt.create(path, {"log_id": "log", "artifact_id": "0123456789abcdef"}) as writer:
            writer.add("100", arrays, {"timestamp_ns_0": 100}, small={"pose": np.eye(4)})
            writer.add("200", arrays)
    assert paths[0].read_bytes() == paths[1].read_bytes()  # no creation times: the same content, the same bytes
    with fmt.open(paths[0]) as handle:
        assert handle.attrs["schema_version"] == fmt.schema_version and handle.attrs["num_pairs"] == 2
        assert list(handle) == ["100", "200"] and int(handle["100"].attrs["timestamp_ns_0"]) == 100
        with fmt.group(paths[0], handle, "100") as group:
            np.testing.assert_array_equal(group["points"][()], arrays["points"])
            assert BLOSC2_FILTER_ID in group["points"]._filters and group["points"].chunks == (500, 3)
            assert not group["pose"]._filters and group["empty"].shape == (0, 3)
        with pytest.raises(InputError, match=f"a.h5: has no {fmt.group_noun} at t0 = 300"), fmt.group(paths[0], handle, "300"):
            pass
    with h5py.File(paths[1], "r+") as handle:
        handle.attrs["schema_version"] = fmt.schema_version + 1
    with pytest.raises(InputError, match=f"b.h5: {fmt.what} schema version {fmt.schema_version + 1}, this code reads"):
        fmt.open(paths[1])


def test_the_contracts_carry_their_own_schema_versions(tmp_path: Path) -> None:
    assert (PAIRS_FILE.schema_version, PREDICTIONS_FILE.schema_version, PSEUDOLABELS_FILE.schema_version) == (
        PAIRS_SCHEMA_VERSION, PREDICTIONS_SCHEMA_VERSION, PSEUDOLABELS_SCHEMA_VERSION)
    prediction = PairPrediction(100, 200, np.ones((4, 3), np.float32), np.ones(4, bool), 6, np.zeros((6, 3), np.float32))
    path = tmp_path / "log.h5"
    assert write_log_predictions(path, {"log_id": "log"}, [prediction]) == 1
    with open_predictions_file(path) as handle:
        read = read_prediction(path, "100", handle, full_flow=True)
    assert read.full_flow_m is not None and read.num_points_raw_0 == 6 and np.array_equal(read.flow_residual_m, prediction.flow_residual_m)
