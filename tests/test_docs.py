"""The documentation's links lead somewhere: every relative link of README.md and docs/*.md names a file that
exists (and, into a Markdown file, a heading it has), and every document a pipeline file or a docstring of the
package names exists."""

from __future__ import annotations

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
    named = re.compile(r"(\.\./shared/)?(docs/[\w.-]+\.md)")
    sources = [*sorted((REPO / "pipelines").rglob("*.yaml")), *sorted((REPO / "src").rglob("*.py")), REPO / "Makefile"]
    dead = []
    for source in sources:
        for shared, name in named.findall(source.read_text()):
            if not ((REPO.parent / "shared" if shared else REPO) / name).exists() and not (shared and not (REPO.parent / "shared").exists()):
                dead.append(f"{source.relative_to(REPO)}: {shared}{name}")
    assert not dead, "\n".join(dead)


def test_the_anchor_rule_reads_headings_as_the_readme_links_them() -> None:
    assert heading_anchor("The benchmark: the paper's ablations on synthetic data") == "the-benchmark-the-papers-ablations-on-synthetic-data"
    assert heading_anchor("DeltaFlow (multi-frame)") == "deltaflow-multi-frame"
    assert heading_anchor("`make demo` and `make test`") == "make-demo-and-make-test"
