"""The AV2 scene-flow challenge format: per-pair submission files, evaluation masks, the packed archive.

A submission file ``<log_id>/<t0>.feather`` holds, for the rows of sweep file t0 that the evaluation mask
selects, the full flow as float16 and ``is_dynamic``; av2's own ``write_output_file`` writes it. The mask of a
pair comes from the official mask archive (the test split) or is made here exactly as av2's
``make_mask_files`` makes it (non-ground points within ``|x|, |y| <= 50 m``). ``submission.zip`` is packed and
checked by av2's ``make_submission_archive``.
"""

from __future__ import annotations

import contextlib
import io
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
from av2.evaluation.scene_flow.make_submission_archive import make_submission_archive
from av2.evaluation.scene_flow.utils import write_output_file
from numpy.typing import NDArray

from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.labels import DYNAMIC_THRESHOLD_M
from deflow_pipeline.metrics.official import evaluation_points, official_subset, submitted_flow
from deflow_pipeline.pairs import FramePair
from deflow_pipeline.store import atomic_path

SUBMISSION_ZIP = "submission.zip"
MASKS_ZIP = "masks.zip"


def check_mask_file(path: Path) -> Path:
    """The official av2 mask archive, or a clear error if it is not one."""
    if not path.is_file():
        raise InputError(path, "mask_file not found (the official av2 scene-flow mask archive, a .zip)")
    if not zipfile.is_zipfile(path):
        raise InputError(path, "mask_file is not a zip archive")
    with zipfile.ZipFile(path) as masks:
        if not any(name.endswith(".feather") for name in masks.namelist()):
            raise InputError(path, "holds no masks (<log_id>/<timestamp_ns>.feather): a submission would be empty")
    return path


def submission_pairs(pairs_by_log: dict[str, list[int]], official_masks: Path | None) -> set[tuple[str, int]]:
    """The pairs that go into the submission: the official mask archive's, else av2's every-5th rule."""
    if official_masks is None:
        return official_subset(list(pairs_by_log.items()))
    ours = {(log_id, t0) for log_id, timestamps in pairs_by_log.items() for t0 in timestamps}
    with zipfile.ZipFile(official_masks) as masks:
        names = [name for name in masks.namelist() if name.endswith(".feather")]
    wanted = set()
    for name in names:
        log_id, _, stem = name.rpartition("/")
        if not stem[: -len(".feather")].isdigit():
            raise InputError(official_masks, f"member {name!r} is not <log_id>/<timestamp_ns>.feather")
        wanted.add((log_id, int(stem[: -len(".feather")])))
    missing = sorted(wanted - ours)
    if missing:
        raise InputError(official_masks, f"asks for {len(missing)} pair(s) the data does not have, first {missing[0]}")
    return wanted


def write_submission_file(
    pair: FramePair, residual_m: NDArray[np.float32], full_flow_m: NDArray[np.float32] | None,
    official_masks: Path | None, submission_dir: Path, masks_dir: Path,
) -> None:
    """One pair's prediction in the challenge format (float16 flow, bool is_dynamic; the masked rows only).

    ``submission_dir`` is the log's folder; without official masks, the pair's mask goes to ``masks_dir``.
    """
    if official_masks is not None:
        if full_flow_m is None:
            raise PipelineError("official masks cover ground points too: the full flow is needed (full_flow: true)")
        with zipfile.ZipFile(official_masks) as masks:
            mask = pd.read_feather(masks.open(f"{pair.log_id}/{pair.timestamp_ns_0}.feather")).to_numpy().astype(bool).ravel()
        if len(mask) != pair.num_points_raw_0:
            raise InputError(official_masks, f"mask of {pair.log_id}/{pair.timestamp_ns_0} has {len(mask)} rows, "
                                             f"the sweep {pair.num_points_raw_0}")
        residual_raw = np.zeros((pair.num_points_raw_0, 3), dtype=np.float32)
        residual_raw[pair.pc0_index] = residual_m
        flow, residual_rows = full_flow_m[mask], residual_raw[mask]
    else:
        assert pair.pc0_ego0_m is not None and pair.ego1_SE3_ego0_av2 is not None, "read the pair with av2's convention"
        points = evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2)
        use = points.evaluated  # pc0_index is ascending, so these rows are in file order, as av2's mask
        flow, residual_rows = submitted_flow(points.rigid_flow_m[use], residual_m[use]), residual_m[use]
        mask = np.zeros(pair.num_points_raw_0, dtype=bool)
        mask[pair.pc0_index[use]] = True
        pd.DataFrame({"mask": mask}).to_feather(masks_dir / f"{pair.timestamp_ns_0}.feather")
    # av2's writer puts the file at <output_dir>/<log_id>/<timestamp>.feather: aim it at our temporary folder.
    write_output_file(flow, np.linalg.norm(residual_rows, axis=1) >= DYNAMIC_THRESHOLD_M,
                      (submission_dir.name, pair.timestamp_ns_0), submission_dir.parent)


def pack_submission(artifact_path: Path, official_masks: Path | None) -> list[Path]:
    """masks.zip (unless official masks are given), then submission.zip through av2's validator."""
    mask_zip = official_masks
    written: list[Path] = []
    if mask_zip is None:
        mask_zip = artifact_path / MASKS_ZIP
        with atomic_path(mask_zip) as tmp:
            with zipfile.ZipFile(tmp, "w") as archive:
                for path in sorted((artifact_path / "masks").glob("*/*.feather")):
                    archive.write(path, arcname=f"{path.parent.name}/{path.name}")
            canonical_zip(tmp)
        written.append(mask_zip)
    output = artifact_path / SUBMISSION_ZIP
    messages = io.StringIO()
    with atomic_path(output) as tmp:
        with contextlib.redirect_stdout(messages):  # av2 prints its progress and its verdict
            valid = make_submission_archive(str(artifact_path / "submission"), str(mask_zip), str(tmp))
        if not valid:
            problem = messages.getvalue().strip().splitlines()
            raise PipelineError(f"{output}: av2's submission check failed: {problem[-1] if problem else 'no reason given'}")
        canonical_zip(tmp)
    written.append(output)
    return written


#: The member time of every zip this project writes: the same content gives the same bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def canonical_zip(path: Path) -> None:
    """Rewrite a zip with its members sorted and one fixed time, keeping names, bytes and compression."""
    with zipfile.ZipFile(path) as source:
        members = sorted(source.infolist(), key=lambda info: info.filename)
        contents = [(info, source.read(info)) for info in members]
    with zipfile.ZipFile(path, "w") as target:
        for info, data in contents:
            canonical = zipfile.ZipInfo(info.filename, date_time=ZIP_TIME)
            canonical.compress_type = info.compress_type
            canonical.external_attr = 0o644 << 16
            target.writestr(canonical, data)


__all__ = ["MASKS_ZIP", "SUBMISSION_ZIP", "check_mask_file", "pack_submission", "submission_pairs", "write_submission_file"]
