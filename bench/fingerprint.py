"""Fingerprint of the artifacts a run of the pipeline writes: ids and file contents, without what may change.

Runs, through the command line of the installed package, the demo's data stages (synth, preprocess of the
demo's train and val splits), 6 steps of the demo's training, and the ego-motion infer and eval of the demo's
val split, into a fresh store;
then prints (or writes with --output) one JSON: per artifact (stage/id) the SHA-256 of each file's content.
What legitimately differs between two runs of the same request is left out: timestamps and durations
in manifests and records, the code version (git commit) in every file that records it, zip member times,
and the store's own path where a file records it (config.json of train and infer artifacts).
Two fingerprints that are equal prove two code versions write the same artifacts, byte for byte otherwise.

    python bench/fingerprint.py --output new.json
    python bench/fingerprint.py --compare old.json new.json
    python bench/fingerprint.py --data-stages --pinned-ids tests/pinned_ids.json   # what CI runs

``--pinned-ids`` also checks that each artifact id the file pins for the demo is the id this run made (the ids
hash configs and input ids, never file contents, so they are the same on every machine); file contents are
compared between two code versions on one machine (``--compare``), since synthetic points may round
differently on another CPU.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd

from deflow_pipeline.contracts.logfile import register_plugins

register_plugins()  # the files are Blosc2-compressed: h5py reads them only with hdf5plugin's filters registered

REPO = Path(__file__).resolve().parents[1]
#: Keys whose values say when or by which commit something ran, not what it holds.
VOLATILE_KEYS = {"created", "updated", "finished", "seconds", "code_version", "traceback", "size_bytes", "pairs_per_s", "wall_time", "elapsed_s",
                 "host_peak_rss_mib", "gpu_memory_peak_mib"}  # memory peaks: what the machine did, not what was made
STEPS = [
    ["synth", "--dataset", "demo", "--jobs", "2"],
    ["preprocess", "--dataset", "demo", "--split", "train", "--jobs", "2"],
    ["preprocess", "--dataset", "demo", "--split", "val", "--jobs", "2"],
    ["train", "--config", "pipelines/demo.yaml", "--max-steps", "6", "--device", "cpu"],
    ["infer", "--data", "demo/val", "--checkpoint", "ego-motion"],
    ["eval", "--data", "demo/val", "--subset", "all"],
]


_store_root = ""


def _scrub(value: Any) -> Any:
    if isinstance(value, dict):
        if {"path", "sha256", "size_bytes"} <= set(value):
            # A file entry of a manifest or item record: files that record the code version or the store's
            # path have another hash each run; every file's content is compared on its own, scrubbed.
            return {"path": value["path"]}
        return {k: _scrub(v) for k, v in value.items() if k not in VOLATILE_KEYS}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    if isinstance(value, str) and value.startswith("{") and "git_commit" in value:
        return "<code version>"
    if isinstance(value, str) and _store_root and _store_root in value:
        return value.replace(_store_root, "<store>")
    return value


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _h5_digest(path: Path) -> str:
    parts: list[str] = []
    with h5py.File(path, "r") as handle:
        def attrs(obj: Any) -> str:
            return json.dumps({k: _scrub(v.tolist() if isinstance(v, np.ndarray) else
                                         (v.item() if isinstance(v, np.generic) else v))
                               for k, v in sorted(obj.attrs.items())}, sort_keys=True, default=str)

        parts.append("/:" + attrs(handle))

        def visit(name: str, obj: Any) -> None:
            parts.append(f"{name}:{attrs(obj)}")
            if isinstance(obj, h5py.Dataset):
                parts.append(f"{name}:{obj.dtype.str}:{obj.shape}:{obj.compression}:{_digest(obj[()].tobytes())}")

        handle.visititems(visit)
    return _digest("\n".join(parts).encode())


def file_digest(path: Path) -> str:
    if path.suffix == ".h5":
        return _h5_digest(path)
    if path.suffix in (".json", ".jsonl"):
        lines = [line for line in path.read_text().splitlines() if line.strip()]
        if path.suffix == ".jsonl":
            return _digest(json.dumps([_scrub(json.loads(line)) for line in lines], sort_keys=True).encode())
        return _digest(json.dumps(_scrub(json.loads(path.read_text())), sort_keys=True).encode())
    if path.suffix == ".zip":
        with zipfile.ZipFile(path) as archive:
            members = sorted((info.filename, _digest(archive.read(info))) for info in archive.infolist())
        return _digest(json.dumps(members).encode())
    if path.suffix == ".md":
        return _digest("\n".join(line for line in path.read_text().splitlines() if "code " not in line).encode())
    if path.suffix == ".pt":  # a checkpoint: its tensors and training state, not the code version it records
        import torch

        payload = torch.load(path, map_location="cpu", weights_only=True)
        parts = [f"{k}:{v.dtype}:{tuple(v.shape)}:{_digest(v.numpy().tobytes())}" for k, v in sorted(payload["state_dict"].items())]
        parts += [json.dumps(_scrub(payload.get("source", {})), sort_keys=True),
                  str(payload.get("training", {}).get("step")), str(payload.get("training", {}).get("best_value"))]
        return _digest("\n".join(parts).encode())
    if path.suffix == ".parquet":
        return _digest(pd.read_parquet(path).to_csv(index=False).encode())
    return _digest(path.read_bytes())


def fingerprint(store: Path) -> dict[str, dict[str, str]]:
    global _store_root
    _store_root = str(store.resolve())
    result: dict[str, dict[str, str]] = {}
    for manifest in sorted(store.glob("*/*/manifest.json")):
        artifact = manifest.parent
        # Lock files hold who held the lock last (a process id), not content.
        files = sorted(p for p in artifact.rglob("*") if p.is_file() and not p.name.startswith(".") and p.suffix != ".lock"
                       and "slurm" not in p.relative_to(artifact).parts)
        result[f"{artifact.parent.name}/{artifact.name}"] = {p.relative_to(artifact).as_posix(): file_digest(p) for p in files}
    return result


def run(store: Path, steps: list[list[str]]) -> dict[str, dict[str, str]]:
    executable = Path(sys.executable).parent / "deflow-pipeline"
    for step in steps:
        command = [str(executable), "--store", str(store), "--data-manifest", str(REPO / "data_manifest.yaml"), *step]
        done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(step)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return fingerprint(store)


def compare(old: dict[str, dict[str, str]], new: dict[str, dict[str, str]]) -> list[str]:
    problems = [f"artifact only in the first: {key}" for key in sorted(set(old) - set(new))]
    problems += [f"artifact only in the second: {key}" for key in sorted(set(new) - set(old))]
    for key in sorted(set(old) & set(new)):
        for name in sorted(set(old[key]) | set(new[key])):
            if old[key].get(name) != new[key].get(name):
                problems.append(f"{key}/{name}: {'differs' if name in old[key] and name in new[key] else 'only in one'}")
    return problems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, help="write the fingerprint here (default: print it)")
    parser.add_argument("--store", type=Path, help="run into this store (default: a temporary folder)")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"), help="compare two fingerprint files")
    parser.add_argument("--data-stages", action="store_true", help="only the demo's data stages (synth, preprocess)")
    parser.add_argument("--pinned-ids", type=Path, help="a JSON file whose 'demo' entry pins these artifacts' ids")
    args = parser.parse_args()
    if args.compare:
        old, new = (json.loads(path.read_text()) for path in args.compare)
        problems = compare(old, new)
        files = sum(len(v) for v in new.values())
        print(f"{len(new)} artifacts, {files} files: " + ("identical" if not problems else f"{len(problems)} difference(s)"))
        for line in problems:
            print("  " + line)
        raise SystemExit(1 if problems else 0)
    with tempfile.TemporaryDirectory() as folder:
        made = run(args.store or Path(folder) / "store", STEPS[:3] if args.data_stages else STEPS)
    printed = json.dumps(made, indent=1, sort_keys=True)
    if args.pinned_ids:
        pinned = json.loads(args.pinned_ids.read_text())["demo"]
        ids = {key.split("/")[0]: set() for key in made}
        for key in made:
            ids[key.split("/")[0]].add(key.split("/")[1])
        wrong = {name: value for name, value in pinned.items() if value not in ids.get(name.split()[0], set())}
        if wrong:
            raise SystemExit(f"pinned ids not made ({args.pinned_ids}): {wrong}; made: {sorted(made)}. A changed id is a "
                             "decision: write it in docs/decisions.md and update the file")
        print(f"{len(pinned)} pinned ids made", file=sys.stderr)
    if args.output:
        args.output.write_text(printed + "\n")
    else:
        print(printed)


if __name__ == "__main__":
    main()
