"""The documentation's links lead somewhere: every relative link of README.md and docs/*.md names a file that
exists (and, into a Markdown file, a heading it has), and every document a pipeline file or a docstring of the
package names exists."""

from __future__ import annotations

import json
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def heading_anchor(title: str) -> str:
    """The anchor a Markdown renderer gives a heading (GitHub's rule: lower case, punctuation dropped, spaces to
    hyphens)."""
    return re.sub(r"[^\w\- ]", "", title.strip().lower().replace("`", "")).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    found, fenced = set(), False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (heading := re.match(r"#{1,6} (.*)", line)):
            found.add(heading_anchor(heading[1]))
    return found


def test_every_relative_link_of_the_readme_and_docs_leads_to_a_file_and_heading() -> None:
    dead = []
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            path = (doc.parent / file) if file else doc
            if not path.exists():
                dead.append(f"{doc.relative_to(REPO)}: {target} (no such file)")
            elif anchor and path.suffix == ".md" and anchor not in anchors(path):
                dead.append(f"{doc.relative_to(REPO)}: {target} (no such heading)")
    assert not dead, "\n".join(dead)


def test_every_document_a_pipeline_file_or_module_names_exists() -> None:
    named = re.compile(r"docs/[\w.-]+\.md")
    sources = [*sorted((REPO / "pipelines").rglob("*.yaml")), *sorted((REPO / "src").rglob("*.py")), REPO / "Makefile"]
    dead = [f"{source.relative_to(REPO)}: {name}" for source in sources for name in named.findall(source.read_text())
            if not (REPO / name).exists()]
    assert not dead, "\n".join(dead)


def test_nothing_a_reader_follows_cites_a_folder_beside_the_clone() -> None:
    """A user's clone has nothing beside it: the code, docs, pipeline files and tests cite the repository's own files
    or a public repository by file, never ``../shared`` (a developer's notes, absent from every clone)."""
    sources = [*DOCS, *sorted((REPO / "pipelines").rglob("*.yaml")), *sorted((REPO / "src").rglob("*.py")),
               *sorted((REPO / "bench").glob("*")), *sorted((REPO / "tests" / "fixtures").glob("*.md")), REPO / "Makefile",
               REPO / "data_manifest.yaml", REPO / "pyproject.toml"]
    cited = [f"{source.relative_to(REPO)}:{number}" for source in sources if source.is_file()
             for number, line in enumerate(source.read_text(errors="replace").splitlines(), 1) if "../shared" in line]
    assert not cited, "\n".join(cited)


def test_the_anchor_rule_reads_headings_as_the_readme_links_them() -> None:
    assert heading_anchor("The benchmark: the paper's ablations on synthetic data") == "the-benchmark-the-papers-ablations-on-synthetic-data"
    assert heading_anchor("DeltaFlow (multi-frame)") == "deltaflow-multi-frame"
    assert heading_anchor("`make demo` and `make test`") == "make-demo-and-make-test"


def _bench_module(name: str):  # type: ignore[no-untyped-def]
    """A bench/ script as a module (bench/ is scripts, not a package: each imports its neighbours by name)."""
    import importlib.util
    import sys

    for module in ("cpu_matrix", name):
        if module not in sys.modules:
            spec = importlib.util.spec_from_file_location(module, REPO / "bench" / f"{module}.py")
            assert spec is not None and spec.loader is not None
            sys.modules[module] = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(sys.modules[module])
    return sys.modules[name]


def test_the_readmes_demo_table_is_the_measured_one_and_the_check_would_catch_a_stale_one() -> None:
    """Round four: the README's demo table was typed in, and stale on the very CPU kind it was measured on."""
    demo = _bench_module("demo_figures")
    record = json.loads((REPO / "docs" / "demo-figures.json").read_text())
    assert demo.readme_block() == demo.table(record), "README.md's demo table: run `python bench/demo_figures.py write`"
    reference = record["settings"][record["reference"]]
    assert demo.outside(reference, record) == [] and demo.outside(record.get("timed_figures", reference), record) == []
    # The figures the README gave before (34d8e35, "demo DeFlow (AMD EPYC, 2 threads)"), held to today's tolerances.
    stale = {"EPE 3-Way Average": 0.1858, "EPE/Foreground/Dynamic": 0.4752, "Dynamic IoU": 0.583,
             "Bucketed mean dynamic normalized EPE": 0.905}
    shifted = json.loads(json.dumps(reference))
    shifted["demo_val"]["model"].update(stale)
    assert demo.outside(shifted, record), "the check passes a table that is not what the demo gives"
    # One figure moved past its tolerance is one line naming it.
    tolerance = demo.tolerances(record)["excerpt"]["model"]["EPE/Foreground/Dynamic"]
    moved = json.loads(json.dumps(reference))
    moved["excerpt"]["model"]["EPE/Foreground/Dynamic"] += 1.5 * tolerance
    (line,) = demo.outside(moved, record)
    assert line.startswith("demo DeFlow, the real excerpt pair: EPE FD"), line
