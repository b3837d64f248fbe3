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


def test_the_config_reference_is_the_codes_and_lists_every_key_a_setting_takes() -> None:
    """docs/config-reference.md is generated from the config types: regenerated, it is the same file, and every key
    `--set` accepts for each stage is in it (issue 44)."""
    from deflow_pipeline.cli import _config_keys
    from deflow_pipeline.config_reference import reference_markdown
    from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig
    from deflow_pipeline.pipeline import PIPELINE_STAGES
    from deflow_pipeline.stages import STAGES

    text = (REPO / "docs" / "config-reference.md").read_text()
    assert text == reference_markdown(), "docs/config-reference.md is stale: python -m deflow_pipeline.config_reference > docs/config-reference.md"
    listed = set(re.findall(r"^\| `([\w.]+)` \|", text, flags=re.M))
    for stage in PIPELINE_STAGES:
        keys = {key for key in _config_keys(STAGES[stage].config_type) if not key.startswith("model")}
        assert keys - listed <= {"tracking", "augment", "schedule", "seflow", "dufomap", "clustering"}, (stage, keys - listed)
    assert {f"model.{key}" for key in (*ModelConfig.model_fields, *DeltaFlowConfig.model_fields)} <= listed


def test_every_command_on_the_page_for_the_authors_code_users_runs(tmp_path: Path, own_tmpdir: Path) -> None:
    """docs/from-opensceneflow.md maps their scripts to the commands here: each command it shows runs (a dry run or
    --help), so none is a remembered spelling."""
    import shlex

    from click.testing import CliRunner

    from deflow_pipeline.cli import main

    page = (REPO / "docs" / "from-opensceneflow.md").read_text()
    commands = [line for block in re.findall(r"```bash\n(.*?)```", page, flags=re.S) for line in block.splitlines()
                if line.startswith("deflow-pipeline ")]
    assert len(commands) >= 8
    for command in commands:
        result = CliRunner().invoke(main, ["--store", str(tmp_path / "store"), "--data-manifest", str(REPO / "data_manifest.yaml"),
                                           *shlex.split(command)[1:]])
        assert result.exit_code == 0, (command, result.output)
    inline = set(re.findall(r"`deflow-pipeline (\S+)", page))
    known = {"preprocess", "train", "infer", "eval", "export-osf", "import-checkpoint", "view", "pipeline", "submit"}
    assert inline <= known, inline - known
    listed = set(re.findall(r"^\| `([\w.]+)` \|", (REPO / "docs" / "config-reference.md").read_text(), flags=re.M))
    settings = set(re.findall(r"--set '?([a-z][\w.]*)=", page))
    assert len(settings) >= 10 and {key.removeprefix("train.") for key in settings} <= listed, settings - listed
