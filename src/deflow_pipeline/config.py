"""Typed, validated configuration: one frozen config class per stage, read from a pipeline file's section with the
command line's overrides. Unknown keys and invalid values are errors that name the file and the key; a config's
identity is its canonical JSON (sorted keys, defaults filled in), hashed into artifact ids.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import re
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar, get_args

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator

from deflow_pipeline.errors import ConfigError, brief

C = TypeVar("C", bound="StageConfig")


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values give equal strings (and equal hashes)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def content_hash(value: Any, length: int = 16) -> str:
    """Hex SHA-256 prefix of ``canonical_json(value)``."""
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()[:length]


def _accepts_bool(annotation: Any) -> bool:
    if annotation is bool or annotation is Any:
        return True
    return any(_accepts_bool(arg) for arg in get_args(annotation) if not isinstance(arg, (str, int, float)))


class StrictModel(BaseModel):
    """Base of every settings model: frozen, unknown keys refused, numbers finite and never booleans (YAML reads ``yes``
    as true, and Python takes ``True`` for 1: ``epochs: true`` would silently be one epoch)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is None or _accepts_bool(field.annotation):
            return value
        if isinstance(value, bool):
            if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):  # YAML's off/no is false
                raise ValueError("is a section of settings (a mapping of keys to values), not a boolean; e.g. "
                                 f"{info.field_name}: {{{next(iter(field.annotation.model_fields))}: ...}}")
            raise ValueError("must be a number or text, not a boolean (true/false)")
        # A mapping or list of numbers (a generator's logs per split, a range): its entries neither.
        if typing.get_origin(field.annotation) in (dict, list, tuple):
            entries = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
            for key, entry in entries:
                if isinstance(entry, bool):
                    raise ValueError(f"entry {key!r} must be a number or text, not a boolean (true/false)")
        return value


class StageConfig(StrictModel):
    """Base of every stage config: frozen, and unknown keys are refused."""

    #: The section of a pipeline YAML file this config is read from.
    section: ClassVar[str] = ""
    #: Keys that say how a run is watched, not what it makes: recorded, but not part of the artifact id.
    not_in_identity: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def identity(self) -> dict[str, Any]:
        """What the artifact id hashes: every key but ``not_in_identity``."""
        return {key: value for key, value in self.to_dict().items() if key not in self.not_in_identity}

    def config_hash(self) -> str:
        return content_hash(self.identity())

    @classmethod
    def build(cls: type[C], values: Mapping[str, Any], source: str) -> C:
        """Validate ``values``; ``source`` names where they came from, for the error message."""
        try:
            return cls.model_validate(dict(values))
        except ValidationError as error:
            raise ConfigError(format_validation_error(error, source, cls)) from None

    @classmethod
    def load(
        cls: type[C], path: Path | None, overrides: Mapping[str, Any] | None = None, settings: Sequence[str] = ()
    ) -> C:
        """Read the ``section`` of pipeline file ``path`` (optional), apply non-None ``overrides``, then
        ``settings`` (``--set key.path=value``, values typed as YAML reads them)."""
        values: dict[str, Any] = {}
        source = "command-line options"
        if path is not None:
            document = read_yaml_mapping(path)
            unknown = sorted(set(document) - set(KNOWN_SECTIONS))
            if unknown:
                hints = "".join(f"; {SECTION_HINTS[name]}" for name in unknown if name in SECTION_HINTS)
                raise ConfigError(
                    f"{path}: unknown section(s) {', '.join(unknown)}; "
                    f"a pipeline file has sections {', '.join(sorted(KNOWN_SECTIONS))}{hints}"
                )
            section = document.get(cls.section) or {}
            if not isinstance(section, dict):
                raise ConfigError(f"{path}: section '{cls.section}' must be a mapping of keys to values")
            values.update(section)
            source = f"{path} [{cls.section}] with command-line options"
            if not document:  # a missing key alone would hide that the whole file is empty
                source = f"{path} is empty; {source}"
            elif cls.section not in document:
                source = f"{path} has no '{cls.section}' section (it has: {', '.join(sorted(document))}); {source}"
        from_file = copy.deepcopy(values)
        flags = {k: v for k, v in (overrides or {}).items() if v is not None}
        values.update(flags)
        named = path is not None and "name" in cls.model_fields and values.get("name") is None
        if settings:
            values = merge_settings(values, settings)
            source += f" and --set {' '.join(settings)}"
        if named and values.get("name") is None:  # a run is called by its pipeline file and what changed it
            changes = [f"{key}={','.join(map(str, value)) if isinstance(value, list) else value}"
                       for key, value in flags.items() if from_file.get(key) != value] + list(settings)
            values["name"] = run_label(Path(path).stem, identity_changes(changes, from_file, cls.not_in_identity),  # type: ignore[arg-type]
                                       values.get("init_from"))
        return cls.build(values, source)


def identity_changes(changes: Sequence[str], from_file: Mapping[str, Any], not_in_identity: Sequence[str]) -> list[str]:
    """The ``key=value`` changes that can change an artifact id: none of a key outside it (``tracking.wandb``,
    ``name``), none that sets the value the file already has. A key set twice counts once, as its last value."""
    last: dict[str, str] = {}
    for change in changes:
        key = change.strip().partition("=")[0].strip()
        if key.split(".")[0] in not_in_identity:
            continue
        try:
            unchanged = merge_settings(from_file, [change]) == dict(from_file)
        except ConfigError:  # a flag's value that is no YAML (a path with ': ' in it) changes what it sets
            unchanged = False
        last.pop(key, None)  # the latest setting of a key stands, in its place
        if not unchanged:
            last[key] = change.strip()
    return list(last.values())


#: The most characters of a run's name: a name written by hand is refused past it, a generated one shortened to it.
NAME_LIMIT = 80


def run_label(stem: str, changes: Sequence[str], init_from: Any = None) -> str:
    """A run's readable name: its pipeline file's stem, each change that made its id (``--set`` and flags such as
    ``--max-steps``), and the checkpoint it was fine-tuned from (an id by its first 8 digits, a file by its name):
    ``demo lr=2e-4``, ``demo from 0125651c``. Past :data:`NAME_LIMIT` characters the last changes give way to
    ``+N more`` (the id, not the name, tells runs apart; ``--dry-run`` prints every setting)."""
    parts = [change.strip() for change in changes if not change.strip().startswith(("name=", "init_from="))]
    if init_from:
        reference = str(init_from)
        head, colon, which = reference.partition(":")
        shown = (head[:8] + (colon + which if which in ("best", "last") else "")) if re.fullmatch(r"[0-9a-f]{16}", head) else Path(reference).name
        parts.append(f"from {shown}")
    stem = stem if len(stem) <= NAME_LIMIT else stem[: NAME_LIMIT - 1] + "…"
    for kept in range(len(parts), -1, -1):
        more = f" +{len(parts) - kept} more" if kept < len(parts) else ""
        label = " ".join([stem, *parts[:kept]]) + more
        if len(label) <= NAME_LIMIT:
            return label
    return stem[: NAME_LIMIT - len(more) - 1] + "…" + more


def merge_settings(values: Mapping[str, Any], settings: Sequence[str]) -> dict[str, Any]:
    """``values`` with each ``key.path=value`` applied; the value is read as YAML (``2e-4``, ``[1, 2]``, ``null``)."""
    merged = copy.deepcopy(dict(values))
    for setting in settings:
        key, equals, text = setting.partition("=")
        parts = key.strip().split(".")
        if not equals or not all(parts):
            raise ConfigError(f"--set {setting!r}: expected KEY=VALUE, e.g. learning_rate=2e-4 or model.voxel_size_m=0.1")
        try:
            value = yaml.load(text, Loader=_UniqueKeyLoader) if text.strip() else ""  # noqa: S506 - a SafeLoader
        except yaml.YAMLError as error:
            raise ConfigError(f"--set {setting!r}: the value is not valid YAML ({error})") from None
        if isinstance(value, str) and _FLOAT_TEXT.fullmatch(value):
            value = float(value)  # YAML 1.1 reads 2e-4 (no dot) as text; as a setting it is a number
        target = merged
        for part in parts[:-1]:
            if not isinstance(target.get(part, {}), dict):
                raise ConfigError(f"--set {setting!r}: '{part}' is not a group of settings")
            target = target.setdefault(part, {})
        if isinstance(value, dict) and isinstance(target.get(parts[-1]), dict):
            # A mapping sets the keys it names and keeps the others: --set 'model={decoder: linear}' changes the
            # decoder, not the whole model section back to its defaults (the pillar size would go with it).
            target[parts[-1]] = _merged_mapping(target[parts[-1]], value)
        else:
            target[parts[-1]] = value
    return merged


def expand_sweep(settings: Sequence[str]) -> list[tuple[str, ...]]:
    """The runs a sweep asks for: a setting whose value lists values by top-level commas (``learning_rate=1e-4,2e-4``;
    a comma inside ``[...]``, ``{...}`` or quotes is the value's own) is one run per value, several such settings
    every combination, in the order given. Without one: ``[settings]``, one run."""
    runs: list[tuple[str, ...]] = [()]
    for setting in settings:
        key, equals, text = setting.partition("=")
        values = _top_level_parts(text) if equals else [text]
        if len(values) > 1 and not all(value.strip() for value in values):
            raise ConfigError(f"--set {setting!r}: a sweep lists values between commas, and one of them is empty")
        choices = [f"{key}={value.strip()}" for value in values] if len(values) > 1 else [setting]
        runs = [(*run, choice) for run in runs for choice in choices]
    return runs


def _top_level_parts(text: str) -> list[str]:
    """``text`` split at the commas outside brackets, braces and quotes."""
    parts, depth, quote, start = [], 0, "", 0
    for index, char in enumerate(text):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append(text[start:index])
            start = index + 1
    return [*parts, text[start:]]


def _merged_mapping(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in changes.items():
        merged[key] = _merged_mapping(merged[key], value) if isinstance(value, dict) and isinstance(merged.get(key), dict) else value
    return merged


_FLOAT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


#: Pipeline-file sections: one per stage config (see ``deflow_pipeline.specs``) and the cluster resources.
KNOWN_SECTIONS: frozenset[str] = frozenset({"preprocess", "pseudolabel", "train", "infer", "eval", "slurm"})
#: Sections people write by analogy that mean nothing here, and where their settings belong instead.
SECTION_HINTS = {
    "synth": "a synthetic dataset's settings are the 'generator' entry of its dataset in data_manifest.yaml",
    "resolved": "this is a train artifact's record (config.json): resume that run with `deflow-pipeline train --resume <its id>`",
}


class _DuplicateKey(yaml.YAMLError):
    pass


class _TooLarge(yaml.YAMLError):
    pass


#: The values a config document may expand to through its aliases (each alias counted at every use).
MAX_YAML_NODES = 100_000


def _expanded_nodes(root: yaml.Node) -> int:
    """How many values ``root`` holds with every alias expanded: each node's count computed once (memoised, in the
    order of a walk without recursion), so a bomb is measured in the time of its size on disk. Stops counting
    past the limit."""
    counts: dict[int, int] = {}
    entered: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in counts:
            continue
        if not children_done and id(node) in entered:  # reached again below itself: a cycle
            raise _TooLarge("a value holds itself through an alias (&name with *name inside it): it has no end; "
                            "write the values out")
        entered.add(id(node))
        children = ([n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode)
                    else list(node.value) if isinstance(node, yaml.SequenceNode) else [])
        if not children_done:
            stack.append((node, True))
            stack.extend((child, False) for child in children if id(child) not in counts)
            continue
        counts[id(node)] = min(1 + sum(counts.get(id(child), 0) for child in children), MAX_YAML_NODES + 1)
    return counts[id(root)]


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (two ``epochs:``, a second ``train:``):
    YAML keeps the last one silently, so a setting written above would be ignored without a word. It also refuses
    a document whose aliases expand it past :data:`MAX_YAML_NODES` values (a 900-byte "billion laughs" is
    billions): YAML shares an aliased value, but validating, hashing or printing the config walks it whole."""

    def construct_document(self, node: yaml.Node) -> Any:
        expanded = _expanded_nodes(node)
        if expanded > MAX_YAML_NODES:
            raise _TooLarge(f"its aliases (*name) expand it to more than {MAX_YAML_NODES:,} values; a config is a few hundred: "
                            "write the values out, or use fewer aliases")
        return super().construct_document(node)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise _DuplicateKey(f"key {key!r} is given twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1}): "
                                    "YAML would keep the last one silently; keep one")
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def read_yaml_mapping(path: Path) -> dict[str, Any]:
    """Load a YAML file that must hold a mapping, with errors that name the file."""
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise ConfigError(f"{path}: cannot read ({error.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (a YAML file is UTF-8 text)") from None
    try:
        document = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader that refuses duplicate keys
    except (_DuplicateKey, _TooLarge) as error:
        raise ConfigError(f"{path}: {error}") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({error})") from None
    if document is None:
        return {}
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: must hold a mapping of keys to values, not {type(document).__name__}")
    return document


#: A tagged union's members are tagged ``name:<value>`` (model.config.AnyModelConfig): pydantic puts the tag into an
#: error's location, where a person never wrote it.
UNION_TAG_PREFIX = "name:"


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The settings models an annotation names: itself, or the members of a (tagged, annotated) union."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [model for arg in typing.get_args(annotation) for model in _models_in(arg)]


def _known_keys(model: type[BaseModel] | None, path: Sequence[Any]) -> list[str]:
    """The keys a settings model accepts at ``path`` (through nested models and tagged unions), or none if unknown."""
    candidates: list[type[BaseModel]] = [model] if model is not None else []
    for part in path:
        text = str(part)
        if text.startswith(UNION_TAG_PREFIX):  # the member a union's tag names
            tag = text[len(UNION_TAG_PREFIX):]
            candidates = [m for m in candidates if tag in _literal_values(m.model_fields.get("name"))] or candidates[:1]
            continue
        fields = [m.model_fields.get(text) for m in candidates[:1]]
        candidates = _models_in(fields[0].annotation) if fields and fields[0] is not None else []
    return sorted(candidates[0].model_fields) if len(candidates) == 1 else []


def _literal_values(field: Any) -> set[str]:
    """The values a ``name`` field's Literal allows (no field: none)."""
    if field is None:
        return set()
    annotation = field.annotation
    return {str(value) for arg in (annotation, *typing.get_args(annotation)) if typing.get_origin(arg) is typing.Literal
            for value in typing.get_args(arg)}


#: Other tools' names for our keys (OpenSceneFlow's, Lightning's and Hydra's habits), suggested where they are given.
KEY_HABITS = {"lr": "learning_rate", "optimizer.lr": "learning_rate", "max_epochs": "epochs", "max_epoch": "epochs",
              "epoch": "epochs", "batch_size": "batch_size_per_device", "voxel_size": "model.voxel_size_m",
              "num_iters": "model.gru_iterations", "seed_everything": "seed", "num_frames": "model.num_frames"}


def nearest_key(key: str, keys: Sequence[str]) -> str | None:
    """The config key meant by ``key``: another tool's name for it, else the closest spelling (None: none near)."""
    key = key.lstrip("+~")  # Hydra's add and delete prefixes
    habit = KEY_HABITS.get(key)
    if habit is not None and (habit in keys or habit.partition(".")[0] in keys):
        return habit
    if key in keys:
        return key
    near = difflib.get_close_matches(key, keys, n=1, cutoff=0.6) or difflib.get_close_matches(key.rpartition(".")[2], keys, n=1, cutoff=0.6)
    return near[0] if near else None


def _plain_enums(message: str) -> str:
    """pydantic names an enum member by its repr (``<MetricName.EPE_3WAY: 'EPE 3-Way Average'>``): its value is what
    a config file holds."""
    return re.sub(r"<\w+\.\w+: ('[^']*')>", r"\1", message)


def format_validation_error(error: ValidationError, source: str, model: type[BaseModel] | None = None) -> str:
    """One line per problem: ``<source>: key 'a.b': <what is wrong>``; an unknown key names the nearest known one."""
    lines = []
    for problem in error.errors():
        shown = [str(part) for part in problem["loc"] if not str(part).startswith(UNION_TAG_PREFIX)]
        key = ".".join(shown) or "<root>"
        if problem["type"] == "extra_forbidden":
            known = _known_keys(model, problem["loc"][:-1])
            near = nearest_key(str(problem["loc"][-1]), known)
            message = "unknown key" + (f" (did you mean {'.'.join([*shown[:-1], near])}?)" if near else "")
        elif problem["type"] == "missing":
            message = "required but not given"
        elif problem["type"] == "union_tag_invalid":  # a model's name that names none: every name it could be
            names = re.findall(rf"'{UNION_TAG_PREFIX}([^']*)'", str(problem.get("ctx", {}).get("expected_tags", "")))
            tag = str(problem.get("ctx", {}).get("tag", "")).removeprefix(UNION_TAG_PREFIX)
            message = f"{tag!r} is none of the names it may have: {', '.join(map(repr, names))}"
            shown, key = [*shown, "name"], f"{key}.name"
        else:
            message = _plain_enums(problem["msg"]).removeprefix("Value error, ")
            message = message if len(message) <= 300 else message[:300] + "…"
            # A check of the whole section (no key) would quote the whole config: its message names what is wrong.
            if "input" in problem and shown:
                message += f" (got {brief(problem['input'])})"
        lines.append(f"{source}: key '{key[:200]}': {message}" if shown else f"{source}: {message}")
    if len(lines) > MAX_ERROR_LINES:
        lines[MAX_ERROR_LINES:] = [f"{source}: … and {len(lines) - MAX_ERROR_LINES} more problem(s)"]
    return "\n".join(lines)


#: An error lists this many problems at most (a document of a thousand bad keys is one screen, not a thousand lines).
MAX_ERROR_LINES = 20
