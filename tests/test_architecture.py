"""The layering of the package, read from its own source: no import circle, and only the top layer imports stages.

Every ``import``/``from ... import`` of a ``deflow_pipeline`` module counts, also those inside functions (a
lazy import is still a dependency), except those under ``if TYPE_CHECKING:``; so does a module named in a string
that is imported by name (the registry's ``"deflow_pipeline.stages.eval:EvalStage"``, ``importlib.import_module``).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from conftest import REPO

import deflow_pipeline
from deflow_pipeline.kernel import Stage
from deflow_pipeline.stages import STAGE_NAMES, STAGES, get_stage

PACKAGE = REPO / "src" / "deflow_pipeline"
#: The layer above the stages: it may import them (and holds no stage logic): the chain a pipeline file
#: declares, its cluster jobs, the command line.
TOP = {"deflow_pipeline.pipeline", "deflow_pipeline.cli", "deflow_pipeline.slurm", "deflow_pipeline.__main__", "deflow_pipeline.config_reference"}


NAMED_MODULE = re.compile(r"deflow_pipeline(\.[a-z_0-9]+)+(:[A-Za-z_][A-Za-z_0-9]*)?")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    type_checking = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                     and ast.unparse(block.test) == "TYPE_CHECKING" for node in ast.walk(block)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in type_checking:
            continue
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("deflow_pipeline")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("deflow_pipeline"):
            found.add(node.module)
            # ``from deflow_pipeline import inference`` imports a module, not a name
            found |= {f"{node.module}.{alias.name}" for alias in node.names
                      if (PACKAGE.parent / node.module.replace(".", "/") / f"{alias.name}.py").is_file()}
    # Modules imported by name at run time: a string constant that names one of ours ("pkg.module" or "pkg.module:Name").
    found |= {node.value.split(":")[0] for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)
              and NAMED_MODULE.fullmatch(node.value)}
    return found


def import_graph() -> dict[str, set[str]]:
    modules = {_module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}
    # A dependency on a package means one on its __init__; keep only edges to our modules.
    return {name: {target for target in _imports(path) if target in modules and target != name} for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return stack[stack.index(target):] + [target]
            if target not in state and (found := visit(target)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_import_graph_has_no_circle() -> None:
    graph = import_graph()
    assert len(graph) > 30 and "deflow_pipeline.kernel" in graph["deflow_pipeline.stages.preprocess"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_only_the_top_layer_imports_stages() -> None:
    offenders = {module: sorted(t for t in targets if t.startswith("deflow_pipeline.stages"))
                 for module, targets in import_graph().items()
                 if not module.startswith("deflow_pipeline.stages") and module not in TOP}
    assert {module: targets for module, targets in offenders.items() if targets} == {}


def test_a_circle_would_be_found() -> None:  # the checker itself
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    # the registry's names count as imports: the stages package reaches each stage module
    assert {f"deflow_pipeline.stages.{name}" for name in STAGE_NAMES} <= import_graph()["deflow_pipeline.stages"]


def test_every_stage_offers_the_kernel_interface() -> None:
    names = set()
    for name in STAGE_NAMES:
        stage = get_stage(name)
        assert isinstance(stage, Stage) and stage.name == name and stage.config_type is STAGES[name].config_type
        assert set(STAGES[name].reads) <= set(STAGE_NAMES)
        names.add(stage.config_type.section or name)
    assert names == set(STAGE_NAMES)


def test_package_version_matches_pyproject() -> None:
    declared = re.search(r'^version = "([^"]+)"$', (REPO / "pyproject.toml").read_text(), re.MULTILINE)
    assert declared is not None and declared.group(1) == deflow_pipeline.__version__


def test_the_architecture_page_shows_the_registrys_graph() -> None:
    from deflow_pipeline.stages import stage_graph

    page = (REPO / "docs" / "architecture.md").read_text()
    assert f"```text\n{stage_graph()}\n```" in page, "docs/architecture.md: redraw the stage graph from stages.stage_graph()"


def test_every_package_index_lists_its_modules() -> None:
    """A package's ``__init__`` docstring is its index: every module of the package is named there, and nothing else."""
    for init in sorted(PACKAGE.rglob("__init__.py")):
        if init.parent == PACKAGE or init.parent.name == "stages":  # the package root and the stage registry say more
            continue
        listed = set(re.findall(r"\b([a-z_0-9]+)\.py\b", ast.get_docstring(ast.parse(init.read_text())) or ""))
        modules = {path.stem for path in init.parent.glob("*.py") if path.name != "__init__.py"}
        assert listed == modules, (init.parent.name, sorted(modules - listed), sorted(listed - modules))
