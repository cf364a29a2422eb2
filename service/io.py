"""File input and output of blochmap: raw k-space, maps, simulations, B1 maps and truths.

This is the only module of blochmap that imports h5py. It reads

* ISMRMRD HDF5 raw data (plain h5py, no ``ismrmrd`` package),
* blochmap's native HDF5 raw layout (``format = "blochmap-raw"``),
* BART ``.cfl/.hdr`` radial k-space plus a small TOML protocol file,

into one frozen, validated :class:`RawData`, and it writes the maps and simulation files whose
layout is a contract with the command line and the automated checks. Every file layout is
documented in ``docs/formats.md``.

Units: SI inside (s, m); the flip angle stays in degrees as the user gave it
(:attr:`Protocol.flip_angle_deg`); ISMRMRD's ms and mm are converted here, in
:func:`_seconds_from_ms` and friends, and nowhere else.

Every problem with a user's file raises :class:`service.errors.InputError` with one line that
names the file and the field. Problems in arrays handed over by blochmap's own code when writing
are bugs and raise ``ValueError``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tomllib
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from service import atomic
from service.errors import InputError

# --- vocabulary and limits ----------------------------------------------------------------

SEQUENCE_TYPES = ("IR-bSSFP",)
"""Sequence types the signal model knows."""
INVERSION_KINDS = ("ideal",)
"""Inversion pulse models: ``"ideal"`` is an instantaneous 180° rotation."""
TRAJECTORY_KINDS = ("radial", "cartesian")
MIN_IMAGE_SIZE = 4
"""Smallest image edge [pixels]."""
MAX_IMAGE_SIZE = 1024
"""Largest image edge [pixels]."""
TRAJECTORY_MARGIN = 1.01
"""Trajectory samples may reach ±N/2 times this factor [cycles per FOV]."""
HAMMING_WINDOW = 0.46
"""Window parameter of a Hamming-windowed sinc pulse [1]; the TOML default for ``rf_window``."""

ISMRMRD_NAMESPACE = "http://www.ismrm.org/ISMRMRD"
NATIVE_FORMAT, NATIVE_VERSION = "blochmap-raw", 1
MAPS_FORMAT, MAPS_VERSION = "blochmap-maps", 1
SIMULATION_FORMAT, SIMULATION_VERSION = "blochmap-simulation", 1

MAP_UNITS = {"T1": "s", "T2": "s", "M0": "a.u.", "coils": "a.u.", "B1": "1"}
"""Units attribute of each standard dataset of a maps file."""
SENSITIVITY_UNITS = {"R1": "s", "R2": "s", "M0": "1", "B1": "1"}
"""Units of dS/dp for each parameter p of a simulation file (S in units of M0, R in 1/s)."""
SIGNAL_UNITS = "1 (M0 = 1)"

# ISMRMRD acquisition flags (bit n has the value 1 << (n - 1)) of acquisitions that are not
# image data and that read_ismrmrd skips.
_ISMRMRD_NON_IMAGING_FLAG_BITS = {
    19: "noise measurement",
    20: "parallel calibration",
    23: "navigation",
    24: "phase correction",
    26: "HP feedback",
    27: "dummy scan",
    28: "RT feedback",
    29: "surface coil correction",
    30: "phase stabilisation reference",
    31: "phase stabilisation",
}
_ISMRMRD_NON_IMAGING_MASK = sum(1 << (bit - 1) for bit in _ISMRMRD_NON_IMAGING_FLAG_BITS)

# Placeholders the ISMRMRD schema requires but the on-resonance 2D model does not use.
_ISMRMRD_H1_FREQUENCY_HZ = 123_200_000
_ISMRMRD_SLICE_THICKNESS_MM = 5.0

# BART dimension positions (misc/mri.h) used by the radial layout.
_BART_N_DIMS = 16
_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME = 1, 2, 3, 10


def _seconds_from_ms(value: float) -> float:
    return value / 1000.0


def _ms_from_seconds(value: float) -> float:
    return value * 1000.0


def _metres_from_mm(value: float) -> float:
    return value / 1000.0


def _mm_from_metres(value: float) -> float:
    return value * 1000.0


# --- the raw data model -------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Protocol:
    """The sequence as the signal model needs it: IR-bSSFP with α/2 – TR/2 preparation.

    Validated on construction; a bad value raises :class:`InputError`.
    """

    tr: float
    """Repetition time [s]."""
    te: float
    """Echo time, counted from the start of the TR [s]."""
    flip_angle_deg: float
    """Nominal flip angle [deg]; the user-interface unit, kept as given."""
    rf_duration: float
    """Duration of each sinc RF pulse [s]; must be shorter than TR/2 (α/2 preparation)."""
    bwtp: float
    """Bandwidth-time product of the sinc pulse [1]."""
    rf_window: float
    """Window parameter α of the sinc pulse [1]: 0 none, 0.46 Hamming, 0.5 Hann."""
    n_repetitions: int
    """Number of TRs after each inversion [1] (largest repetition index + 1)."""
    trajectory_kind: str
    """``"radial"`` or ``"cartesian"``."""
    inversion: str = "ideal"
    """Inversion pulse model, one of :data:`INVERSION_KINDS`."""
    sequence_type: str = "IR-bSSFP"
    """Sequence, one of :data:`SEQUENCE_TYPES`."""
    flip_angles_deg: tuple | None = None
    """Per-TR flip angles [deg] of a variable flip-angle train (one per TR, each in (0, 180));
    None: every TR uses :attr:`flip_angle_deg`.  When given, :attr:`flip_angle_deg` is the
    first TR's value (the α/2 preparation uses half of it)."""

    def __post_init__(self):
        for name in ("tr", "te", "flip_angle_deg", "rf_duration", "bwtp", "rf_window"):
            object.__setattr__(self, name, _finite_number(getattr(self, name), name))
        object.__setattr__(self, "n_repetitions", _whole_number(self.n_repetitions, "n_repetitions"))
        if self.flip_angles_deg is not None:
            angles = tuple(_finite_number(value, "flip_angles_deg") for value in
                           np.atleast_1d(np.asarray(self.flip_angles_deg, dtype=object)))
            object.__setattr__(self, "flip_angles_deg", angles)
        _check_protocol_values(self)

    @property
    def variable_flip_angles(self) -> bool:
        """True for a variable flip-angle train (per-TR angles that are not all equal)."""
        return self.flip_angles_deg is not None and len(set(self.flip_angles_deg)) > 1

    def flip_angles(self) -> np.ndarray:
        """Flip angle of every TR [deg], shape (n_repetitions,)."""
        if self.flip_angles_deg is None:
            return np.full(self.n_repetitions, self.flip_angle_deg)
        return np.asarray(self.flip_angles_deg, dtype=float)


def _check_protocol_values(protocol: Protocol) -> None:
    """Raise InputError for the first physically impossible or unsupported protocol value."""
    p = protocol
    problems = [
        (p.tr <= 0, f"TR must be positive, got {p.tr:g} s"),
        (p.te <= 0, f"TE must be positive, got {p.te:g} s"),
        (p.te > p.tr, f"TE ({p.te:g} s) is longer than TR ({p.tr:g} s)"),
        (not 0 < p.flip_angle_deg < 180,
         f"flip angle must lie between 0 and 180 degrees (exclusive), got {p.flip_angle_deg:g}"),
        (p.flip_angles_deg is not None and len(p.flip_angles_deg) != p.n_repetitions,
         f"{len(p.flip_angles_deg or ())} per-TR flip angles for {p.n_repetitions} TRs"),
        (p.flip_angles_deg is not None and not all(0 < a < 180 for a in p.flip_angles_deg or ()),
         "every per-TR flip angle must lie between 0 and 180 degrees (exclusive)"),
        (p.flip_angles_deg is not None and bool(p.flip_angles_deg)
         and p.flip_angles_deg[0] != p.flip_angle_deg,
         f"flip_angle_deg ({p.flip_angle_deg:g}) must equal the first per-TR flip angle"),
        (p.rf_duration <= 0, f"RF pulse duration must be positive, got {p.rf_duration:g} s"),
        (p.rf_duration >= p.tr / 2,
         f"RF pulse duration ({p.rf_duration:g} s) must be shorter than TR/2 ({p.tr / 2:g} s) "
         "for the alpha/2 - TR/2 preparation"),
        (p.bwtp <= 0, f"bandwidth-time product bwtp must be positive, got {p.bwtp:g}"),
        (not 0 <= p.rf_window <= 1, f"rf_window must lie in [0, 1], got {p.rf_window:g}"),
        (p.n_repetitions < 1, f"there must be at least one repetition, got {p.n_repetitions}"),
        (p.trajectory_kind not in TRAJECTORY_KINDS,
         f"unknown trajectory {p.trajectory_kind!r} (known: {', '.join(TRAJECTORY_KINDS)})"),
        (p.inversion not in INVERSION_KINDS,
         f"unknown inversion {p.inversion!r} (known: {', '.join(INVERSION_KINDS)})"),
        (p.sequence_type not in SEQUENCE_TYPES,
         f"unknown sequence_type {p.sequence_type!r} (known: {', '.join(SEQUENCE_TYPES)})"),
    ]
    for failed, message in problems:
        if failed:
            raise InputError(message)


@dataclass(frozen=True, kw_only=True)
class RawData:
    """Multi-coil k-space of one 2D IR-bSSFP experiment, with its protocol.

    Arrays are stored as read-only views; the caller's arrays are never modified. Validated on
    construction; a bad value raises :class:`InputError` naming :attr:`source`.
    """

    kspace: np.ndarray
    """complex64 (n_acquisitions, n_coils, n_samples) [a.u.]."""
    trajectory: np.ndarray | None
    """float32 (n_acquisitions, n_samples, 2): (kx, ky) [cycles per FOV], kx along image axis 1
    (columns, x) and ky along image axis 0 (rows, y); None for Cartesian data, whose
    phase-encode line indices are :attr:`spoke`."""
    repetition: np.ndarray
    """int64 (n_acquisitions,): index of the TR after the inversion, 0-based."""
    inversion: np.ndarray
    """int64 (n_acquisitions,): index of the inversion experiment (ISMRMRD ``idx.set``)."""
    spoke: np.ndarray
    """int64 (n_acquisitions,): ISMRMRD ``idx.kspace_encode_step_1`` - the spoke index (radial)
    or the phase-encode line 0 … ny-1 with the k-space centre at ny // 2 (Cartesian)."""
    image_shape: tuple[int, int]
    """(ny, nx) [pixels], ISMRMRD ``reconSpace/matrixSize`` (y, x)."""
    fov: tuple[float, float]
    """(fov_y, fov_x) field of view [m]."""
    protocol: Protocol
    source: str = ""
    """Where the data came from (a path), used in error messages."""

    def __post_init__(self):
        where = self.source or "raw data"
        with _naming(where):
            _normalise_raw(self)

    @property
    def n_acquisitions(self) -> int:
        return self.kspace.shape[0]

    @property
    def n_coils(self) -> int:
        return self.kspace.shape[1]

    @property
    def n_samples(self) -> int:
        return self.kspace.shape[2]

    @property
    def phase_encode_lines(self) -> np.ndarray:
        """Cartesian phase-encode line per acquisition (0 … ny-1, centre ny // 2)."""
        if self.protocol.trajectory_kind != "cartesian":
            raise ValueError("phase-encode lines exist only for Cartesian data")
        return self.spoke


def _normalise_raw(raw: RawData) -> None:
    """Validate `raw` and store read-only, correctly typed arrays in it."""
    if not isinstance(raw.protocol, Protocol):
        raise InputError("protocol is missing")
    kspace = _readonly(_finite_array(raw.kspace, np.complex64, "k-space data"))
    if kspace.ndim != 3 or 0 in kspace.shape:
        raise InputError(
            f"k-space must be a non-empty (acquisitions, coils, samples) array, got shape {kspace.shape}")
    object.__setattr__(raw, "kspace", kspace)
    object.__setattr__(raw, "image_shape", _image_shape(raw.image_shape))
    object.__setattr__(raw, "fov", _field_of_view(raw.fov))
    for name in ("repetition", "inversion", "spoke"):
        object.__setattr__(raw, name, _index_array(getattr(raw, name), name, kspace.shape[0]))
    if raw.repetition.max() + 1 != raw.protocol.n_repetitions:
        raise InputError(f"the largest repetition index is {raw.repetition.max()}, but the protocol "
                         f"announces {raw.protocol.n_repetitions} repetitions")
    object.__setattr__(raw, "trajectory", _checked_trajectory(raw))


def _checked_trajectory(raw: RawData) -> np.ndarray | None:
    """The validated trajectory of `raw` (None for Cartesian data)."""
    ny, nx = raw.image_shape
    if raw.protocol.trajectory_kind == "cartesian":
        if raw.trajectory is not None:
            raise InputError("Cartesian data must not carry a trajectory")
        if raw.spoke.max() >= ny:
            raise InputError(f"phase-encode line {raw.spoke.max()} lies outside the {ny} image rows")
        return None
    if raw.trajectory is None:
        raise InputError("radial data needs a trajectory")
    trajectory = _readonly(_finite_array(raw.trajectory, np.float32, "trajectory"))
    expected = (raw.kspace.shape[0], raw.kspace.shape[2], 2)
    if trajectory.shape != expected:
        raise InputError(f"trajectory has shape {trajectory.shape}, expected {expected} "
                         "(acquisitions, samples, kx/ky)")
    for axis, (name, size) in enumerate((("kx", nx), ("ky", ny))):
        reach = float(np.abs(trajectory[..., axis]).max())
        if reach > size / 2 * TRAJECTORY_MARGIN:
            raise InputError(f"trajectory {name} reaches {reach:g} cycles/FOV, beyond +/-{size / 2:g} "
                             f"for an image {size} pixels wide (is it in cycles per FOV?)")
    return trajectory


# --- small validation helpers -------------------------------------------------------------


@contextlib.contextmanager
def _naming(where: str) -> Iterator[None]:
    """Prefix InputErrors raised inside with `where` (a file name), unless they name it."""
    try:
        yield
    except InputError as error:
        if str(error).startswith(f"{where}:"):
            raise
        raise InputError(f"{where}: {error}") from None


def _finite_number(value: Any, name: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise InputError(f"{name} must be finite, got {value!r}")
    return float(value)


def _whole_number(value: Any, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be a whole number, got {value!r}")
    return int(value)


def _readonly(array: np.ndarray) -> np.ndarray:
    """A read-only view of `array` (the array itself keeps its flags)."""
    view = array.view()
    view.flags.writeable = False
    return view


def _finite_array(values: Any, dtype: type, name: str) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype.kind not in "biufc" or (array.dtype.kind == "c" and np.dtype(dtype).kind != "c"):
        raise InputError(f"{name} has data type {array.dtype}, expected {np.dtype(dtype)}")
    array = array.astype(dtype, copy=False)
    if not np.isfinite(array).all():
        first = np.argwhere(~np.isfinite(array))[0]
        raise InputError(f"{name} contains NaN or infinite values (first at index {tuple(first.tolist())})")
    return array


def _index_array(values: Any, name: str, length: int) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype.kind not in "iu":
        raise InputError(f"{name} indices must be integers, got data type {array.dtype}")
    if array.shape != (length,):
        raise InputError(f"{name} has shape {array.shape}, expected ({length},), one per acquisition")
    if array.min() < 0:
        raise InputError(f"{name} indices must not be negative, got {array.min()}")
    return _readonly(array.astype(np.int64, copy=False))


def _image_shape(shape: Any) -> tuple[int, int]:
    values = tuple(np.atleast_1d(np.asarray(shape)).tolist())
    if len(values) != 2 or not all(isinstance(v, int) for v in values):
        raise InputError(f"image size must be two whole numbers (ny, nx), got {shape!r}")
    if not all(MIN_IMAGE_SIZE <= v <= MAX_IMAGE_SIZE for v in values):
        raise InputError(f"image size ny={values[0]}, nx={values[1]} is outside "
                         f"{MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} pixels per edge")
    return values


def _field_of_view(fov: Any) -> tuple[float, float]:
    values = tuple(float(v) for v in np.atleast_1d(np.asarray(fov, dtype=float)).tolist())
    if len(values) != 2 or not all(math.isfinite(v) and v > 0 for v in values):
        raise InputError(f"field of view must be two positive lengths (fov_y, fov_x) in m, got {fov!r}")
    return values


def _assemble_raw(source: str, protocol_fields: Mapping[str, Any], **arrays: Any) -> RawData:
    """RawData from a reader's arrays and protocol values; errors name `source`."""
    with _naming(source):
        repetition = np.asarray(arrays["repetition"])
        if repetition.size == 0:
            raise InputError("there are no acquisitions")
        protocol = Protocol(n_repetitions=int(repetition.max()) + 1, **protocol_fields)
        return RawData(protocol=protocol, source=source, **arrays)


# --- files --------------------------------------------------------------------------------


def _first_line(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


def _existing_file(path: str | os.PathLike) -> Path:
    """`path` as a Path, or InputError if it is no readable, non-empty file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: is not a file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    return path


@contextlib.contextmanager
def _open_hdf5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open an HDF5 file for reading; failures, also while reading, become one-line InputErrors."""
    path = _existing_file(path)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: is not an HDF5 file")
    try:
        with h5py.File(path, "r") as file:
            yield file
    except (OSError, RuntimeError) as error:
        raise InputError(f"{path}: cannot read the HDF5 file, is it truncated or damaged? "
                         f"({_first_line(error)})") from None


@contextlib.contextmanager
def _atomic(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`, renamed to `path` on success (service/atomic.py);
    a missing directory or a failed write is an InputError."""
    final = Path(path)
    if not final.parent.is_dir():
        raise InputError(f"{final}: the directory {final.parent} does not exist")
    try:
        with atomic.replacing(final) as temporary:
            yield temporary
    except OSError as error:
        raise InputError(f"{final}: cannot write the file ({_first_line(error)})") from None


def _dataset(file: h5py.File, name: str, kinds: str, expected: str) -> np.ndarray:
    """Read dataset `name`, requiring a numpy dtype kind among `kinds` (e.g. "c", "iu")."""
    node = file.get(name)
    if not isinstance(node, h5py.Dataset):
        raise InputError(f"{file.filename}: has no dataset /{name.lstrip('/')}")
    if node.dtype.kind not in kinds:
        raise InputError(f"{file.filename}: /{name.lstrip('/')} has data type {node.dtype}, expected {expected}")
    return node[()]


def _attribute(file: h5py.File, name: str) -> Any:
    """Attribute `name` of the root group, strings decoded; InputError if missing."""
    if name not in file.attrs:
        raise InputError(f"{file.filename}: has no attribute {name!r}")
    value = file.attrs[name]
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value.item() if isinstance(value, np.generic) else value


def _format_of(file: h5py.File) -> str | None:
    """The root ``format`` attribute, or None."""
    found = file.attrs.get("format")
    return found.decode(errors="replace") if isinstance(found, bytes) else found


def _format_note(found: str | None) -> str:
    return f"format attribute {found!r}" if found is not None else "no format attribute"


def _check_format(file: h5py.File, expected: str, version: int) -> None:
    found = _format_of(file)
    if found != expected:
        raise InputError(f"{file.filename}: is not a {expected} file ({_format_note(found)})")
    found_version = _attribute(file, "version")
    if not isinstance(found_version, int) or not 1 <= found_version <= version:
        raise InputError(f"{file.filename}: {expected} version {found_version!r} is not supported "
                         f"(this blochmap reads up to {version})")


def _write_attributes(node: h5py.HLObject, attrs: Mapping[str, Any]) -> None:
    for name, value in attrs.items():
        node.attrs[name] = value


# --- ISMRMRD ------------------------------------------------------------------------------

_ISMRMRD_IDX = np.dtype([
    ("kspace_encode_step_1", "<u2"), ("kspace_encode_step_2", "<u2"), ("average", "<u2"),
    ("slice", "<u2"), ("contrast", "<u2"), ("phase", "<u2"), ("repetition", "<u2"),
    ("set", "<u2"), ("segment", "<u2"), ("user", "<u2", (8,)),
])
_ISMRMRD_HEAD = np.dtype([
    ("version", "<u2"), ("flags", "<u8"), ("measurement_uid", "<u4"), ("scan_counter", "<u4"),
    ("acquisition_time_stamp", "<u4"), ("physiology_time_stamp", "<u4", (3,)),
    ("number_of_samples", "<u2"), ("available_channels", "<u2"), ("active_channels", "<u2"),
    ("channel_mask", "<u8", (16,)), ("discard_pre", "<u2"), ("discard_post", "<u2"),
    ("center_sample", "<u2"), ("encoding_space_ref", "<u2"), ("trajectory_dimensions", "<u2"),
    ("sample_time_us", "<f4"), ("position", "<f4", (3,)), ("read_dir", "<f4", (3,)),
    ("phase_dir", "<f4", (3,)), ("slice_dir", "<f4", (3,)), ("patient_table_position", "<f4", (3,)),
    ("idx", _ISMRMRD_IDX), ("user_int", "<i4", (8,)), ("user_float", "<f4", (8,)),
])
_ISMRMRD_ACQUISITION = np.dtype([
    ("head", _ISMRMRD_HEAD),
    ("traj", h5py.vlen_dtype(np.dtype("<f4"))),
    ("data", h5py.vlen_dtype(np.dtype("<f4"))),
])
"""The compound type of ``/dataset/data`` as the official ISMRMRD library writes it (v1)."""
_ISMRMRD_TRAJECTORY_NAMES = {"radial": "radial", "goldenangle": "radial", "cartesian": "cartesian"}


class _XmlHeader:
    """Typed look-ups in an ISMRMRD XML header; missing or bad fields raise InputError."""

    def __init__(self, text: str, source: str):
        self.source = source
        try:
            self.root = ElementTree.fromstring(text)
        except ElementTree.ParseError as error:
            raise InputError(f"{source}: /dataset/xml is not well-formed XML ({error})") from None
        namespace, _, name = self.root.tag[1:].rpartition("}") if self.root.tag.startswith("{") \
            else ("", "", self.root.tag)
        if name != "ismrmrdHeader" or namespace not in ("", ISMRMRD_NAMESPACE):
            raise InputError(f"{source}: /dataset/xml is not an ISMRMRD header (root element {self.root.tag!r})")
        self.prefix = f"{{{namespace}}}" if namespace else ""

    def _qualified(self, path: str) -> str:
        return "/".join(self.prefix + part for part in path.split("/"))

    def all(self, path: str, within: ElementTree.Element | None = None) -> list[ElementTree.Element]:
        return (self.root if within is None else within).findall(self._qualified(path))

    def text(self, path: str, within: ElementTree.Element | None = None) -> str:
        found = self.all(path, within)
        if not found or not (found[0].text or "").strip():
            raise InputError(f"{self.source}: the XML header has no {path}")
        return found[0].text.strip()

    def number(self, path: str, kind: type = float, within: ElementTree.Element | None = None):
        return self._parsed(self.text(path, within), path, kind)

    def numbers(self, path: str, kind: type = float, within: ElementTree.Element | None = None) -> list:
        """Every occurrence of a repeatable field (schema maxOccurs unbounded), in file order."""
        found = self.all(path, within)
        if not found or not all((element.text or "").strip() for element in found):
            raise InputError(f"{self.source}: the XML header has no {path}")
        return [self._parsed(element.text.strip(), path, kind) for element in found]

    def _parsed(self, text: str, path: str, kind: type):
        try:
            return kind(text)
        except ValueError:
            raise InputError(f"{self.source}: XML header field {path} = {text!r} is not "
                             f"{'a whole number' if kind is int else 'a number'}") from None

    def user_parameters(self, kind: str) -> dict[str, str]:
        """name → value text of all userParameters/userParameter<kind> entries."""
        entries = self.all(f"userParameters/userParameter{kind}")
        return {self.text("name", entry): self.text("value", entry) for entry in entries}


def _ismrmrd_geometry(header: _XmlHeader) -> dict[str, Any]:
    """Trajectory kind, image shape (ny, nx) and FOV [m] from the single encoding."""
    encodings = header.all("encoding")
    if len(encodings) != 1:
        raise InputError(f"{header.source}: the XML header has {len(encodings)} encodings; "
                         "blochmap reads files with exactly one")
    encoding = encodings[0]
    kind = header.text("trajectory", encoding)
    if kind not in _ISMRMRD_TRAJECTORY_NAMES:
        raise InputError(f"{header.source}: encoding/trajectory {kind!r} is not supported "
                         "(radial or cartesian)")
    matrix, fov = "reconSpace/matrixSize", "reconSpace/fieldOfView_mm"
    if header.all(f"{matrix}/z", encoding) and header.number(f"{matrix}/z", int, encoding) != 1:
        raise InputError(f"{header.source}: encoding/{matrix}/z is not 1; blochmap reconstructs 2D slices")
    return {
        "trajectory_kind": _ISMRMRD_TRAJECTORY_NAMES[kind],
        "image_shape": (header.number(f"{matrix}/y", int, encoding), header.number(f"{matrix}/x", int, encoding)),
        "fov": (_metres_from_mm(header.number(f"{fov}/y", float, encoding)),
                _metres_from_mm(header.number(f"{fov}/x", float, encoding))),
    }


def _ismrmrd_protocol_fields(header: _XmlHeader) -> dict[str, Any]:
    """Protocol values (SI, flip angle in degrees) from sequenceParameters and userParameters."""
    doubles, strings = header.user_parameters("Double"), header.user_parameters("String")

    def user_double(name: str) -> float:
        if name not in doubles:
            raise InputError(f"{header.source}: the XML header has no userParameterDouble {name!r}")
        try:
            return float(doubles[name])
        except ValueError:
            raise InputError(f"{header.source}: userParameterDouble {name!r} = {doubles[name]!r} "
                             "is not a number") from None

    if "inversion" not in strings:
        raise InputError(f"{header.source}: the XML header has no userParameterString 'inversion'")
    flip_angles = header.numbers("sequenceParameters/flipAngle_deg")
    return {
        "tr": _seconds_from_ms(header.number("sequenceParameters/TR")),
        "te": _seconds_from_ms(header.number("sequenceParameters/TE")),
        "flip_angle_deg": flip_angles[0],
        "flip_angles_deg": tuple(flip_angles) if len(flip_angles) > 1 else None,
        "sequence_type": header.text("sequenceParameters/sequence_type"),
        "rf_duration": user_double("rf_duration_s"),
        "bwtp": user_double("bwtp"),
        "rf_window": user_double("rf_window"),
        "inversion": strings["inversion"],
    }


def _ismrmrd_xml_text(file: h5py.File) -> str:
    node = file.get("dataset/xml")
    if not isinstance(node, h5py.Dataset):
        raise InputError(f"{file.filename}: has no /dataset/xml header; is it an ISMRMRD file?")
    value = node[()]
    if isinstance(value, np.ndarray):
        if value.size != 1:
            raise InputError(f"{file.filename}: /dataset/xml holds {value.size} entries, expected one header")
        value = value.reshape(-1)[0]
    if isinstance(value, bytes):
        try:
            value = value.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{file.filename}: /dataset/xml is not UTF-8 text") from None
    if not isinstance(value, str):
        raise InputError(f"{file.filename}: /dataset/xml is not text (data type {node.dtype})")
    return value


def _ismrmrd_table(file: h5py.File) -> np.ndarray:
    """The acquisition table /dataset/data, after checking its compound type."""
    node = file.get("dataset/data")
    if not isinstance(node, h5py.Dataset):
        raise InputError(f"{file.filename}: has no /dataset/data acquisitions")
    names = node.dtype.names or ()
    if not {"head", "traj", "data"} <= set(names):
        raise InputError(f"{file.filename}: /dataset/data is not an ISMRMRD acquisition table "
                         f"(fields {list(names)}, expected head, traj, data)")
    for field in ("traj", "data"):
        base = h5py.check_vlen_dtype(node.dtype.fields[field][0])
        if base is None or base.kind != "f":
            raise InputError(f"{file.filename}: /dataset/data field {field} has the wrong data type "
                             "(expected variable-length float32)")
    head = node.dtype.fields["head"][0]
    needed = ("flags", "number_of_samples", "active_channels", "trajectory_dimensions",
              "discard_pre", "discard_post", "idx")
    missing = [name for name in needed if name not in (head.names or ())]
    missing += [f"idx.{name}" for name in ("kspace_encode_step_1", "repetition", "set")
                if "idx" in (head.names or ()) and name not in (head.fields["idx"][0].names or ())]
    if missing:
        raise InputError(f"{file.filename}: /dataset/data head lacks {', '.join(missing)}")
    if node.ndim != 1 or node.shape[0] == 0:
        raise InputError(f"{file.filename}: /dataset/data holds no acquisitions")
    return node[()]


def _one_value(values: np.ndarray, name: str, source: str) -> int:
    distinct = np.unique(values)
    if distinct.size != 1:
        raise InputError(f"{source}: head.{name} varies between acquisitions "
                         f"({distinct[:4].tolist()} ...); blochmap needs it constant")
    return int(distinct[0])


def _stacked(column: np.ndarray, length: int, name: str, source: str) -> np.ndarray:
    """Stack a column of variable-length float arrays into (n, length) float32."""
    lengths = np.fromiter((entry.size for entry in column), dtype=np.int64, count=column.size)
    wrong = np.flatnonzero(lengths != length)
    if wrong.size:
        raise InputError(f"{source}: acquisition {wrong[0]} has {lengths[wrong[0]]} {name} values, "
                         f"expected {length}")
    if length == 0:
        return np.zeros((column.size, 0), np.float32)
    return np.concatenate(list(column)).astype(np.float32, copy=False).reshape(column.size, length)


def _ismrmrd_arrays(table: np.ndarray, trajectory_kind: str, source: str) -> dict[str, Any]:
    """k-space, trajectory and indices of the imaging acquisitions of an ISMRMRD table."""
    imaging = (table["head"]["flags"].astype(np.uint64) & np.uint64(_ISMRMRD_NON_IMAGING_MASK)) == 0
    if not imaging.any():
        raise InputError(f"{source}: /dataset/data holds no imaging acquisitions "
                         "(all are noise, calibration or other non-image scans)")
    table = table[imaging]
    head = table["head"]
    n_samples, n_coils, n_dims = (_one_value(head[name], name, source) for name in
                                  ("number_of_samples", "active_channels", "trajectory_dimensions"))
    if head["discard_pre"].any() or head["discard_post"].any():
        raise InputError(f"{source}: head.discard_pre/discard_post are set; blochmap does not trim samples")
    data = _stacked(table["data"], 2 * n_coils * n_samples, "data", source)
    kspace = data.view(np.complex64).reshape(table.size, n_coils, n_samples)
    trajectory = None
    if trajectory_kind == "radial":
        if n_dims not in (2, 3):
            raise InputError(f"{source}: head.trajectory_dimensions is {n_dims}; radial data needs 2")
        points = _stacked(table["traj"], n_dims * n_samples, "traj", source).reshape(table.size, n_samples, n_dims)
        if n_dims == 3 and np.abs(points[..., 2]).max() > 0:
            raise InputError(f"{source}: the trajectory has a kz component; blochmap reconstructs 2D slices")
        trajectory = points[..., :2]
    idx = head["idx"]
    return {"kspace": kspace, "trajectory": trajectory, "repetition": idx["repetition"],
            "inversion": idx["set"], "spoke": idx["kspace_encode_step_1"]}


def read_ismrmrd(path: str | os.PathLike) -> RawData:
    """Read an ISMRMRD HDF5 raw-data file (layout: docs/formats.md, "ISMRMRD").

    Acquisitions flagged as noise, calibration, navigator, dummy scan etc. are skipped.
    Raises InputError with one line naming the file for anything that cannot be used.
    """
    source = str(path)
    with _open_hdf5(path) as file:
        header = _XmlHeader(_ismrmrd_xml_text(file), source)
        geometry = _ismrmrd_geometry(header)
        protocol_fields = _ismrmrd_protocol_fields(header)
        table = _ismrmrd_table(file)
    arrays = _ismrmrd_arrays(table, geometry["trajectory_kind"], source)
    _check_flip_angle_count(protocol_fields["flip_angles_deg"], int(arrays["repetition"].max()) + 1, source)
    protocol_fields["trajectory_kind"] = geometry.pop("trajectory_kind")
    return _assemble_raw(source, protocol_fields, **arrays, **geometry)


def _check_flip_angle_count(flip_angles: tuple | None, n_repetitions: int, source: str) -> None:
    """InputError unless an ISMRMRD header repeats flipAngle_deg once or once per TR."""
    if flip_angles is not None and len(flip_angles) != n_repetitions:
        raise InputError(f"{source}: sequenceParameters has {len(flip_angles)} flipAngle_deg values "
                         f"but the data have {n_repetitions} TRs (give one flip angle, or one per TR)")


def _exact_text(value: float) -> str:
    """`value` in at most 12 digits when that reads back exactly, else in full (repr)."""
    short = f"{value:.12g}"
    return short if float(short) == value else repr(float(value))


def _xml_element(parent: ElementTree.Element, tag: str, text: Any = None) -> ElementTree.Element:
    element = ElementTree.SubElement(parent, tag)
    if text is not None:
        element.text = f"{text:.12g}" if isinstance(text, float) else str(text)
    return element


def _xml_fields(parent: ElementTree.Element, tag: str, values: Mapping[str, Any]) -> None:
    element = _xml_element(parent, tag)
    for name, value in values.items():
        _xml_element(element, name, value)


def _ismrmrd_header_xml(raw: RawData) -> str:
    """The ISMRMRD XML header for `raw`, structured like the official library's."""
    p, (ny, nx), (fov_y, fov_x) = raw.protocol, raw.image_shape, raw.fov
    root = ElementTree.Element("ismrmrdHeader", xmlns=ISMRMRD_NAMESPACE)
    _xml_fields(root, "acquisitionSystemInformation", {"receiverChannels": raw.n_coils})
    _xml_fields(root, "experimentalConditions", {"H1resonanceFrequency_Hz": _ISMRMRD_H1_FREQUENCY_HZ})
    encoding = _xml_element(root, "encoding")
    encoded_fov_x = _mm_from_metres(fov_x) * raw.n_samples / nx
    for space, size, fov in (("encodedSpace", (raw.n_samples, ny), (encoded_fov_x, _mm_from_metres(fov_y))),
                             ("reconSpace", (nx, ny), (_mm_from_metres(fov_x), _mm_from_metres(fov_y)))):
        element = _xml_element(encoding, space)
        _xml_fields(element, "matrixSize", {"x": size[0], "y": size[1], "z": 1})
        _xml_fields(element, "fieldOfView_mm", {"x": fov[0], "y": fov[1], "z": _ISMRMRD_SLICE_THICKNESS_MM})
    limits = _xml_element(encoding, "encodingLimits")
    centre = ny // 2 if p.trajectory_kind == "cartesian" else 0
    for name, values, center in (("kspace_encoding_step_1", raw.spoke, centre),
                                 ("repetition", raw.repetition, 0), ("set", raw.inversion, 0)):
        _xml_fields(limits, name, {"minimum": 0, "maximum": int(values.max()), "center": center})
    _xml_element(encoding, "trajectory", p.trajectory_kind)
    _ismrmrd_sequence_parameters(root, p)
    user = _xml_element(root, "userParameters")
    for kind, name, value in (("Double", "rf_duration_s", p.rf_duration), ("Double", "bwtp", p.bwtp),
                              ("Double", "rf_window", p.rf_window), ("String", "inversion", p.inversion)):
        _xml_fields(user, f"userParameter{kind}", {"name": name, "value": value})
    ElementTree.indent(root, space=" ")
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ElementTree.tostring(root, encoding="unicode") + "\n"


def _ismrmrd_sequence_parameters(root: ElementTree.Element, protocol: Protocol) -> None:
    """sequenceParameters in the schema's order; a variable flip-angle train repeats
    flipAngle_deg once per TR (the schema allows any number), written so it reads back exactly."""
    p = protocol
    element = _xml_element(root, "sequenceParameters")
    for name, value in (("TR", _ms_from_seconds(p.tr)), ("TE", _ms_from_seconds(p.te)), ("TI", 0.0)):
        _xml_element(element, name, value)
    angles = (p.flip_angle_deg,) if p.flip_angles_deg is None else p.flip_angles_deg
    for angle in angles:
        _xml_element(element, "flipAngle_deg", _exact_text(angle))
    _xml_element(element, "sequence_type", p.sequence_type)


def _ismrmrd_acquisition_table(raw: RawData) -> np.ndarray:
    """The /dataset/data compound rows for `raw`; head fields blochmap does not use are zero."""
    largest = max(raw.n_samples, raw.n_coils, int(raw.spoke.max()), int(raw.repetition.max()),
                  int(raw.inversion.max()))
    if largest > np.iinfo(np.uint16).max:
        raise InputError(f"{raw.source or 'raw data'}: a size or index ({largest}) exceeds the "
                         "16-bit fields of the ISMRMRD acquisition header")
    table = np.zeros(raw.n_acquisitions, _ISMRMRD_ACQUISITION)
    head = table["head"]
    head["version"] = 1
    head["scan_counter"] = np.arange(raw.n_acquisitions)
    head["number_of_samples"] = raw.n_samples
    head["available_channels"] = head["active_channels"] = raw.n_coils
    head["center_sample"] = raw.n_samples // 2
    head["idx"]["kspace_encode_step_1"] = raw.spoke
    head["idx"]["repetition"] = raw.repetition
    head["idx"]["set"] = raw.inversion
    samples = np.ascontiguousarray(raw.kspace).view(np.float32).reshape(raw.n_acquisitions, -1)
    if raw.trajectory is None:
        points = np.zeros((raw.n_acquisitions, 0), np.float32)
    else:
        head["trajectory_dimensions"] = 2
        points = np.ascontiguousarray(raw.trajectory).reshape(raw.n_acquisitions, -1)
    table["head"] = head
    for row in range(raw.n_acquisitions):
        table["data"][row] = samples[row]
        table["traj"][row] = points[row]
    return table


def write_ismrmrd(path: str | os.PathLike, raw: RawData) -> None:
    """Write `raw` as an ISMRMRD HDF5 file (the layout :func:`read_ismrmrd` and the official
    ISMRMRD tools read); written to a temporary name and renamed, so it appears complete or not
    at all."""
    header = _ismrmrd_header_xml(raw)
    table = _ismrmrd_acquisition_table(raw)
    with _atomic(path) as temporary, h5py.File(temporary, "w") as file:
        group = file.create_group("dataset")
        xml = group.create_dataset("xml", shape=(1,), dtype=h5py.string_dtype("ascii"))
        xml[0] = header.encode("ascii")
        group.create_dataset("data", data=table, maxshape=(None,), chunks=(min(table.size, 1024),))


# --- blochmap native raw layout -------------------------------------------------------------


def read_native(path: str | os.PathLike) -> RawData:
    """Read blochmap's native HDF5 raw layout (``format = "blochmap-raw"``, docs/formats.md)."""
    source = str(path)
    with _open_hdf5(path) as file:
        _check_format(file, NATIVE_FORMAT, NATIVE_VERSION)
        attribute = {name: _attribute(file, name) for name in (
            "tr_s", "te_s", "flip_angle_deg", "rf_duration_s", "bwtp", "rf_window", "inversion",
            "sequence_type", "trajectory_kind", "image_shape", "fov_m")}
        arrays = {name: _dataset(file, name, "iu", "integers") for name in ("repetition", "inversion", "spoke")}
        arrays["kspace"] = _dataset(file, "kspace", "c", "complex64")
        arrays["trajectory"] = (_dataset(file, "trajectory", "f", "float32")
                                if attribute["trajectory_kind"] == "radial" else None)
        flip_angles = _native_flip_angles(file)
    protocol_fields = {
        "tr": attribute["tr_s"], "te": attribute["te_s"], "flip_angle_deg": attribute["flip_angle_deg"],
        "flip_angles_deg": flip_angles,
        "rf_duration": attribute["rf_duration_s"], "bwtp": attribute["bwtp"],
        "rf_window": attribute["rf_window"], "inversion": attribute["inversion"],
        "sequence_type": attribute["sequence_type"], "trajectory_kind": attribute["trajectory_kind"]}
    return _assemble_raw(source, protocol_fields, image_shape=attribute["image_shape"],
                         fov=attribute["fov_m"], **arrays)


def _native_flip_angles(file: h5py.File) -> tuple[float, ...] | None:
    """The optional per-TR flip angles [deg] (dataset /flip_angles_deg), or None."""
    if "flip_angles_deg" not in file:
        return None
    values = _dataset(file, "flip_angles_deg", "iuf", "float64")
    if values.ndim != 1:
        raise InputError(f"{file.filename}: /flip_angles_deg has shape {values.shape}, "
                         "expected one flip angle per TR")
    return tuple(values.astype(np.float64).tolist())


def write_native(path: str | os.PathLike, raw: RawData) -> None:
    """Write `raw` in blochmap's native HDF5 raw layout (docs/formats.md), atomically."""
    p = raw.protocol
    attrs = {
        "format": NATIVE_FORMAT, "version": NATIVE_VERSION, "tr_s": p.tr, "te_s": p.te,
        "flip_angle_deg": p.flip_angle_deg, "rf_duration_s": p.rf_duration, "bwtp": p.bwtp,
        "rf_window": p.rf_window, "inversion": p.inversion, "sequence_type": p.sequence_type,
        "trajectory_kind": p.trajectory_kind, "image_shape": np.asarray(raw.image_shape, np.int64),
        "fov_m": np.asarray(raw.fov, np.float64)}
    with _atomic(path) as temporary, h5py.File(temporary, "w") as file:
        _write_attributes(file, attrs)
        file.create_dataset("kspace", data=raw.kspace)
        if raw.trajectory is not None:
            file.create_dataset("trajectory", data=raw.trajectory).attrs["units"] = "cycles/FOV"
        for name in ("repetition", "inversion", "spoke"):
            file.create_dataset(name, data=getattr(raw, name))
        if p.flip_angles_deg is not None:
            file.create_dataset("flip_angles_deg", data=p.flip_angles()).attrs["units"] = "deg"


# --- BART cfl/hdr ---------------------------------------------------------------------------


def _cfl_paths(base: str | os.PathLike) -> tuple[Path, Path]:
    """(header, data) paths of a BART array; `base` may end in .cfl or .hdr."""
    text = os.fspath(base)
    for suffix in (".cfl", ".hdr"):
        if text.endswith(suffix):
            text = text[: -len(suffix)]
    return Path(text + ".hdr"), Path(text + ".cfl")


def _cfl_dims(header: Path) -> tuple[int, ...]:
    try:
        lines = _existing_file(header).read_text(encoding="ascii").splitlines()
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
    header, data = _cfl_paths(base)
    dims = _cfl_dims(header)
    count = math.prod(dims)
    size = _existing_file(data).stat().st_size
    if size != 8 * count:
        raise InputError(f"{data}: holds {size} bytes, but {header.name} announces dimensions "
                         f"{' '.join(map(str, dims))} = {8 * count} bytes; is it truncated?")
    values = np.fromfile(data, dtype="<c8", count=count).astype(np.complex64, copy=False)
    return values.reshape(dims, order="F")


def write_cfl(base: str | os.PathLike, array: np.ndarray) -> None:
    """Write `array` as BART ``base.hdr`` + ``base.cfl`` (complex64, Fortran order), atomically."""
    values = np.asarray(array)
    if values.ndim == 0 or values.size == 0:
        raise ValueError(f"write_cfl needs a non-empty array, got shape {values.shape}")
    header, data = _cfl_paths(base)
    with _atomic(data) as temporary:
        values.astype("<c8").ravel(order="F").tofile(temporary)
    with _atomic(header) as temporary:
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


_BART_PROTOCOL_KEYS = {"tr_s", "te_s", "flip_angle_deg", "rf_duration_s", "bwtp", "image_size", "fov_m"}
_BART_OPTIONAL_KEYS = {"rf_window", "inversion", "sequence_type", "flip_angles_deg"}


def _bart_protocol(protocol: str | os.PathLike | Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """(protocol table, its name for messages) from a TOML file or a dict."""
    if isinstance(protocol, Mapping):
        return dict(protocol), "protocol"
    path = _existing_file(protocol)
    try:
        with path.open("rb") as stream:
            return tomllib.load(stream), str(path)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: is not valid TOML ({_first_line(error)})") from None


def _bart_protocol_fields(table: Mapping[str, Any], where: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(Protocol keyword values, geometry) from a BART protocol table; unknown keys are errors."""
    angles = table.get("flip_angles_deg")
    if angles is not None and (not isinstance(angles, (list, tuple)) or not angles):
        raise InputError(f"{where}: flip_angles_deg must be a list of numbers [deg], one per TR")
    # flip_angle_deg may be left out when flip_angles_deg gives the train: it is the first angle
    missing = sorted(_BART_PROTOCOL_KEYS - set(table) - ({"flip_angle_deg"} if angles else set()))
    unknown = sorted(set(table) - _BART_PROTOCOL_KEYS - _BART_OPTIONAL_KEYS)
    if missing:
        raise InputError(f"{where}: is missing {', '.join(missing)}")
    if unknown:
        raise InputError(f"{where}: has unknown keys {', '.join(unknown)}")
    size, fov = np.atleast_1d(table["image_size"]).tolist(), np.atleast_1d(table["fov_m"]).tolist()
    fields = {"tr": table["tr_s"], "te": table["te_s"],
              "flip_angle_deg": table.get("flip_angle_deg", angles[0] if angles else None),
              "flip_angles_deg": None if angles is None else tuple(angles),
              "rf_duration": table["rf_duration_s"], "bwtp": table["bwtp"],
              "rf_window": table.get("rf_window", HAMMING_WINDOW), "trajectory_kind": "radial",
              "inversion": table.get("inversion", "ideal"),
              "sequence_type": table.get("sequence_type", "IR-bSSFP")}
    geometry = {"image_shape": tuple(size * 2 if len(size) == 1 else size),
                "fov": tuple(fov * 2 if len(fov) == 1 else fov)}
    return fields, geometry


def _bart_kept(array: np.ndarray, kept: tuple[int, ...]) -> np.ndarray:
    """`array` at index 0 of every dimension not in `kept` (kept dimensions in ascending order)."""
    return array[tuple(slice(None) if dim in kept else 0 for dim in range(array.ndim))]


def _bart_acquisitions(kspace: np.ndarray, trajectory: np.ndarray, source: str) -> dict[str, Any]:
    """Acquisition arrays from BART radial k-space (1, samples, spokes, coils, …, time@10) and
    trajectory (3, samples, spokes, …, time@10 or 1)."""
    kspace, trajectory = _bart_padded(kspace, source, "k-space"), _bart_padded(trajectory, source, "trajectory")
    _bart_check_dims(kspace, (_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME), source, "k-space")
    _bart_check_dims(trajectory, (0, _BART_READ, _BART_SPOKE, _BART_TIME), source, "trajectory")
    n_samples, n_spokes, n_time = (kspace.shape[d] for d in (_BART_READ, _BART_SPOKE, _BART_TIME))
    if trajectory.shape[0] != 3 or trajectory.shape[1:3] != (n_samples, n_spokes) \
            or trajectory.shape[_BART_TIME] not in (1, n_time):
        raise InputError(f"{source}: trajectory dimensions {trajectory.shape[:3]} (time "
                         f"{trajectory.shape[_BART_TIME]}) do not match k-space (3, {n_samples}, "
                         f"{n_spokes}) (time {n_time})")
    scale = max(1.0, float(np.abs(trajectory.real).max()))
    if np.abs(trajectory.imag).max() > 1e-6 * scale or np.abs(trajectory[2].real).max() > 1e-6 * scale:
        raise InputError(f"{source}: the trajectory must be real with a zero third (kz) row")
    # (samples, spokes, coils, time) → (time, spokes, coils, samples): acquisition = (TR, spoke).
    samples = _bart_kept(kspace, (_BART_READ, _BART_SPOKE, _BART_COIL, _BART_TIME)).transpose(3, 1, 2, 0)
    points = np.broadcast_to(_bart_kept(trajectory, (0, _BART_READ, _BART_SPOKE, _BART_TIME))[:2].real,
                             (2, n_samples, n_spokes, n_time)).transpose(3, 2, 1, 0)
    n_acquisitions = n_time * n_spokes
    return {"kspace": samples.reshape(n_acquisitions, kspace.shape[_BART_COIL], n_samples),
            "trajectory": points.reshape(n_acquisitions, n_samples, 2),
            "repetition": np.repeat(np.arange(n_time), n_spokes),
            "inversion": np.tile(np.arange(n_spokes), n_time),
            "spoke": np.tile(np.arange(n_spokes), n_time)}


def read_bart_raw(kspace_base: str | os.PathLike, traj_base: str | os.PathLike,
                  protocol: str | os.PathLike | Mapping[str, Any]) -> RawData:
    """Read BART radial k-space and trajectory (.cfl/.hdr) with a protocol TOML file or dict.

    Layout and mapping: docs/formats.md, "BART". Spoke j of time frame t is read as acquired
    in TR t of inversion experiment j (one spoke per TR and inversion).
    """
    table, where = _bart_protocol(protocol)
    return _bart_raw(kspace_base, traj_base, table, where)


def _bart_raw(kspace_base: str | os.PathLike, traj_base: str | os.PathLike,
              table: Mapping[str, Any], where: str) -> RawData:
    protocol_fields, geometry = _bart_protocol_fields(table, where)
    source = os.fspath(kspace_base)
    arrays = _bart_acquisitions(read_cfl(kspace_base), read_cfl(traj_base), source)
    return _assemble_raw(source, protocol_fields, **arrays, **geometry)


def _read_bart_description(path: Path, kspace: str | None = None) -> RawData:
    """BART raw data described by a TOML file with keys kspace, trajectory (BART file bases
    relative to the TOML file) and the protocol keys; kspace defaults to the TOML file's own
    base name when ``<base>.hdr`` lies beside it."""
    table, where = _bart_protocol(path)
    if kspace is None and path.with_suffix(".hdr").exists():
        kspace = path.stem
    bases = {}
    for key, default in (("kspace", kspace), ("trajectory", None)):
        value = table.pop(key, default)
        if not isinstance(value, str):
            raise InputError(f"{where}: needs an entry {key} = \"<BART file base>\"")
        bases[key] = path.parent / value
    return _bart_raw(bases["kspace"], bases["trajectory"], table, where)


# --- detection ----------------------------------------------------------------------------


def read_raw(path: str | os.PathLike) -> RawData:
    """Read raw data of any supported kind, chosen by content: ISMRMRD HDF5, blochmap native
    HDF5, a BART .cfl/.hdr pair with a protocol ``<base>.toml`` beside it, or such a TOML file
    (docs/formats.md). Anything else raises InputError."""
    path = Path(path)
    if path.suffix == ".toml":
        return _read_bart_description(path)
    header, _ = _cfl_paths(path)
    if path.suffix in (".cfl", ".hdr") or (not path.exists() and header.exists()):
        description = header.with_suffix(".toml")
        if not description.exists():
            raise InputError(f"{path}: BART data needs a protocol file {description} with "
                             "trajectory = \"<base>\" and tr_s, te_s, flip_angle_deg, rf_duration_s, "
                             "bwtp, image_size, fov_m")
        return _read_bart_description(description, kspace=header.with_suffix("").name)
    _existing_file(path)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: is neither HDF5 (ISMRMRD or blochmap-raw) nor BART .cfl/.hdr data")
    with _open_hdf5(path) as file:
        is_ismrmrd = "dataset" in file
        found = _format_of(file)
    if is_ismrmrd:
        return read_ismrmrd(path)
    if found == NATIVE_FORMAT:
        return read_native(path)
    raise InputError(f"{path}: is an HDF5 file but neither ISMRMRD (no /dataset group) nor "
                     f"{NATIVE_FORMAT} ({_format_note(found)})")


# --- maps ---------------------------------------------------------------------------------


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot store {type(value).__name__} {value!r} in the JSON config attribute")


def _config_json(config: Any) -> str:
    """The configuration as a JSON string (from a dict, a dataclass or a JSON string)."""
    if isinstance(config, str):
        json.loads(config)
        return config
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, Mapping):
        raise ValueError(f"config must be a mapping, a dataclass or a JSON string, got {type(config).__name__}")
    return json.dumps(config, sort_keys=True, default=_json_default)


def _attribute_value(name: str, value: Any) -> Any:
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


def _header(kind: str, version: int, attrs: Mapping[str, Any], skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Root attributes of an output file: format, versions, then `attrs` (None values omitted)."""
    header = {"format": kind, "version": version, "blochmap_version": package_version()}
    header.update({name: _attribute_value(name, value) for name, value in attrs.items()
                   if value is not None and name not in skip})
    return header


def package_version() -> str:
    """The installed blochmap version ("unknown" when running from an uninstalled tree)."""
    try:
        return metadata.version("blochmap")
    except metadata.PackageNotFoundError:
        return "unknown"


def _map_arrays(maps: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The maps with the contract's types, after checking names and shapes."""
    missing = [name for name in ("T1", "T2", "M0", "coils") if name not in maps]
    if missing:
        raise ValueError(f"maps lack {', '.join(missing)}")
    shape = np.shape(maps["T1"])
    if len(shape) != 2:
        raise ValueError(f"T1 must be an (ny, nx) image, got shape {shape}")
    dtypes = {"T1": np.float32, "T2": np.float32, "M0": np.complex64, "coils": np.complex64, "B1": np.float32}
    arrays = {}
    for name, values in maps.items():
        if not name or "/" in name or name == "attrs":
            raise ValueError(f"{name!r} cannot name a dataset of a maps file")
        array = np.asarray(values, dtype=dtypes.get(name))
        if name in dtypes and (array.ndim != (3 if name == "coils" else 2) or array.shape[-2:] != shape):
            raise ValueError(f"map {name} has shape {array.shape}, the T1 map {shape}")
        arrays[name] = array
    return arrays


def _check_steps(attrs: Mapping[str, Any]) -> None:
    missing = [name for name in ("config", "residual", "time_per_step") if name not in attrs]
    if missing:
        raise ValueError(f"maps attributes lack {', '.join(missing)}")
    if np.ndim(attrs["residual"]) != 1 or np.shape(attrs["residual"]) != np.shape(attrs["time_per_step"]):
        raise ValueError("residual and time_per_step must be 1D arrays with one entry per Gauss-Newton step")


def write_maps(path: str | os.PathLike, maps: Mapping[str, Any], attrs: Mapping[str, Any]) -> None:
    """Write a maps file (layout: docs/formats.md, "Maps"), atomically.

    maps: ``T1``, ``T2`` [s] (ny, nx), ``M0`` (ny, nx) complex, ``coils`` (n_coils, ny, nx)
    complex, optionally ``B1`` [1] (ny, nx) and further datasets, whose units come from
    ``attrs["units"]``. attrs: ``config`` (dict, dataclass or JSON string), ``residual`` [1] and
    ``time_per_step`` [s] (one per Gauss-Newton step), ``units`` (dict, for extra datasets) and
    any other scalar, string or array attribute (None values are omitted).
    """
    arrays = _map_arrays(maps)
    _check_steps(attrs)
    units = {**MAP_UNITS, **dict(attrs.get("units", {}))}
    without_unit = [name for name in arrays if name not in units]
    if without_unit:
        raise ValueError(f"datasets {', '.join(without_unit)} need a unit in attrs['units']")
    header = _header(MAPS_FORMAT, MAPS_VERSION, attrs, skip=("config", "units"))
    header["config"] = _config_json(attrs["config"])
    header["residual"] = np.asarray(attrs["residual"], np.float64)
    header["time_per_step"] = np.asarray(attrs["time_per_step"], np.float64)
    with _atomic(path) as temporary, h5py.File(temporary, "w") as file:
        _write_attributes(file, header)
        for name, array in arrays.items():
            file.create_dataset(name, data=array).attrs["units"] = units[name]


def _units(group: h5py.Group) -> dict[str, str]:
    """The ``units`` attribute of every dataset directly in `group` ("" if none)."""
    units = {}
    for name, node in group.items():
        if isinstance(node, h5py.Dataset):
            unit = node.attrs.get("units", "")
            units[name] = unit.decode() if isinstance(unit, bytes) else str(unit)
    return units


def _read_group(group: h5py.Group) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(datasets, units) of the datasets directly in `group`."""
    units = _units(group)
    return {name: group[name][()] for name in units}, units


def _root_attributes(file: h5py.File) -> dict[str, Any]:
    return {name: _attribute(file, name) for name in file.attrs}


def _maps_attributes(path: str | os.PathLike, file: h5py.File, units: dict[str, str]) -> dict[str, Any]:
    """The checked root attributes of an open maps file whose datasets have `units`:
    the required datasets are present, ``config`` is parsed back from JSON, ``units`` added."""
    attrs = _root_attributes(file)
    missing = [name for name in ("T1", "T2", "M0", "coils") if name not in units]
    if missing:
        raise InputError(f"{path}: the maps file lacks {', '.join('/' + name for name in missing)}")
    try:
        attrs["config"] = json.loads(attrs.get("config", "{}"))
    except (TypeError, json.JSONDecodeError):
        raise InputError(f"{path}: the config attribute is not JSON") from None
    attrs["units"] = units
    return attrs


def read_maps(path: str | os.PathLike) -> dict[str, Any]:
    """Read a maps file: ``{"T1": …, "T2": …, "M0": …, "coils": …, [others], "attrs": {…}}``
    with ``attrs["config"]`` parsed back from JSON and ``attrs["units"]`` the datasets' units."""
    with _open_hdf5(path) as file:
        _check_format(file, MAPS_FORMAT, MAPS_VERSION)
        arrays, units = _read_group(file)
        attrs = _maps_attributes(path, file, units)
    return {**arrays, "attrs": attrs}


def read_maps_attributes(path: str | os.PathLike) -> dict[str, Any]:
    """``read_maps(path)["attrs"]`` with the same checks, without reading the datasets' values."""
    with _open_hdf5(path) as file:
        _check_format(file, MAPS_FORMAT, MAPS_VERSION)
        return _maps_attributes(path, file, _units(file))


# --- simulations --------------------------------------------------------------------------


def write_simulation(path: str | os.PathLike, signal: Any, sensitivities: Mapping[str, Any],
                     attrs: Mapping[str, Any]) -> None:
    """Write a simulation file (layout: docs/formats.md, "Simulation"), atomically.

    signal: complex (n_t1, n_t2, n_repetitions) [1, M0 = 1]; sensitivities: exactly ``R1``,
    ``R2`` [s], ``M0``, ``B1`` [1] (dS/dp, same shape); attrs in SI units, named with their
    unit (``tr_s``, ``t1_s``, …; ``flip_angle_deg`` is the one degree value); None values are
    omitted.
    """
    signal = np.asarray(signal)
    if not np.iscomplexobj(signal) or signal.ndim != 3:
        raise ValueError(f"signal must be complex (n_t1, n_t2, n_repetitions), got {signal.dtype} {signal.shape}")
    if set(sensitivities) != set(SENSITIVITY_UNITS):
        raise ValueError(f"sensitivities must be exactly {sorted(SENSITIVITY_UNITS)}, got {sorted(sensitivities)}")
    arrays = {name: np.asarray(values) for name, values in sensitivities.items()}
    wrong = [name for name, array in arrays.items() if array.shape != signal.shape]
    if wrong:
        raise ValueError(f"sensitivities {', '.join(wrong)} do not have the signal's shape {signal.shape}")
    non_si = [name for name in attrs if name.endswith(("_ms", "_mm", "_us"))]
    if non_si:
        raise ValueError(f"simulation attributes are SI (e.g. tr_s), not {', '.join(non_si)}")
    header = _header(SIMULATION_FORMAT, SIMULATION_VERSION, attrs)
    with _atomic(path) as temporary, h5py.File(temporary, "w") as file:
        _write_attributes(file, header)
        file.create_dataset("signal", data=signal).attrs["units"] = SIGNAL_UNITS
        group = file.create_group("sensitivity")
        for name, array in arrays.items():
            group.create_dataset(name, data=array).attrs["units"] = SENSITIVITY_UNITS[name]


def read_simulation(path: str | os.PathLike) -> dict[str, Any]:
    """Read a simulation file: ``{"signal": …, "sensitivity": {"R1": …, …}, "attrs": {…}}``."""
    with _open_hdf5(path) as file:
        _check_format(file, SIMULATION_FORMAT, SIMULATION_VERSION)
        signal = _dataset(file, "signal", "c", "complex")
        group = file.get("sensitivity")
        sensitivity = _read_group(group)[0] if isinstance(group, h5py.Group) else {}
        attrs = _root_attributes(file)
    missing = sorted(set(SENSITIVITY_UNITS) - set(sensitivity))
    if missing:
        raise InputError(f"{path}: the simulation file lacks {', '.join('/sensitivity/' + m for m in missing)}")
    return {"signal": signal, "sensitivity": sensitivity, "attrs": attrs}


# --- B1 maps and truths -------------------------------------------------------------------


def _bart_image(array: np.ndarray, source: str) -> np.ndarray:
    """A BART image (x, y, 1, …) as our (ny, nx) array indexed [iy, ix]."""
    if array.ndim < 2 or any(size != 1 for size in array.shape[2:]):
        raise InputError(f"{source}: a BART image must have dimensions (x, y, 1, ...), got {array.shape}")
    return array.reshape(array.shape[:2], order="F").T


def read_numpy(path: str | os.PathLike, expected: str = "a .npy or .npz numpy file"):
    """np.load of a user's .npy/.npz file (no pickles); failures as one-line InputErrors."""
    if not Path(path).is_file():
        raise InputError(f"{path}: no such file")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise InputError(f"{path}: is not {expected} ({_first_line(error)})") from None


def read_b1_map(path: str | os.PathLike, image_shape: tuple[int, int]) -> np.ndarray:
    """Relative B1 map [1] (1 = nominal flip angle), float64 (ny, nx) indexed [iy, ix].

    From an HDF5 file with dataset ``/B1`` (a maps file qualifies) or a BART .cfl/.hdr image
    (dims x, y). Raises InputError if the shape differs from `image_shape` or values are not
    finite, real and non-negative.
    """
    source = str(path)
    header, _ = _cfl_paths(path)
    if Path(path).suffix in (".cfl", ".hdr") or (not Path(path).exists() and header.exists()):
        values = _bart_image(read_cfl(path), source)
    else:
        with _open_hdf5(path) as file:
            values = _dataset(file, "B1", "fc", "float32")
    expected = tuple(int(n) for n in image_shape)
    if values.shape != expected:
        raise InputError(f"{source}: the B1 map has shape {values.shape}, but the image is {expected}")
    if np.iscomplexobj(values):
        if np.abs(values.imag).max() > 1e-6 * max(1.0, float(np.abs(values.real).max())):
            raise InputError(f"{source}: the B1 map must be real (a relative flip-angle scale)")
        values = values.real
    with _naming(source):
        values = _finite_array(values, np.float64, "B1 map")
    if values.min() < 0:
        raise InputError(f"{source}: the B1 map has negative values (min {values.min():g})")
    return values


@dataclass(frozen=True, kw_only=True)
class Truth:
    """Ground truth of a phantom (layout of /work/shared/data/*.truth.h5)."""

    t1: np.ndarray
    """T1 [s], float (ny, nx); 0 outside the object."""
    t2: np.ndarray
    """T2 [s], float (ny, nx); 0 outside the object."""
    m0: np.ndarray
    """Equilibrium magnetisation [a.u.], (ny, nx)."""
    label: np.ndarray
    """Tube index per pixel, int (ny, nx); 0 is background."""
    interior: np.ndarray
    """Tube index of pixels at least 1.5 px inside their tube, else 0; int (ny, nx)."""
    coils: np.ndarray
    """Coil sensitivities [a.u.], complex (n_coils, ny, nx)."""
    signals: np.ndarray | None = None
    """Per tube, Mx + iMy at each TR (M0 = 1), complex (n_tubes, n_repetitions), if stored."""


def read_truth(path: str | os.PathLike) -> Truth:
    """Read a truth file (``T1``, ``T2`` [s], ``M0``, ``label``, ``interior``, ``coils``,
    optional ``signals``) into a :class:`Truth`."""
    with _open_hdf5(path) as file:
        images = {name: _dataset(file, name, "biufc", "numbers") for name in ("T1", "T2", "M0", "label", "interior")}
        coils = _dataset(file, "coils", "c", "complex")
        signals = _dataset(file, "signals", "c", "complex") if "signals" in file else None
    shape = images["T1"].shape
    wrong = [name for name, image in images.items() if image.shape != shape] + \
        (["coils"] if coils.ndim != 3 or coils.shape[1:] != shape else [])
    if len(shape) != 2 or wrong:
        raise InputError(f"{path}: truth images {', '.join(wrong) or 'T1'} do not share the (ny, nx) shape {shape}")
    return Truth(t1=_readonly(images["T1"]), t2=_readonly(images["T2"]), m0=_readonly(images["M0"]),
                 label=_readonly(images["label"]), interior=_readonly(images["interior"]),
                 coils=_readonly(coils), signals=None if signals is None else _readonly(signals))
