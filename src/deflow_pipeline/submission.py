"""The AV2 scene-flow challenge format: per-pair submission files, evaluation masks, the packed archive.

A submission file ``<log_id>/<t0>.feather`` holds the full flow (float16) and ``is_dynamic`` of the rows of sweep t0
the mask selects, written by av2's ``write_output_file``. Masks come from the official archive (test split) or are
made as av2's ``make_mask_files`` does. :class:`SubmissionArchive` reads anyone's archive and :class:`AnnotationFiles`
a folder of av2's annotation files, each frame checked as av2's validator checks it, so a wrong file is an error
that names it.
"""

from __future__ import annotations

import contextlib
import io
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from av2.evaluation.scene_flow.make_submission_archive import make_submission_archive
from av2.evaluation.scene_flow.utils import write_output_file
from numpy.typing import NDArray

from deflow_pipeline.contracts.mask_archive import MaskArchive, check_mask_file
from deflow_pipeline.contracts.pairs import FramePair, av2_rigid_flow_m
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.labelling.labels import DYNAMIC_THRESHOLD_M
from deflow_pipeline.metrics.official import GroundTruthRows, SubmittedRows, official_subset, submission_rows
from deflow_pipeline.metrics.scoring import evaluation_points_of
from deflow_pipeline.store import atomic_path

SUBMISSION_ZIP = "submission.zip"
MASKS_ZIP = "masks.zip"


def submission_pairs(pairs_by_log: dict[str, list[int]], official_masks: MaskArchive | None) -> set[tuple[str, int]]:
    """The pairs that go into the submission: the official mask archive's, else av2's every-5th rule."""
    if official_masks is None:
        return official_subset(list(pairs_by_log.items()))
    ours = {(log_id, t0) for log_id, timestamps in pairs_by_log.items() for t0 in timestamps}
    missing = sorted(official_masks.frames - ours)
    if missing:
        raise InputError(official_masks.path, f"asks for {len(missing)} pair(s) the data does not have, first {missing[0]}")
    return official_masks.frames


def write_submission_file(
    pair: FramePair, residual_m: NDArray[np.float32], full_flow_m: NDArray[np.float32] | None,
    official_masks: MaskArchive | None, submission_dir: Path, masks_dir: Path,
) -> None:
    """One pair's prediction in the challenge format (float16 flow, bool is_dynamic; the masked rows only).

    ``submission_dir`` is the log's folder; without official masks, the pair's mask goes to ``masks_dir``.
    """
    if official_masks is not None:
        if full_flow_m is None:
            raise PipelineError("official masks cover ground points too: the full flow is needed (full_flow: true)")
        mask = official_masks.mask(pair.log_id, pair.sweep0.timestamp_ns, pair.sweep0.num_points_raw)
        residual_raw = np.zeros((pair.sweep0.num_points_raw, 3), dtype=np.float32)
        residual_raw[pair.pc0_index] = residual_m
        rows = SubmittedRows(full_flow_m[mask].astype(np.float16),
                             np.linalg.norm(residual_raw[mask], axis=1) >= DYNAMIC_THRESHOLD_M)
    else:
        points = evaluation_points_of(pair)
        # The rows the evaluation scores for this residual (one definition: official.submission_rows); pc0_index
        # is ascending, so they are in file order, as av2's mask.
        rows = submission_rows(points, residual_m)
        mask = np.zeros(pair.sweep0.num_points_raw, dtype=bool)
        mask[pair.pc0_index[points.evaluated]] = True
        pd.DataFrame({"mask": mask}).to_feather(masks_dir / f"{pair.sweep0.timestamp_ns}.feather")
    # av2's writer puts the file at <output_dir>/<log_id>/<timestamp>.feather: aim it at our temporary folder.
    write_output_file(rows.flow_m, rows.is_dynamic, (submission_dir.name, pair.sweep0.timestamp_ns), submission_dir.parent)


def full_flow(pair: FramePair, residual_m: np.ndarray) -> np.ndarray:
    """AV2's full flow of every row of sweep file t0, from the store: av2's float32 rigid flow for all (as its
    annotation files have it), plus the residual for the kept points, in float32 (what the submission files then
    hold as float16); NaN for rows with non-finite coordinates."""
    full = av2_rigid_flow_m(pair.sweep0, pair.ego1_SE3_ego0_av2)
    full[~pair.sweep0.is_finite] = np.nan
    full[pair.pc0_index] = full[pair.pc0_index] + np.asarray(residual_m, dtype=np.float32)
    return full


def pack_submission(artifact_path: Path, official_masks: MaskArchive | None) -> list[Path]:
    """masks.zip (unless official masks are given), then submission.zip through av2's validator."""
    mask_zip = official_masks.path if official_masks is not None else None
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


FLOW_COLUMNS = ("flow_tx_m", "flow_ty_m", "flow_tz_m")  # av2.evaluation.scene_flow.constants.FLOW_COLUMNS
ANNOTATION_COLUMNS = ("category_indices", "is_close", "is_dynamic", "is_valid", *FLOW_COLUMNS)


#: The members a submission archive may hold: av2's test split evaluates about 6,000 frames, its val split fewer.
MAX_SUBMISSION_MEMBERS = 100_000


def frame_file_bound_bytes(rows: int) -> int:
    """The most a frame file of ``rows`` points can take uncompressed: four columns of at most 8 bytes a row
    (av2's float16 and bool take 7 bytes; float32 or float64 is refused by dtype after reading) and 64 KiB of
    Arrow's schema, metadata and padding."""
    return 32 * rows + (64 << 10)


def _frame_name(log_id: str, timestamp_ns: int) -> str:
    return f"{log_id}/{timestamp_ns}.feather"


def _frames_of(names: list[str], where: Path) -> set[tuple[str, int]]:
    frames = set()
    for name in names:
        log_id, _, file = name.rpartition("/")
        stem = file.removesuffix(".feather")
        if not log_id or "/" in log_id or not file.endswith(".feather") or not stem.isdigit():
            raise InputError(where, f"member {name!r} is not <log_id>/<timestamp_ns>.feather")
        frames.add((log_id, int(stem)))
    return frames


def _read_frame(where: Path, name: str, source: Any, columns: tuple[str, ...], rows: int) -> pd.DataFrame:
    """One frame file, with the columns and row count asked for; any problem names the file and the frame."""
    try:
        frame = pd.read_feather(source)
    except (OSError, ValueError) as error:  # pyarrow's ArrowInvalid is a ValueError
        raise InputError(where, f"{name} is not a feather file ({type(error).__name__}: {str(error)[:200]})") from None
    missing = [column for column in columns if column not in frame.columns]
    if missing:
        raise InputError(where, f"{name} lacks column(s) {', '.join(missing)} (has {', '.join(map(str, frame.columns))})")
    if len(frame) != rows:
        raise InputError(where, f"{name} has {len(frame)} rows, the frame {rows} evaluated points: made with another "
                                "mask or from other data")
    return frame


def _require_dtype(where: Path, name: str, frame: pd.DataFrame, columns: tuple[str, ...], dtype: Any) -> None:
    for column in columns:
        if frame[column].dtype != dtype:
            raise InputError(where, f"{name}: column {column} is {frame[column].dtype}, av2's format needs {np.dtype(dtype)}")


class SubmissionArchive:
    """A submission archive in av2's format (this project's, the authors' code's, any leaderboard entry's).

    Members ``<log_id>/<timestamp_ns>.feather`` hold, for the rows of av2's evaluation mask, ``flow_tx_m``,
    ``flow_ty_m``, ``flow_tz_m`` (float16, full flow: ego motion included) and ``is_dynamic`` (bool).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "submission archive not found")
        if not zipfile.is_zipfile(self.path):
            with open(self.path, "rb") as handle:
                starts_as_zip = handle.read(4) == b"PK\x03\x04"
            if starts_as_zip:  # its members' headers are there, the directory at its end is not
                raise InputError(self.path, "a zip archive cut short: it starts as one but has no end record (a copy or "
                                            "download that stopped); copy or make it again")
            raise InputError(self.path, "not a zip archive (a submission is av2's <log_id>/<timestamp_ns>.feather files, zipped)")
        try:
            self._zip = zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, OSError) as error:
            raise InputError(self.path, f"a damaged zip archive ({error})") from None
        if len(self._zip.infolist()) > MAX_SUBMISSION_MEMBERS:
            raise InputError(self.path, f"holds {len(self._zip.infolist()):,} members; a submission has one per evaluated frame "
                                        f"(av2's test split: about 6,000), at most {MAX_SUBMISSION_MEMBERS:,} are read")
        self.frames = _frames_of([name for name in self._zip.namelist() if not name.endswith("/")], self.path)

    def require(self, frames: set[tuple[str, int]]) -> None:
        """Every evaluated frame must have a prediction (av2's evaluator would skip it and score the rest)."""
        missing = sorted(frames - self.frames)
        if missing:
            raise InputError(self.path, f"has no prediction for {len(missing)} of the {len(frames)} evaluated frames, "
                                        f"first {_frame_name(*missing[0])}")

    def read(self, log_id: str, timestamp_ns: int, rows: int) -> SubmittedRows:
        name = _frame_name(log_id, timestamp_ns)
        limit = frame_file_bound_bytes(rows)
        declared = self._zip.getinfo(name).file_size
        if declared > limit:  # refused before a byte is inflated: a 1.5 MB archive can declare gigabytes
            raise InputError(self.path, f"{name} declares {declared:,} bytes uncompressed; a frame of {rows:,} evaluated points "
                                        f"takes at most {limit:,}: not a submission file")
        try:
            with self._zip.open(name) as member:
                content = member.read(limit + 1)  # zipfile stops at the declared size; this bounds it once more
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as error:  # a damaged archive: a bad CRC, truncated data
            raise InputError(self.path, f"{name} cannot be read from the archive ({type(error).__name__}: {error}): "
                                        "the archive is damaged; make it again") from None
        frame = _read_frame(self.path, name, io.BytesIO(content), (*FLOW_COLUMNS, "is_dynamic"), rows)
        _require_dtype(self.path, name, frame, FLOW_COLUMNS, np.float16)
        _require_dtype(self.path, name, frame, ("is_dynamic",), np.bool_)
        flow = frame[list(FLOW_COLUMNS)].to_numpy()
        bad = int((~np.isfinite(flow).all(axis=1)).sum())
        if bad:  # av2's metrics would skip a NaN row (a better score) or overflow on an infinite one
            raise InputError(self.path, f"{name}: {bad} of {len(flow)} rows have a NaN or infinite flow: a submission's "
                                        "flows must be finite")
        return SubmittedRows(flow, frame["is_dynamic"].to_numpy())

    def close(self) -> None:
        self._zip.close()


class AnnotationFiles:
    """A folder of av2's annotation files (``make_annotation_files``): ``<log_id>/<timestamp_ns>.feather`` with,
    per evaluated point, the full flow (float16), ``category_indices``, ``is_dynamic``, ``is_close``, ``is_valid``."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError(self.path, "annotations folder not found (av2's make_annotation_files output)")
        names = sorted(file.relative_to(self.path).as_posix() for file in self.path.rglob("*.feather"))
        if not names:
            raise InputError(self.path, "holds no annotation files (<log_id>/<timestamp_ns>.feather)")
        self.frames = _frames_of(names, self.path)

    def read(self, log_id: str, timestamp_ns: int, rows: int) -> GroundTruthRows:
        name = _frame_name(log_id, timestamp_ns)
        frame = _read_frame(self.path, name, self.path / name, ANNOTATION_COLUMNS, rows)
        _require_dtype(self.path, name, frame, FLOW_COLUMNS, np.float16)
        _require_dtype(self.path, name, frame, ("is_close", "is_dynamic", "is_valid"), np.bool_)
        return GroundTruthRows(flow_m=frame[list(FLOW_COLUMNS)].to_numpy(), category=frame["category_indices"].to_numpy().astype(np.uint8),
                               is_dynamic=frame["is_dynamic"].to_numpy(), is_close=frame["is_close"].to_numpy(),
                               is_valid=frame["is_valid"].to_numpy())


__all__ = [
    "MASKS_ZIP", "SUBMISSION_ZIP", "AnnotationFiles", "SubmissionArchive", "check_mask_file", "pack_submission",
    "submission_pairs", "write_submission_file"
]  # fmt: skip
