"""What the store's integrity checks cost; prints one JSON object.

- SHA-256 speed (MiB/s) on a file in the page cache: what `deflow-pipeline verify` and any re-hash cost;
- the cheap check (size and modification time, the check every run and every consumer makes) per file;
- a re-hash after a file's time changed (a copy, a touch, an edit);
- the scan for symbolic links a stage makes of its artifact before it writes, per 1,000 files;
- the check that a pairs file's members read nothing from another file (once per file opened), against reading a
  pair, on the real excerpt preprocessed into a temporary store;
- the store's bytes per pair against the authors' layout (export-osf's files of the same logs) on a synthetic
  workload (2 val logs x 16 sweeps, generator seed 3, 6 movers, 600 azimuth steps), and what a 5-frame window
  costs there: the sweep groups it opens and the time to read it.

    python bench/store.py [--mib 256] [--files 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from deflow_pipeline.store import FileEntry, file_sha256
from deflow_pipeline.store.files import symbolic_links


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mib", type=int, default=256, help="size of the hashed file")
    parser.add_argument("--files", type=int, default=2000, help="files for the cheap check")
    args = parser.parse_args()
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        big = root / "big.bin"
        big.write_bytes(os.urandom(args.mib << 20))
        file_sha256(big)  # into the page cache
        started = time.perf_counter()
        digest = file_sha256(big)
        results["sha256_mib_per_s"] = round(args.mib / (time.perf_counter() - started), 1)

        entries = []
        for k in range(args.files):
            path = root / f"f{k}.bin"
            path.write_bytes(b"x" * 1024)
            stat = path.stat()
            entries.append(FileEntry(path.name, stat.st_size, file_sha256(path), stat.st_mtime_ns))
        started = time.perf_counter()
        assert all(entry.problem(root) is None for entry in entries)
        results["cheap_check_us_per_file"] = round((time.perf_counter() - started) / args.files * 1e6, 2)

        stat = big.stat()
        entry = FileEntry(big.name, stat.st_size, digest, stat.st_mtime_ns - 1)  # its time differs: hashed again
        started = time.perf_counter()
        assert entry.problem(root) is None
        results["rehash_on_changed_time_s_per_gib"] = round((time.perf_counter() - started) / args.mib * 1024, 2)

        started = time.perf_counter()
        assert symbolic_links(root) == []
        results["symlink_scan_ms_per_1000_files"] = round((time.perf_counter() - started) / args.files * 1e6, 2)
        results.update(_hdf5_checks(root / "store"))
        results.update(_store_size(root / "size"))
    print(json.dumps(results, indent=2))


def _hdf5_checks(store: Path, repeats: int = 20) -> dict[str, float]:
    from deflow_pipeline.contracts.logfile import storage_outside
    from deflow_pipeline.contracts.pairs import open_pairs_file, read_pair
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.workspace import Workspace

    manifest = Path(__file__).resolve().parents[1] / "data_manifest.yaml"
    run = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(store, manifest))
    (path,) = sorted((run.artifact_path / "data").glob("*.h5"))
    with open_pairs_file(path) as handle:
        (first, second) = sorted(handle, key=int)
        read_pair(path, first, handle)
        started = time.perf_counter()
        for _ in range(repeats):
            read_pair(path, first, handle)  # two groups, each checked
        pair_ms = (time.perf_counter() - started) / repeats * 1e3
        started = time.perf_counter()
        for _ in range(repeats):
            assert storage_outside(handle, first) is None and storage_outside(handle, second) is None
        check_ms = (time.perf_counter() - started) / repeats / 2 * 1e3
    test = preprocess(PreprocessConfig(dataset="av2-sample", split="test"), Workspace.at(store, manifest))
    (unlabelled,) = sorted((test.artifact_path / "data").glob("*.h5"))
    return {"read_pair_ms": round(pair_ms, 2), "storage_check_ms_per_group": round(check_ms, 3),
            # A sweep as the store holds it (the README's disk table scales these to AV2's splits): the excerpt's.
            "excerpt_labelled_sweep_mib": round(_group_bytes(path, first) / 2**20, 3),
            "excerpt_unlabelled_sweep_mib": round(_group_bytes(unlabelled, first) / 2**20, 3)}


def _group_bytes(path: Path, group: str) -> int:
    """The bytes a sweep's group takes in its file: its datasets' storage, subgroups included."""
    import h5py

    sizes: list[int] = []
    with h5py.File(path, "r") as handle:
        handle[group].visititems(lambda _, node: sizes.append(node.id.get_storage_size()) if isinstance(node, h5py.Dataset) else None)
    return sum(sizes)


def _store_size(root: Path, repeats: int = 20) -> dict[str, float]:
    import yaml

    from deflow_pipeline.contracts import pairs
    from deflow_pipeline.contracts.pairs import open_pairs_file, read_index, read_window, window_pairs
    from deflow_pipeline.osf import export_osf
    from deflow_pipeline.references import resolve_data
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.stages.synth import synth
    from deflow_pipeline.store import Store
    from deflow_pipeline.workspace import Workspace

    generator = {"seed": 3, "logs": {"val": 2}, "sweeps_per_log": 16, "num_moving_agents": 6, "lidar": {"azimuth_steps": 600}}
    root.mkdir(parents=True)
    (root / "manifest.yaml").write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"size": {"kind": "synthetic", "generator": generator}}}))
    workspace = Workspace.at(Store(root / "store"), root / "manifest.yaml")
    synth("size", workspace)
    run = preprocess(PreprocessConfig(dataset="size", split="val"), workspace)
    index = read_index(run.artifact_path)
    ours = sum(path.stat().st_size for path in (run.artifact_path / "data").glob("*.h5"))
    exported = export_osf(resolve_data("size/val", workspace), root / "osf")
    theirs = sum(path.stat().st_size for path in exported.split_dir.glob("*.h5"))
    window = window_pairs(index, 5).iloc[0]
    path = run.artifact_path / str(window["file"])
    opened: list[str] = []
    with open_pairs_file(path) as handle:
        original, pairs.PAIRS_FILE = pairs.PAIRS_FILE, _Counting(pairs.PAIRS_FILE, opened)  # type: ignore[assignment]
        try:
            read_window(path, str(window["group"]), 5, handle)
        finally:
            pairs.PAIRS_FILE = original
        started = time.perf_counter()
        for _ in range(repeats):
            read_window(path, str(window["group"]), 5, handle)
        window_ms = (time.perf_counter() - started) / repeats * 1e3
    from deflow_pipeline.kernel import RunOptions
    from deflow_pipeline.specs import EvalConfig
    from deflow_pipeline.stages import eval as eval_stage
    from deflow_pipeline.stages import evaluate

    read: list[str] = []
    original_read = eval_stage.read_pair
    eval_stage.read_pair = lambda path, name, *a, **k: read.append(name) or original_read(path, name, *a, **k)  # type: ignore[assignment]
    evaluate(EvalConfig(data="size/val", runs=[], bev_pairs=0), workspace, RunOptions(device="cpu"))  # its predictions first
    shutil.rmtree(root / "store" / "eval")
    read.clear()
    started = time.perf_counter()
    evaluate(EvalConfig(data="size/val", runs=[], bev_pairs=0), workspace, RunOptions(device="cpu"))
    eval_s = time.perf_counter() - started
    eval_stage.read_pair = original_read  # type: ignore[assignment]
    return {"store_bytes_per_pair": round(ours / len(index)), "authors_layout_bytes_per_pair": round(theirs / len(index)),
            "store_to_authors_bytes": round(ours / theirs, 3), "window5_groups_opened": len(opened),
            "window5_read_ms": round(window_ms, 2), "eval_pairs": len(index), "eval_pairs_read": len(read),
            "eval_ego_motion_official_subset_s": round(eval_s, 2)}


class _Counting:
    """A pairs file format that counts the groups a read opens."""

    def __init__(self, inner, opened: list[str]) -> None:  # type: ignore[no-untyped-def]
        self.inner, self.opened = inner, opened

    def group(self, path, handle, name):  # type: ignore[no-untyped-def]
        self.opened.append(name)
        return self.inner.group(path, handle, name)


if __name__ == "__main__":
    main()
