"""Writing files safely: every file under a temporary name, renamed into place when complete (a killed run
leaves no file that looks finished); a full disk as one clear error; JSON that round-trips; file hashes."""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import functools
import hashlib
import json
import math
import os
import platform
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import PipelineError

TMP_MARKER = ".tmp-"
#: This machine in a temporary's name (a store may be shared by the nodes of a cluster). No dot: what follows
#: the final name's own suffix must stay one extension, as some writers derive content from the name's stem
#: (torch.save names the records inside a checkpoint after it: the bytes must not depend on the writer).
HOST = re.sub(r"[^A-Za-z0-9-]", "-", platform.node())[:64] or "host"
#: A temporary's writer, as its name records it: ``.<name>.tmp-<8 hex>-<pid>@<host>``.
_WRITER = re.compile(rf"{re.escape(TMP_MARKER)}[0-9a-f]{{8}}-(\d+)@([A-Za-z0-9-]+)$")
#: A temporary whose writer cannot be asked (another machine's, or named by an older version) is stale when
#: untouched this long: far longer than any one file takes to write.
STALE_AFTER_S = 24 * 3600.0


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


class DiskFullError(PipelineError):
    """No space left where a file is written: say where, and that a re-run after freeing space resumes."""

    def __init__(self, path: Path, detail: str = "") -> None:
        super().__init__(f"no space left on the device of {Path(path).parent} while writing {path}{detail}; "
                         "free some space and run the same command again (finished items are kept)")


#: Room kept free beyond a writer's estimate (metadata, the manifest, other processes).
FREE_SPACE_MARGIN_BYTES = 16 << 20


def require_free_space(path: Path, needed_bytes: int) -> None:
    """Refuse to start writing ``path`` unless its filesystem has ``needed_bytes`` free.

    For writers that cannot fail cleanly on a full disk (HDF5 may crash the process): check before.
    """
    folder = Path(path).parent
    while not folder.exists():
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < needed_bytes:
        raise DiskFullError(path, f" ({free / 2**20:.1f} MiB free, about {needed_bytes / 2**20:.1f} MiB needed)")


def symbolic_links(folder: Path) -> list[Path]:
    """Every symbolic link inside ``folder``, none followed (a linked folder is listed, not entered)."""
    links = []
    for inside, subfolders, names in os.walk(folder):
        links += [Path(inside) / name for name in (*subfolders, *names) if (Path(inside) / name).is_symlink()]
    return sorted(links)


def _remove_quietly(path: Path) -> None:
    # Best effort, on the way out of an error: a failure to clean up (a read-only store) must not hide
    # the error that got us here. What is left is a temporary no stage trusts; the item's next run removes it.
    with contextlib.suppress(OSError):
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def temporary_path(final_path: Path) -> Path:
    """A fresh temporary name beside ``final_path`` that records its writer (process and machine), so that a later
    run can tell the temporary of a killed run from one being written (:func:`temporary_is_stale`)."""
    return final_path.with_name(f".{final_path.name}{TMP_MARKER}{uuid.uuid4().hex[:8]}-{os.getpid()}@{HOST}")


def temporary_is_stale(path: Path, now_s: float | None = None) -> bool:
    """Whether no live process writes the temporary ``path``: its writer (on this machine) is gone; or, for one
    whose writer cannot be asked, it is untouched for :data:`STALE_AFTER_S`."""
    writer = _WRITER.search(path.name)
    if writer is not None and writer[2] == HOST:
        return not process_alive(int(writer[1]))
    try:
        age_s = (time.time() if now_s is None else now_s) - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age_s > STALE_AFTER_S


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, killed and not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc (not Linux): the signal test is all there is
    return state != "Z"


@contextlib.contextmanager
def atomic_path(final_path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final_path``; on success fsync it and rename it into place. On any error it is
    removed and ``final_path`` left as it was; a full disk is a :class:`DiskFullError` naming the file."""
    tmp_path = temporary_path(final_path)
    try:
        final_path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp_path
        with open(tmp_path, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp_path, final_path)
    except OSError as error:
        _raise_clearly(error, final_path)
        raise
    finally:
        _remove_quietly(tmp_path)


@contextlib.contextmanager
def atomic_dir(final_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``final_dir``; on success it replaces ``final_dir`` whole."""
    tmp_dir = temporary_path(final_dir)
    try:
        final_dir.parent.mkdir(parents=True, exist_ok=True)
        yield tmp_dir
        if final_dir.exists():
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
    except OSError as error:
        _raise_clearly(error, final_dir)
        raise
    finally:
        _remove_quietly(tmp_dir)


def _raise_clearly(error: OSError, path: Path) -> None:
    """A full disk or a store that cannot be written is the user's to fix: one line that names the file."""
    if error.errno == errno.ENOSPC:
        raise DiskFullError(path) from None
    if error.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        raise PipelineError(f"{path}: cannot be written ({error.strerror}): this store is read-only here; run where "
                            "it can be written, or use another --store") from None


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinite float as None: strict JSON (browsers, jq) has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    return value


def json_text(value: Any, indent: int | None = 2) -> str:
    """Strict JSON with sorted keys (NaN and inf as null)."""
    return json.dumps(json_safe(value), indent=indent, sort_keys=True, allow_nan=False)


def write_json(path: Path, value: Any) -> None:
    atomic_write_text(path, json_text(value) + "\n")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@functools.lru_cache(maxsize=4096)
def _sha256_of(path: str, size_bytes: int, mtime_ns: int) -> str:
    """A file's hash, hashed once per process for one (size, modification time)."""
    return file_sha256(Path(path))


def remove_stage_temporaries(folder: Path) -> int:
    """Delete the temporaries of stage files (``.<name>.tmp-*`` in an artifact's ``folder``) a killed run left.

    Call under the artifact's lock: stage files are written under it, so none of these is being written now.
    """
    removed = 0
    for path in folder.glob(f".*{TMP_MARKER}*"):
        _remove_quietly(path)
        removed += 1
    return removed


def remove_stale_temporaries(folder: Path) -> int:
    """Delete every temporary under an artifact's ``folder`` that no live process writes (see :func:`temporary_is_stale`):
    what killed runs left, also of items that are done and never redone. Returns how many."""
    removed = 0
    for inside, subfolders, files in os.walk(folder):
        for name in [*subfolders, *files]:
            if name.startswith(".") and TMP_MARKER in name and temporary_is_stale(Path(inside) / name):
                _remove_quietly(Path(inside) / name)
                removed += 1
        subfolders[:] = [name for name in subfolders if TMP_MARKER not in name]  # a temporary folder is one
    return removed


def remove_temporaries(final_paths: list[Path]) -> int:
    """Delete the temporaries a killed run left for these final paths (an item's own, by the process about to redo it:
    never another shard's file); return how many."""
    removed = 0
    for final_path in final_paths:
        for path in final_path.parent.glob(f".{final_path.name}{TMP_MARKER}*"):
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
            removed += 1
    return removed
