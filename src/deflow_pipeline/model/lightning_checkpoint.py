"""Reading the authors' Lightning ``.ckpt`` files without running code.

Their ``hyper_parameters['cfg']`` is a pickled omegaconf tree, which ``torch.load(..., weights_only=True)`` refuses
and ``weights_only=False`` would let run anything. Here omegaconf's class names are allowlisted for the one load,
bound to inert stand-ins (omegaconf is never imported) that only receive their state, turned into plain data; any
other class still ends the load with torch's refusal.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

#: omegaconf's pickled classes (2.0 to 2.3): containers, value nodes and their metadata records.
_OMEGACONF_CLASSES = (
    "omegaconf.dictconfig.DictConfig", "omegaconf.listconfig.ListConfig",
    "omegaconf.base.Metadata", "omegaconf.base.ContainerMetadata",
    "omegaconf.nodes.AnyNode", "omegaconf.nodes.StringNode", "omegaconf.nodes.IntegerNode",
    "omegaconf.nodes.FloatNode", "omegaconf.nodes.BooleanNode", "omegaconf.nodes.BytesNode",
)
#: The types omegaconf's metadata names (``ref_type``, ``object_type``, ``key_type``, ``element_type``).
_TYPE_NAMES = ("typing.Any", "builtins.dict", "builtins.list", "builtins.str", "builtins.int", "builtins.float",
               "builtins.bool", "builtins.bytes", "builtins.object")
#: A whole interpolation naming another key, e.g. ``${voxel_size}`` (resolvers such as ``${oc.env:X}`` are not).
_INTERPOLATION = re.compile(r"^\$\{([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_]+)*)\}$")
_MAX_DEPTH = 64  # a config nests a few levels; a crafted file nesting deeper is refused, not a RecursionError
#: The values a checkpoint's payload may expand to, a value shared through the pickle memo or reached through an
#: interpolation counted at every use (as the YAML reader's bound): a few hundred bytes can share their way to 2^40.
_MAX_VALUES = 100_000


class _OmegaNode:
    """Stands for a pickled omegaconf object: keeps its state, runs nothing."""

    state: dict[str, Any]

    def __setstate__(self, state: Any) -> None:
        self.state = state if isinstance(state, dict) else {}


class _TypeName:
    """Stands for a type named in omegaconf's metadata."""

    def __init__(self, name: str) -> None:
        self.name = name


def _empty_mapping(*_args: Any) -> dict[str, Any]:
    """Stands for ``collections.defaultdict`` (omegaconf's resolver cache, always empty in a saved file)."""
    return {}


class CheckpointStructureError(ValueError):
    """A checkpoint's omegaconf tree is deeper or larger than any config (a crafted file)."""


class _Budget:
    """Values visited so far in one load, across every walk of it; past :data:`_MAX_VALUES` the file is refused."""

    def __init__(self) -> None:
        self.left = _MAX_VALUES

    def spend(self) -> None:
        self.left -= 1
        if self.left < 0:
            raise CheckpointStructureError(f"it expands to more than {_MAX_VALUES:,} values (shared or interpolated values "
                                           "counted at every use): no checkpoint's config is that large")


def _plain(value: Any, budget: _Budget, depth: int = 0) -> Any:
    budget.spend()
    if depth > _MAX_DEPTH:
        raise CheckpointStructureError(f"its config nests deeper than {_MAX_DEPTH} levels")
    if isinstance(value, _OmegaNode):
        if "_content" in value.state:  # a container: a dict or list of nodes, or None / "???" / an interpolation
            return _plain(value.state["_content"], budget, depth + 1)
        return _plain(value.state.get("_val"), budget, depth + 1)
    if isinstance(value, _TypeName):
        return value.name
    if isinstance(value, dict):
        return {key: _plain(item, budget, depth + 1) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(item, budget, depth + 1) for item in value)
    return value


def _lookup(root: Any, dotted: str) -> tuple[bool, Any]:
    node = root
    for part in dotted.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return False, None
    return True, node


def _resolve(value: Any, root: Any, budget: _Budget, depth: int = 0) -> Any:
    """Replace each whole-value ``${a.b}`` by the value at ``a.b`` of ``root`` (chains followed, a cycle or a
    missing key left as the text it is)."""
    budget.spend()
    if depth > _MAX_DEPTH:
        return value
    if isinstance(value, dict):
        return {key: _resolve(item, root, budget, depth + 1) for key, item in value.items()}
    if isinstance(value, list):
        return [_resolve(item, root, budget, depth + 1) for item in value]
    if isinstance(value, str) and (match := _INTERPOLATION.match(value)):
        found, target = _lookup(root, match.group(1))
        return _resolve(target, root, budget, depth + 1) if found else value
    return value


def _omegaconf_roots_resolved(payload: Any, budget: _Budget, depth: int = 0) -> Any:
    """Plain data for every omegaconf tree in ``payload``, each resolved against its own root."""
    budget.spend()
    if depth > _MAX_DEPTH:
        raise CheckpointStructureError(f"it nests deeper than {_MAX_DEPTH} levels")
    if isinstance(payload, _OmegaNode):
        tree = _plain(payload, budget)
        return _resolve(tree, tree, budget)
    if isinstance(payload, dict):
        return {key: _omegaconf_roots_resolved(item, budget, depth + 1) for key, item in payload.items()}
    if isinstance(payload, (list, tuple)):
        return type(payload)(_omegaconf_roots_resolved(item, budget, depth + 1) for item in payload)
    return payload


def load_lightning_checkpoint(path: Path) -> Any:
    """``torch.load(path, weights_only=True)`` admitting omegaconf's containers as plain data. Raises what
    ``torch.load`` raises (``pickle.UnpicklingError`` for any other class) and :class:`CheckpointStructureError`."""
    allowed: list[Any] = [(_OmegaNode, name) for name in _OMEGACONF_CLASSES]
    allowed += [(_TypeName(name), name) for name in _TYPE_NAMES]
    allowed.append((_empty_mapping, "collections.defaultdict"))
    with torch.serialization.safe_globals(allowed):
        raw = torch.load(path, map_location="cpu", weights_only=True)
    return _omegaconf_roots_resolved(raw, _Budget())


__all__ = ["CheckpointStructureError", "load_lightning_checkpoint"]
