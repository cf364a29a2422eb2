"""HDF5 and file helpers shared by the format modules of service.io (h5py lives in this package).

Opening, atomic writing, typed dataset and attribute reads, format/version checks, and the
common header of every output file. Every failure with a user's file is one InputError line
that names the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import h5py
import numpy as np

from blochmap.service import atomic
from blochmap.service.errors import InputError

def first_line(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


def make_directory(path: str | os.PathLike, what: str, parents: bool = False) -> Path:
    """Create the directory ``path`` (``what`` names it in messages) unless it is one; one
    InputError line when it is something else, when its parent is missing (unless
    ``parents``) or when it cannot be made."""
    path = Path(path)
    if os.path.lexists(path) and not path.is_dir():
        raise InputError(f"{path}: {what} exists and is not a folder")
    if not parents and not path.parent.is_dir():
        raise InputError(f"{path}: cannot create {what}, {path.parent} does not exist")
    try:
        path.mkdir(parents=parents, exist_ok=True)
    except OSError as error:
        raise InputError(f"{path}: cannot create {what} ({error.strerror})") from None
    return path


def existing_file(path: str | os.PathLike) -> Path:
    """`path` as a Path, or InputError if it is no readable, non-empty file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a file")
    if not path.is_file():
        raise InputError(f"{path}: is not a regular file (a pipe or device); give a file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    return path


NIFTI_SUFFIXES = (".nii.gz", ".nii")
CFL_SUFFIXES = (".cfl", ".hdr")


def exists(path: str | os.PathLike, kind: str = "any") -> bool:
    """Whether `path` exists (``kind="file"``: as a regular file, through links); False, not
    an OSError, for a name the file system cannot hold (ENAMETOOLONG: a 255-byte input name
    with '.cfl' or '.toml' appended had ended `blochmap reconstruct` in a traceback)."""
    try:
        return Path(path).is_file() if kind == "file" else Path(path).exists()
    except OSError:
        return False


def suffix_of(path: Path, suffixes: tuple[str, ...]) -> str | None:
    """The suffix of `suffixes` that `path`'s name ends with (case-insensitive), or None."""
    return next((suffix for suffix in suffixes if path.name.lower().endswith(suffix)), None)


def is_hdf5(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an HDF5 file (by its signature; False for anything unreadable)."""
    try:
        return bool(h5py.is_hdf5(path))
    except OSError:
        return False


@contextlib.contextmanager
def open_hdf5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open an HDF5 file for reading; failures, also while reading, become one-line InputErrors."""
    path = existing_file(path)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: is not an HDF5 file")
    try:
        with h5py.File(path, "r") as file:
            yield file
    except (OSError, RuntimeError) as error:
        raise InputError(f"{path}: cannot read the HDF5 file, is it truncated or damaged? "
                         f"({first_line(error)})") from None


def check_sequence_lengths(node: h5py.Dataset, fields: Iterable[str]) -> None:
    """InputError when the variable-length `fields` of the 1-D compound dataset `node` claim
    more values than its file holds, before h5py reads them: a damaged file's sequence length
    is read as it stands, and HDF5 allocates (and fills) that much memory before it finds that
    the values are not there (a scanner file with 30 kB overwritten took 31 s and 16 GB).
    Every stored sequence occupies its own values in the file's global heap, which no filter
    compresses, so together they cannot take more bytes than the file has."""
    claimed = sequence_bytes(node, fields)
    size = os.path.getsize(node.file.filename)
    if claimed is not None and claimed[0] > size:
        total, name, row, length = claimed
        raise InputError(f"{node.file.filename}: /{node.name.lstrip('/')} is damaged: its rows "
                         f"claim {total / 1e6:.4g} MB of values (row {row}'s {name}: {length} "
                         f"values), more than the file's {size / 1e6:.4g} MB")


def sequence_bytes(node: h5py.Dataset, fields: Iterable[str]) -> tuple | None:
    """(bytes, field, row, length): the bytes that the variable-length `fields` of all rows of
    the 1-D compound dataset `node` claim, and the longest sequence, read off the raw storage
    without reading the sequences (on disk a sequence is its 4-byte length and the address
    and index of its heap object); None where this cannot be read so: filtered datasets (a
    damaged chunk fails its decompression first), compact or unwritten storage, and members
    that are not stored as just described.  InputError when the rows lie beyond the file."""
    plist = node.id.get_create_plist()
    layout = plist.get_layout()
    if node.ndim != 1 or node.shape[0] == 0 or plist.get_nfilters() or \
            layout not in (h5py.h5d.CONTIGUOUS, h5py.h5d.CHUNKED):
        return None
    if layout == h5py.h5d.CHUNKED and (not hasattr(node.id, "chunk_iter") or (
            node.file.userblock_size and h5py.version.hdf5_version_tuple < (1, 14, 4))):
        return None  # HDF5 < 1.10.10 has no chunk iteration; 1.14.0-1.14.3 misplace chunks
        #              after a user block (HDF5 issue 3003)
    path = node.file.filename
    compound = node.id.get_type()
    # the sizes and offsets of the compound type are those of memory, where a sequence takes
    # 16 bytes (hvl_t); on disk it takes 4 + address size + 4: the same only for 8-byte
    # addresses (the default)
    if node.file.id.get_create_plist().get_sizes()[0] != 8:
        return None
    element = compound.get_size()
    members = {compound.get_member_name(i).decode(): i for i in range(compound.get_nmembers())}
    if any(compound.get_member_type(members[name]).get_class() != h5py.h5t.VLEN
           or compound.get_member_type(members[name]).get_size() != 16 for name in fields):
        return None
    n_rows = node.shape[0]
    if layout == h5py.h5d.CONTIGUOUS:
        offset = node.id.get_offset()
        if offset is None:  # never written: h5py reads fill values
            return None
        starts = offset + element * np.arange(n_rows, dtype=np.int64)
    else:
        chunks = []
        node.id.chunk_iter(chunks.append)
        inside = np.arange(node.chunks[0], dtype=np.int64)
        rows = (np.array([chunk.chunk_offset[0] for chunk in chunks], np.int64)[:, None]
                + inside).ravel()
        starts = (np.array([chunk.byte_offset for chunk in chunks], np.int64)[:, None]
                  + element * inside).ravel()[rows < n_rows]
        rows = rows[rows < n_rows]
        if rows.size != n_rows:  # unwritten chunks read as fill values
            return None
        starts = starts[np.argsort(rows)]
    if starts.max() + element > os.path.getsize(path):
        raise InputError(f"{path}: /{node.name.lstrip('/')} is damaged: its rows lie beyond the "
                         f"end of the file")
    raw = np.memmap(path, np.uint8, "r")
    total, longest = 0, (-1, "", 0, 0)
    for name in fields:
        member = compound.get_member_type(members[name])
        at = starts[:, None] + compound.get_member_offset(members[name]) + np.arange(4)
        lengths = raw[at].astype(np.uint64) @ (np.uint64(256) ** np.arange(4, dtype=np.uint64))
        values = lengths * np.uint64(member.get_super().get_size())
        total += int(values.sum())
        row = int(np.argmax(values))
        longest = max(longest, (int(values[row]), name, row, int(lengths[row])))
    return (total, *longest[1:])


def check_outputs(outputs: Mapping[str, Any], inputs: Iterable[Any] = ()) -> None:
    """Before any work: InputError unless every output (option → path, None for absent) can
    be written where it is asked for — its directory exists and takes a new file, it is no
    directory itself, it is not an existing read-only file — and none is one of ``inputs``
    (paths, None skipped) or another output: writing it would replace that file (the inputs
    are never modified)."""
    for option, path in outputs.items():
        if path is not None and not os.fspath(path).strip():
            raise InputError(f"{option} is empty: give a file name")
    given = {option: Path(path) for option, path in outputs.items() if path is not None}
    for option, path in given.items():
        if path.is_dir():
            raise InputError(f"{path}: {option} names a directory, not a file")
        kind = atomic.special(path)
        if kind:
            raise InputError(f"{path}: {option} names {kind}, not a regular file; blochmap "
                             "writes a temporary file and renames it, which would replace it "
                             "(choose a file name)")
        if not resolved(path).parent.is_dir():
            raise InputError(f"{path}: the directory of {option}, {resolved(path).parent}, "
                             "does not exist")
    sources = [Path(path) for path in inputs if path is not None]
    for index, (option, path) in enumerate(given.items()):
        for source in sources:
            if _same_file(path, source):
                raise InputError(f"{path}: {option} is the input {source}; writing it would "
                                 "replace the input")
        for other, other_path in list(given.items())[:index]:
            if _same_file(path, other_path):
                raise InputError(f"{path}: {option} and {other} name the same file")
    for option, path in given.items():
        if path.exists() and not path.stat().st_mode & 0o222:
            raise InputError(f"{path}: {option} names an existing read-only file; it is not "
                             "replaced (remove it or choose another name)")
        check_writable(resolved(path).parent, option)


def check_writable(directory: Path, option: str) -> None:
    """InputError unless a file can be created in ``directory`` (tried with a hidden temporary
    file, removed at once), so that an output there fails before the work, not after it."""
    try:
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".blochmap-check-"):
            pass
    except OSError as error:
        raise InputError(f"{directory}: cannot write the output of {option} there "
                         f"({error.strerror or first_line(error)})") from None


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return resolved(a) == resolved(b)


def resolved(path: str | os.PathLike) -> Path:
    """``Path(path).resolve()``, with a loop of symbolic links an InputError (pathlib raises
    RuntimeError('Symlink loop …'), which was a traceback)."""
    try:
        return Path(path).resolve()
    except RuntimeError:
        raise InputError(f"{path}: is a loop of symbolic links (it names no file)") from None
    except OSError as error:
        raise InputError(f"{path}: cannot be resolved ({first_line(error)})") from None


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `path`, renamed to `path` on success (service/atomic.py;
    ``keep_suffix``: the temporary name ends with the path's suffix); a missing directory or a
    failed write is an InputError."""
    final = Path(path)
    if not final.parent.is_dir():
        raise InputError(f"{final}: the directory {final.parent} does not exist")
    try:
        with atomic.replacing(final, keep_suffix) as temporary:
            yield temporary
    except OSError as error:
        raise InputError(f"{final}: cannot write the file ({first_line(error)})") from None


@contextlib.contextmanager
def hdf5_output(path: str | os.PathLike) -> Iterator[h5py.File]:
    """A new HDF5 file, built in memory and written to `path` (atomically, as
    :func:`atomic_output`) when the block ends without an exception.  The bytes go to disk in
    plain writes, so a full disk is one InputError line: h5py writing into a temporary on a
    full disk raised in its close and then crashed the process (SIGSEGV, exit 139)."""
    # HDF5's own in-memory driver, not a Python file object: h5py calls a file object's
    # methods from C, where an exception (the CLI turns SIGTERM into one) may be lost
    with h5py.File(f"blochmap-{os.getpid()}-{id(path)}", "w", driver="core",
                   backing_store=False) as file:
        yield file
        file.flush()
        image = file.id.get_file_image()
    with atomic_output(path) as temporary:
        with open(temporary, "wb") as handle:
            handle.write(image)


def dataset(file: h5py.File, name: str, kinds: str, expected: str) -> np.ndarray:
    """Read dataset `name`, requiring a numpy dtype kind among `kinds` (e.g. "c", "iu")."""
    node = file.get(name)
    if not isinstance(node, h5py.Dataset):
        raise InputError(f"{file.filename}: has no dataset /{name.lstrip('/')}")
    if node.dtype.kind not in kinds:
        raise InputError(f"{file.filename}: /{name.lstrip('/')} has data type {node.dtype}, expected {expected}")
    values = node[()]
    if node.dtype.kind == "u" and node.dtype.itemsize == 8 and np.size(values) \
            and np.max(values) > np.iinfo(np.int64).max:  # would wrap to negative indices
        raise InputError(f"{file.filename}: /{name.lstrip('/')} holds {np.max(values)}, beyond "
                         "any index (uint64 above 2**63 - 1)")
    return values


def attribute(file: h5py.File, name: str) -> Any:
    """Attribute `name` of the root group, strings decoded; InputError if missing."""
    if name not in file.attrs:
        raise InputError(f"{file.filename}: has no attribute {name!r}")
    value = file.attrs[name]
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value.item() if isinstance(value, np.generic) else value


def format_of(file: h5py.File) -> str | None:
    """The root ``format`` attribute, or None."""
    found = file.attrs.get("format")
    if isinstance(found, np.ndarray):  # an array attribute: no format name of ours
        return repr(found.tolist())
    if isinstance(found, np.generic):
        found = found.item()
    return found.decode(errors="replace") if isinstance(found, bytes) else found


def format_note(found: str | None) -> str:
    return f"format attribute {found!r}" if found is not None else "no format attribute"


def check_format(file: h5py.File, expected: str, version: int) -> None:
    found = format_of(file)
    if found != expected:
        raise InputError(f"{file.filename}: is not a {expected} file ({format_note(found)})")
    found_version = attribute(file, "version")
    if not isinstance(found_version, int) or isinstance(found_version, bool):
        raise InputError(f"{file.filename}: the {expected} version attribute must be a whole "
                         f"number, got {found_version!r}")
    if not 1 <= found_version <= version:
        raise InputError(f"{file.filename}: {expected} version {found_version!r} is not supported "
                         f"(this blochmap reads up to {version})")


def write_attributes(node: h5py.HLObject, attrs: Mapping[str, Any]) -> None:
    for name, value in attrs.items():
        if isinstance(value, str):
            value = storable_text(value)
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
            value = [storable_text(v) for v in value]
        node.attrs[name] = value


def storable_text(text: str) -> str:
    """`text` as UTF-8 can store it: a file name that is not UTF-8 (Latin-1 'caf\\xe9.h5', which
    Python holds with a lone surrogate) keeps its bytes as backslash escapes; writing it as it
    was made h5py fail after the whole reconstruction (UnicodeEncodeError)."""
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot store {type(value).__name__} {value!r} in the JSON config attribute")


def config_json(config: Any) -> str:
    """The configuration as a JSON string (from a dict, a dataclass or a JSON string)."""
    if isinstance(config, str):
        json.loads(config)
        return config
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, Mapping):
        raise ValueError(f"config must be a mapping, a dataclass or a JSON string, got {type(config).__name__}")
    return json.dumps(config, sort_keys=True, default=json_default)


def attribute_value(name: str, value: Any) -> Any:
    """`value` in a form HDF5 attributes hold: str, number, bool, numeric or string array."""
    if isinstance(value, (str, bool, int, float, np.number, np.bool_)):
        return value
    array = np.asarray(value)
    if array.dtype.kind == "U":
        return array.astype(h5py.string_dtype())
    if array.dtype.kind not in "biuf":
        raise ValueError(f"attribute {name!r} must be a string, a number or an array of them, "
                         f"got {type(value).__name__}")
    return array


def output_header(kind: str, version: int, attrs: Mapping[str, Any], skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Root attributes of an output file: format, versions, then `attrs` (None values omitted)."""
    values = {"format": kind, "version": version, "blochmap_version": package_version()}
    values.update({name: attribute_value(name, value) for name, value in attrs.items()
                   if value is not None and name not in skip})
    return values


def package_version() -> str:
    """The installed blochmap version ("unknown" when running from an uninstalled tree)."""
    try:
        return metadata.version("blochmap")
    except metadata.PackageNotFoundError:
        return "unknown"


def dataset_units(group: h5py.Group) -> dict[str, str]:
    """The ``units`` attribute of every dataset directly in `group` ("" if none)."""
    found = {}
    for name, node in group.items():
        if isinstance(node, h5py.Dataset):
            unit = node.attrs.get("units", "")
            found[name] = unit.decode() if isinstance(unit, bytes) else str(unit)
    return found


def read_group(group: h5py.Group) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(datasets, units) of the datasets directly in `group`."""
    units = dataset_units(group)
    return {name: group[name][()] for name in units}, units


def root_attributes(file: h5py.File) -> dict[str, Any]:
    return {name: attribute(file, name) for name in file.attrs}


