"""BART ``.cfl/.hdr`` arrays and BART radial raw data with a TOML protocol (docs/formats.md)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.raw import ProtocolTable, RawData, assemble_raw, protocol_fields, read_toml

# BART dimension positions (misc/mri.h) used by the radial layout.
_BART_N_DIMS = 16
_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME = 1, 2, 3, 10



def cfl_paths(base: str | os.PathLike) -> tuple[Path, Path]:
    """(header, data) paths of a BART array; `base` may end in .cfl or .hdr, in either case
    (``B1.CFL`` finds ``B1.HDR`` or ``B1.hdr`` beside it; lower case when neither exists)."""
    text = os.fspath(base)
    suffix = files.suffix_of(Path(text), files.CFL_SUFFIXES)
    if suffix:
        text = text[: -len(suffix)]

    def existing(name: str) -> Path:
        spellings = (name, name.upper())
        return next((Path(text + s) for s in spellings if files.exists(text + s)),
                    Path(text + name))
    return existing(".hdr"), existing(".cfl")


def is_cfl(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a BART array: it ends in .cfl or .hdr (either case), or it is a
    base name with the header beside it (``b1`` for ``b1.hdr``)."""
    path = Path(path)
    return bool(files.suffix_of(path, files.CFL_SUFFIXES)) or (
        not path.exists() and cfl_paths(path)[0].exists())


def _cfl_dims(header: Path) -> tuple[int, ...]:
    try:
        lines = files.existing_file(header).read_text(encoding="ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{header}: is not a BART header (not text)") from None
    values = [line for line in lines if line.strip() and not line.startswith("#")]
    try:
        dims = tuple(int(word) for word in values[0].split()) if values else ()
    except ValueError:
        dims = ()
    if not dims or min(dims) < 1:
        raise InputError(f"{header}: has no valid '# Dimensions' line of positive whole numbers")
    return dims


def read_cfl(base: str | os.PathLike) -> np.ndarray:
    """Read a BART array ``base.hdr`` + ``base.cfl``: complex64, Fortran order, shape from .hdr."""
    header, data = cfl_paths(base)
    dims = _cfl_dims(header)
    count = math.prod(dims)
    size = files.existing_file(data).stat().st_size
    if size != 8 * count:
        question = "is it truncated?" if size < 8 * count else f"does {header.name} belong to it?"
        raise InputError(f"{data}: holds {size} bytes, but {header.name} announces dimensions "
                         f"{' '.join(map(str, dims))} = {8 * count} bytes; {question}")
    values = np.fromfile(data, dtype="<c8", count=count).astype(np.complex64, copy=False)
    return values.reshape(dims, order="F")


def write_cfl(base: str | os.PathLike, array: np.ndarray) -> None:
    """Write `array` as BART ``base.hdr`` + ``base.cfl`` (complex64, Fortran order), atomically."""
    values = np.asarray(array)
    if values.ndim == 0 or values.size == 0:
        raise ValueError(f"write_cfl needs a non-empty array, got shape {values.shape}")
    header, data = cfl_paths(base)
    with files.atomic_output(data) as temporary:
        values.astype("<c8").ravel(order="F").tofile(temporary)
    with files.atomic_output(header) as temporary:
        temporary.write_text("# Dimensions\n" + " ".join(str(n) for n in values.shape) + "\n")


def _bart_padded(array: np.ndarray, source: str, what: str) -> np.ndarray:
    if array.ndim > _BART_N_DIMS:
        raise InputError(f"{source}: {what} has {array.ndim} dimensions, BART has at most {_BART_N_DIMS}")
    return array.reshape(array.shape + (1,) * (_BART_N_DIMS - array.ndim), order="F")


def _bart_check_dims(array: np.ndarray, allowed: tuple[int, ...], source: str, what: str) -> None:
    extra = [dim for dim, size in enumerate(array.shape) if size != 1 and dim not in allowed]
    if extra:
        raise InputError(f"{source}: {what} has size {array.shape[extra[0]]} in BART dimension "
                         f"{extra[0]}; the radial layout uses only dimensions {allowed}")


BART_GEOMETRY_KEYS = ("image_size", "fov_m")
"""Keys a BART protocol table has besides the protocol keys (BART files carry no geometry)."""


def _bart_protocol_fields(table: Mapping[str, Any], where: str,
                          given: ProtocolTable | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(Protocol keyword values, geometry) from a BART protocol table (and a ``--protocol``
    table on top); unknown keys are errors."""
    table = dict(table)
    missing = [key for key in BART_GEOMETRY_KEYS if key not in table]
    if missing:
        raise InputError(f"{where}: is missing {', '.join(missing)} (BART files carry no geometry)")
    given_fov = table["fov_m"]
    size, fov = (np.atleast_1d(table.pop(key)).tolist() for key in BART_GEOMETRY_KEYS)
    if not fov or len(fov) > 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                          for v in fov):
        raise InputError(f"{where}: fov_m must be the field of view in m, one length or two "
                         f"[fov_y, fov_x], got {given_fov!r}")
    fields = protocol_fields(ProtocolTable(table, where).values, given, where)
    fields["trajectory_kind"] = "radial"
    geometry = {"image_shape": tuple(size * 2 if len(size) == 1 else size),
                "fov": tuple(fov * 2 if len(fov) == 1 else fov)}
    return fields, geometry


def _bart_kept(array: np.ndarray, kept: tuple[int, ...]) -> np.ndarray:
    """`array` at index 0 of every dimension not in `kept` (kept dimensions in ascending order)."""
    return array[tuple(slice(None) if dim in kept else 0 for dim in range(array.ndim))]


SPOKE_DIMENSIONS = ("auto", "trs", "inversions")
"""What BART's dimension 2 (PHS1) of radial k-space counts: ``trs``, consecutive TRs of one
inversion (BART's binned single shot, TR = frame·spokes + spoke); ``inversions``, inversion
experiments sampled in the same TRs (TR = frame); ``auto`` tells them apart from the data
(:func:`spoke_dimension_evidence`)."""
CONSECUTIVE_BELOW, INVERSIONS_ABOVE = 2.0, 3.0
"""Bounds of the evidence ratio (:func:`spoke_dimension_evidence`): consecutive TRs give ≈ 1
(0.97 on a binned single shot), inversion experiments ≫ 1 (10–12 on BART's aligned
multi-inversion data of bench/bart_data.py); between them the data do not tell."""


def spoke_dimension_evidence(samples: np.ndarray, points: np.ndarray) -> float:
    """How much more the k-space centre changes from the last spoke of a frame to the first of
    the next than from spoke to spoke within a frame (mean |steps|, coil-combined magnitude of
    the two samples nearest k = 0; ``samples`` (time, spokes, coils, samples), ``points``
    (time, spokes, samples, 2)).  The centre does not depend on a spoke's angle, so spokes of
    one TR in several inversion experiments agree up to noise and the steps between frames
    carry the recovery: ≫ 1; consecutive TRs change as much within a frame as across: ≈ 1.
    NaN when the centre does not change at all."""
    nearest = np.argsort(np.linalg.norm(points, axis=-1), axis=-1)[..., :2]
    centre = np.take_along_axis(samples, nearest[:, :, None, :], axis=-1).astype(complex)
    with np.errstate(all="ignore"):  # non-finite data are refused after the reading
        level = np.linalg.norm(centre.mean(axis=-1), axis=-1)  # (time, spokes)
        within = float(np.abs(np.diff(level, axis=1)).mean())
        across = float(np.abs(level[1:, 0] - level[:-1, -1]).mean())
    if not (np.isfinite(within) and np.isfinite(across)):
        return np.nan
    return across / within if within > 0 else (np.inf if across > 0 else np.nan)


def _spoke_dimension(choice: str, samples: np.ndarray, points: np.ndarray,
                     where: str) -> tuple[str, tuple[str, ...]]:
    """(``trs`` or ``inversions``, the notes for the log) for BART data of more than one spoke
    per frame, by ``choice`` (:data:`SPOKE_DIMENSIONS`)."""
    n_time, n_spokes = samples.shape[:2]
    if choice != "auto":
        return choice, ()
    if n_time == 1:
        return "trs", (f"{n_spokes} spokes in BART dimension 2 and one frame: read as "
                       f"consecutive TRs of one inversion",)
    ratio = spoke_dimension_evidence(samples, points)
    said = "the k-space centre does not change" if np.isnan(ratio) else \
        "the k-space centre changes only between frames" if np.isinf(ratio) else \
        f"the k-space centre changes {ratio:.3g}× as much between frames as within them"
    if ratio > INVERSIONS_ABOVE:
        return "inversions", (f"BART dimension 2 ({n_spokes} spokes) read as inversion "
                              f"experiments sampled in the same {n_time} TRs ({said}); "
                              f"spoke_dimension = \"trs\" in {where} if they are consecutive TRs",)
    doubt = "" if ratio < CONSECUTIVE_BELOW else "the data do not tell clearly: "  # NaN too
    return "trs", (f"BART dimension 2 ({n_spokes} spokes) read as consecutive TRs of one "
                   f"inversion, {n_spokes * n_time} TRs ({doubt}{said}); spoke_dimension = "
                   f"\"inversions\" in {where} if each spoke is an inversion experiment",)


def _bart_acquisitions(kspace: np.ndarray, trajectory: np.ndarray, source: str,
                       spoke_dimension: str = "auto", where: str = "the protocol"
                       ) -> dict[str, Any]:
    """Acquisition arrays from BART radial k-space (1, samples, spokes, coils, …, time@10) and
    trajectory (3, samples, spokes, …, time@10 or 1); dimension 2 read as ``spoke_dimension``
    (:data:`SPOKE_DIMENSIONS`)."""
    kspace, trajectory = _bart_padded(kspace, source, "k-space"), _bart_padded(trajectory, source, "trajectory")
    _bart_check_dims(kspace, (_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME), source, "k-space")
    _bart_check_dims(trajectory, (0, _BART_READ, _BART_SPOKE, _BART_TIME), source, "trajectory")
    n_samples, n_spokes, n_time = (kspace.shape[d] for d in (_BART_READ, _BART_SPOKE, _BART_TIME))
    if trajectory.shape[0] != 3 or trajectory.shape[1:3] != (n_samples, n_spokes) \
            or trajectory.shape[_BART_TIME] not in (1, n_time):
        raise InputError(f"{source}: trajectory dimensions {trajectory.shape[:3]} (time "
                         f"{trajectory.shape[_BART_TIME]}) do not match the k-space's "
                         f"{kspace.shape[:3]} (time {n_time}), which need a trajectory of "
                         f"(3, {n_samples}, {n_spokes}) (time {n_time} or 1)")
    scale = max(1.0, float(np.abs(trajectory.real).max()))
    if np.abs(trajectory.imag).max() > 1e-6 * scale or np.abs(trajectory[2].real).max() > 1e-6 * scale:
        raise InputError(f"{source}: the trajectory must be real with a zero third (kz) row")
    # (samples, spokes, coils, time) → (time, spokes, coils, samples): acquisition = (TR, spoke).
    samples = _bart_kept(kspace, (_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME)).transpose(3, 1, 2, 0)
    points = np.broadcast_to(_bart_kept(trajectory, (0, _BART_READ, _BART_SPOKE, _BART_TIME))[:2].real,
                             (2, n_samples, n_spokes, n_time)).transpose(3, 2, 1, 0)
    n_acquisitions = n_time * n_spokes
    arrays = {"kspace": samples.reshape(n_acquisitions, kspace.shape[_BART_COIL], n_samples),
              "trajectory": points.reshape(n_acquisitions, n_samples, 2)}
    order, notes = ("inversions", ()) if n_spokes == 1 else _spoke_dimension(
        spoke_dimension, samples, points, where)
    if order == "trs":  # acquisition a = t·n_spokes + j is TR a of the one inversion
        zeros = np.zeros(n_acquisitions, int)
        return {**arrays, "repetition": np.arange(n_acquisitions), "inversion": zeros,
                "spoke": zeros, "notes": notes}
    return {**arrays, "repetition": np.repeat(np.arange(n_time), n_spokes),
            "inversion": np.tile(np.arange(n_spokes), n_time),
            "spoke": np.tile(np.arange(n_spokes), n_time), "notes": notes}


def read_bart_raw(kspace_base: str | os.PathLike, traj_base: str | os.PathLike,
                  protocol: str | os.PathLike | Mapping[str, Any],
                  given: ProtocolTable | None = None) -> RawData:
    """Read BART radial k-space and trajectory (.cfl/.hdr) with a protocol TOML file or dict
    (`given`, e.g. a ``seq_file``, overrides its protocol values).

    Layout and mapping: docs/formats.md, "BART". Spoke j of time frame t is read as TR
    t·n_spokes + j of one inversion (BART's binned single shot) or as TR t of inversion
    experiment j, as the table's ``spoke_dimension`` says or the data tell
    (:data:`SPOKE_DIMENSIONS`).
    """
    table, where = _bart_table(protocol)
    named = [key for key in ("kspace", "trajectory") if key in table]
    if named:
        verb = "names" if len(named) == 1 else "name"
        raise InputError(f"{where}: {' and '.join(named)} {verb} the files of a BART description, "
                         "but the k-space and trajectory are given here (--traj): leave them "
                         "out of this file, or read the data through the description (without "
                         "--traj)")
    description = cfl_paths(kspace_base)[0].with_suffix(".toml")
    notes = (f"{description} beside the data is not read: the trajectory and protocol given "
             "with them describe them",) if description.exists() else ()
    return _bart_raw(kspace_base, traj_base, table, where, given, notes)


def _bart_table(protocol: str | os.PathLike | Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """(protocol table, its name for messages) from a TOML file or a dict."""
    if isinstance(protocol, Mapping):
        return dict(protocol), "protocol"
    return read_toml(protocol, "protocol file"), str(protocol)


def _bart_raw(kspace_base: str | os.PathLike, traj_base: str | os.PathLike,
              table: Mapping[str, Any], where: str, given: ProtocolTable | None = None,
              notes: tuple = ()) -> RawData:
    table = dict(table)
    spoke_dimension = str(table.pop("spoke_dimension", "auto"))
    if spoke_dimension.lower() not in SPOKE_DIMENSIONS:
        raise InputError(f"{where}: spoke_dimension must be one of "
                         f"{', '.join(map(repr, SPOKE_DIMENSIONS))}, got {spoke_dimension!r}")
    fields, geometry = _bart_protocol_fields(table, where, given)
    source = os.fspath(kspace_base)
    arrays = _bart_acquisitions(read_cfl(kspace_base), read_cfl(traj_base), source,
                                spoke_dimension.lower(), where)
    arrays["notes"] = (*notes, *arrays["notes"])
    return assemble_raw(source, fields, **arrays, **geometry)


def described_files(path: str | os.PathLike) -> list[Path]:
    """Every file an input read through a BART description may read: the description
    ``<base>.toml`` (``path`` itself, or beside a ``<base>.cfl``/``.hdr``) and the .cfl/.hdr pairs
    of the k-space and trajectory it names; [] when there is none.  Best effort (an unreadable
    description names nothing more): the output checks use it so that no output replaces one
    of these inputs."""
    text = os.fspath(path)
    for suffix in (".cfl", ".hdr"):
        text = text.removesuffix(suffix)
    description = Path(text if text.endswith(".toml") else text + ".toml")
    if not files.exists(description, "file"):
        return []
    found = [description]
    try:
        table = read_toml(description, "BART description")
    except InputError:
        return found
    for base in _described_bases(description, table).values():
        if isinstance(base, str):
            found += cfl_paths(description.parent / base)
    return found


def _described_bases(description: Path, table: dict, kspace: str | None = None) -> dict:
    """The ``kspace`` and ``trajectory`` entries of a BART description's ``table`` (taken out
    of it), as given (BART file bases relative to the description, or whatever else is there);
    kspace defaults to ``kspace`` or, with ``<base>.hdr`` beside the description, its base."""
    if kspace is None and description.with_suffix(".hdr").exists():
        kspace = description.stem
    return {key: table.pop(key, default) for key, default in (("kspace", kspace),
                                                                ("trajectory", None))}


def read_bart_description(path: Path, kspace: str | None = None,
                          given: ProtocolTable | None = None) -> RawData:
    """BART raw data described by a TOML file with keys kspace, trajectory (BART file bases
    relative to the TOML file), image_size, fov_m and the protocol keys; kspace defaults to the
    TOML file's own base name when ``<base>.hdr`` lies beside it. `given` (a ``--protocol``
    table) overrides the file's protocol values."""
    table, where = _bart_table(path)
    bases = {}
    for key, value in _described_bases(path, table, kspace).items():
        if not isinstance(value, str):
            raise InputError(f"{where}: needs an entry {key} = \"<BART file base>\"")
        bases[key] = path.parent / value
    return _bart_raw(bases["kspace"], bases["trajectory"], table, where, given)


def bart_image(array: np.ndarray, source: str) -> np.ndarray:
    """A BART image (x, y, 1, …) as our (ny, nx) array indexed [iy, ix]."""
    if array.ndim < 2 or any(size != 1 for size in array.shape[2:]):
        raise InputError(f"{source}: a BART image must have dimensions (x, y, 1, ...), got {array.shape}")
    return array.reshape(array.shape[:2], order="F").T

