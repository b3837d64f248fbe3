"""The one scaffold of the per-log HDF5 files the stages hand each other: pairs, predictions, pseudo-labels.

Each is a :class:`LogFileFormat`: a file per log, its attributes (``schema_version`` among them) first, a group per
sweep or pair named by its timestamp_ns in time order; every array one chunk with one codec default
(:data:`DEFAULT_COMPRESSION`), empty arrays stored plainly, no creation times (same content, same bytes); a reader
that refuses another schema version and names the file for a damaged group or a codec not installed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5d, h5i, h5l, h5o
from numpy.typing import NDArray

from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.faults import fault_point
from deflow_pipeline.settings.formats import DEFAULT_COMPRESSION, Compression

COMPRESSIONS: tuple[str, ...] = ("gzip", "lzf", "none", "blosc2-lz4", "blosc2-zstd")
PLUGIN_HINT = "pip install hdf5plugin (a dependency of deflow-pipeline), which registers the Blosc2 codecs for h5py"


@dataclass(frozen=True)
class LogFileFormat:
    """One per-log HDF5 contract: what its files hold, in messages, and the schema version they carry."""

    what: str  # "pairs", "predictions", "pseudo-labels"
    group_noun: str  # what one group holds: "pair", "prediction", "pseudo-labels"
    schema_version: int

    @contextlib.contextmanager
    def create(self, path: Path, file_attrs: Mapping[str, Any], compression: Compression = DEFAULT_COMPRESSION,
               compression_level: int = 1) -> Iterator[LogFileWriter]:
        """A new file at ``path`` (the caller's temporary path: the store renames it once complete)."""
        with h5py.File(path, "w", track_order=True) as handle:
            for key, value in sorted({**file_attrs, "schema_version": self.schema_version}.items()):
                handle.attrs[key] = value
            writer = LogFileWriter(handle, dataset_options(compression, compression_level))
            yield writer
            handle.attrs["num_pairs"] = writer.num_pairs

    def open(self, path: Path) -> h5py.File:
        """Open a file read-only; refuse it unless it is of this contract's schema version and every member holds its
        own data (checked once here, for every group any later read of this handle opens)."""
        register_plugins()
        try:
            handle = h5py.File(path, "r")
        except OSError as error:
            raise InputError(path, f"not a readable HDF5 file ({error})") from None
        version = handle.attrs.get("schema_version")
        if version != self.schema_version:
            handle.close()
            raise InputError(path, f"{self.what} schema version {version}, this code reads {self.schema_version}")
        for name in handle:
            with damaged_data_is_an_input_error(path, name):
                problem = storage_outside(handle, name)
            if problem is not None:
                handle.close()
                raise InputError(path, problem)
        return handle

    @contextlib.contextmanager
    def group(self, path: Path, handle: h5py.File, group_name: str) -> Iterator[h5py.Group]:
        """The group of the pair at t0 = ``group_name`` of a file :meth:`open` opened; a missing or damaged one is an
        error naming the file."""
        if group_name not in handle:
            raise InputError(path, f"has no {self.group_noun} at t0 = {group_name}")
        with damaged_data_is_an_input_error(path, group_name, handle.get(group_name)):
            yield handle[group_name]


def storage_outside(parent: h5py.Group, name: str) -> str | None:
    """Why member ``name`` of ``parent`` reads data from outside its file, or None: a soft or external link, a virtual
    dataset or external raw storage would make a reader open another file than the one recorded and hashed. One walk
    of the links and one property list per dataset, once per file opened."""
    where = f"{parent.name.rstrip('/')}/{name}"
    if parent.id.links.get_info(name.encode()).type != h5l.TYPE_HARD:
        return _describe_link(parent, name, where)
    member = h5o.open(parent.id, name.encode())
    objects = [(where, member)]
    if h5i.get_type(member) == h5i.GROUP:
        links: list[tuple[bytes, int]] = []
        member.links.visit(lambda inner, info: links.append((inner, info.type)), info=True)  # one walk, in HDF5
        for inner, kind in links:
            if kind != h5l.TYPE_HARD:
                parent_path, _, leaf = f"{where}/{inner.decode()}".rpartition("/")
                return _describe_link(parent.file[parent_path], leaf, f"{parent_path}/{leaf}")
        objects = [(f"{where}/{inner.decode()}", h5o.open(member, inner)) for inner, _ in links]
    for object_path, dataset in objects:
        if h5i.get_type(dataset) != h5i.DATASET:
            continue
        properties = dataset.get_create_plist()
        if properties.get_layout() == h5d.VIRTUAL:
            sources = sorted({properties.get_virtual_filename(k) for k in range(properties.get_virtual_count())})
            return f"{object_path} is a virtual dataset over {', '.join(sources[:3])}: {_OWN_DATA}"
        if properties.get_external_count():
            return f"{object_path} keeps its data in the external file {properties.get_external(0)[0].decode()!r}: {_OWN_DATA}"
    return None


def _describe_link(parent: h5py.Group, name: str, where: str) -> str:
    link = parent.get(name, getlink=True)
    if isinstance(link, h5py.ExternalLink):
        return f"{where} is an external link to {link.filename}:{link.path}: {_OWN_DATA}"
    return f"{where} is a soft link to {getattr(link, 'path', '?')}: {_OWN_DATA}"


def hdf5_storage_problem(path: Path) -> str | None:
    """For ``verify``: the first member of an HDF5 file that reads data from outside it, or None (None too for a
    file HDF5 cannot open: its hash says whether it is the one recorded)."""
    register_plugins()
    try:
        with h5py.File(path, "r") as handle:
            for name in handle:
                if (problem := storage_outside(handle, name)) is not None:
                    return f"{path}: {problem}"
    except OSError:
        return None
    return None


_OWN_DATA = "this project's files hold their own data, never a link out of the file"


class LogFileWriter:
    """Writes one file's pair groups, in the order given (time order)."""

    def __init__(self, handle: h5py.File, options: dict[str, Any]) -> None:
        self._handle, self._options = handle, options
        self.num_pairs = 0

    def add(self, group_name: str, arrays: Mapping[str, NDArray[Any]], attrs: Mapping[str, int] = {},
            subgroups: Mapping[str, Mapping[str, NDArray[Any]]] = {}, small: Mapping[str, NDArray[Any]] = {},
            is_pair: bool = True) -> None:
        """A pair's group: ``arrays`` compressed, then ``subgroups`` of arrays, then ``small`` ones uncompressed
        (a pose matrix gains nothing from a filter), then integer ``attrs``. ``is_pair``: False for a log's last
        sweep, which starts no pair."""
        group = self._handle.create_group(group_name, track_order=True)
        for name, array in arrays.items():
            create_dataset(group, name, array, self._options)
        for subgroup_name, subgroup_arrays in subgroups.items():
            subgroup = group.create_group(subgroup_name, track_order=True)
            for name, array in subgroup_arrays.items():
                create_dataset(subgroup, name, array, self._options)
        for name, array in small.items():
            group.create_dataset(name, data=array, track_times=False)
        for name, value in attrs.items():
            group.attrs[name] = np.int64(value)
        self.num_pairs += is_pair
        fault_point("group-written")


def dataset_options(compression: Compression = DEFAULT_COMPRESSION, compression_level: int = 1) -> dict[str, Any]:
    """h5py dataset options: the filter (with shuffle, which helps float data), and no creation times.

    ``compression_level`` is gzip's level (1-9); the Blosc2 codecs use their own default level (5).
    """
    options: dict[str, Any] = {"track_times": False}
    if compression.startswith("blosc2-"):
        hdf5plugin = _hdf5plugin(f"compression {compression}")
        options.update(hdf5plugin.Blosc2(cname=compression.removeprefix("blosc2-"), clevel=5, filters=hdf5plugin.Blosc2.SHUFFLE))
    elif compression != "none":
        options.update(compression=compression, shuffle=True)
        if compression == "gzip":
            options["compression_opts"] = compression_level
    return options


def _hdf5plugin(purpose: str) -> Any:
    try:
        import hdf5plugin
    except ImportError:
        raise ConfigError(f"{purpose} needs the hdf5plugin package: {PLUGIN_HINT}") from None
    return hdf5plugin


def register_plugins() -> None:
    """Make the Blosc2 codecs readable when hdf5plugin is installed (importing it registers them)."""
    with contextlib.suppress(ImportError):
        import hdf5plugin  # noqa: F401


def create_dataset(group: h5py.Group, name: str, array: NDArray[Any], options: dict[str, Any]) -> None:
    """One dataset, one chunk. Filters need chunked storage and refuse empty chunks: empty arrays are stored plainly."""
    if len(array) == 0:
        group.create_dataset(name, data=array, track_times=False)
    else:
        group.create_dataset(name, data=array, chunks=array.shape, **options)


@contextlib.contextmanager
def damaged_data_is_an_input_error(path: Path, group_name: str, group: h5py.Group | None = None) -> Iterator[None]:
    """A group HDF5 cannot read (a damaged compressed chunk, a missing dataset) is an error naming the file;
    one whose codec is not installed here (Blosc2 without hdf5plugin) says which package to install."""
    try:
        yield
    except (OSError, KeyError, ValueError) as error:
        if group is not None and _unavailable_filters(group):
            raise InputError(path, f"pair {group_name} was written with a codec this installation cannot read "
                                   f"(HDF5 filter {', '.join(_unavailable_filters(group))}): {PLUGIN_HINT}") from None
        raise InputError(path, f"pair {group_name} cannot be read ({type(error).__name__}: {str(error)[:200]}): the file is "
                               "damaged; `deflow-pipeline verify` marks it, and the stage that wrote it then redoes it") from None


def _unavailable_filters(group: h5py.Group) -> list[str]:
    """The HDF5 filter ids the group's datasets use that no installed filter provides."""
    missing: set[str] = set()
    with contextlib.suppress(OSError, KeyError, ValueError):
        datasets: list[h5py.Dataset] = []
        group.visititems(lambda _, node: datasets.append(node) if isinstance(node, h5py.Dataset) else None)
        for dataset in datasets:
            missing |= {str(fid) for fid in dataset._filters if str(fid).isdigit() and not h5py.h5z.filter_avail(int(fid))}
    return sorted(missing)


__all__ = ["COMPRESSIONS", "PLUGIN_HINT", "LogFileFormat", "LogFileWriter", "create_dataset", "damaged_data_is_an_input_error",
           "dataset_options", "register_plugins"]
