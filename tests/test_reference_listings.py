"""The authors' state-dict listings the tests hold our models to (``tests/fixtures/authors_state_dicts.json``) are
the ones a developer's reference notes give, where those notes sit beside the clone (CI has them).

The fixture is what every other test reads, so a clone alone runs them all; this test only says the fixture was
copied without a slip. Each listing is parsed from the notes' Markdown tables here, independently of the fixture.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from conftest import SHARED, authors_layout

DEFLOW_NOTES = SHARED / "docs" / "reference-state-dict.md"
DELTAFLOW_NOTES = SHARED / "docs" / "reference-state-dict-deltaflow.md"


def _notes(path: Path) -> str:
    if not path.is_file():
        if os.environ.get("DEFLOW_REQUIRE_CROSSCHECK"):  # CI: the notes are beside the clone, so this must run
            raise FileNotFoundError(path)
        pytest.skip(f"the reference notes {path} are not beside this clone (the fixture is what the tests use)")
    return path.read_text()


def _shape(text: str) -> tuple[int, ...]:
    return tuple(int(n) for n in re.findall(r"\d+", text))


def test_the_deflow_listings_are_the_notes_tables() -> None:
    gru_part, linear_part = _notes(DEFLOW_NOTES).split("## FastFlow3D head")
    row = re.compile(r"\| `([^`]+)` \| \(([^)]*)\) \|")
    gru = {key: _shape(shape) for key, shape in row.findall(gru_part)}
    linear = {k: v for k, v in gru.items() if not k.startswith("head.")} | {key: _shape(shape) for key, shape in row.findall(linear_part)}
    assert (len(gru), len(linear)) == (156, 150)
    assert authors_layout("deflow_gru") == gru and authors_layout("deflow_linear") == linear


def _deltaflow_table(body: str) -> dict[str, tuple[int, ...]]:
    keys: dict[str, tuple[int, ...]] = {}
    for name, shape in re.findall(r"^\| `([^`]+)`(?: \+ `\.num_batches_tracked`)? \| ([^|]+) \|", body, re.MULTILINE):
        if not name.startswith(("pc2voxel", "backbone", "flowdecoder")) or not shape.strip().startswith("("):
            continue  # the summary table's rows: counts, not shapes
        if "{" in name:  # a BatchNorm's four tensors and its counter in one row
            stem = name[: name.index("{")]
            for part in ("weight", "bias", "running_mean", "running_var"):
                keys[stem + part] = _shape(shape.split("×")[0])
            keys[stem + "num_batches_tracked"] = ()
        else:
            keys[name] = _shape(shape)
    return keys


def test_the_deltaflow_listings_are_the_notes_tables() -> None:
    text = _notes(DELTAFLOW_NOTES)
    gru_at = text.index("### GRU head variant")
    point, gru_head = _deltaflow_table(text[:gru_at]), _deltaflow_table(text[gru_at:])
    assert (len(point), len(gru_head)) == (316, 15)
    assert authors_layout("deltaflow_point") == point and authors_layout("deltaflow_gru_head") == gru_head
