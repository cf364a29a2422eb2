"""ISMRMRD HDF5 raw data (docs/formats.md, "ISMRMRD"), as scanners' converters write it.

The XML header is parsed and written with the official ``ismrmrd`` package (schema-typed
classes), and the acquisition flags are its constants. The acquisition table
``/dataset/data`` is read in one vectorised h5py read (the official per-acquisition reader is
two orders of magnitude slower on a single-shot scan of 10⁵ readouts).

What is read, per acquisition (docs/formats.md lists the fields with their source):

* noise scans (ACQ_IS_NOISE_MEASUREMENT) → the coil noise covariance Ψ;
* other non-imaging scans (calibration, navigator, phase correction, dummy, feedback …) are
  skipped;
* imaging readouts: ``discard_pre``/``discard_post`` samples are trimmed (data and
  trajectory), ACQ_IS_REVERSE readouts are reversed (their stored trajectory too, unless the
  flagged readouts' image says it was stored in forward order: :func:`_reversed_pairing`),
  ``center_sample`` is checked against the trajectory, ``idx.slice`` gives the slice (each
  its own 2D problem), ``idx.average`` is averaged; ``contrast``, ``phase``,
  ``kspace_encode_step_2`` and ``segment`` must not vary;
  TR counters in two other conventions are read with a note (:func:`_read_tr_counters`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import typing
import warnings
import xml.etree.ElementTree as ElementTree
from typing import Any

import h5py
import ismrmrd
import ismrmrd.xsd as schema
import numpy as np
from xsdata.exceptions import ConverterWarning

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.raw import (MAX_FOV_M, MAX_SAMPLE, PROTOCOL_KEYS, ProtocolTable, RawData, SliceGeometry, assemble_raw,
                            metres_from_mm, mm_from_metres, ms_from_seconds, naming, override_notes,
                            SeveralValues, protocol_fields, readout_oversampling, seconds_from_ms)

ISMRMRD_NAMESPACE = "http://www.ismrm.org/ISMRMRD"

NON_IMAGING_FLAGS = (
    ismrmrd.ACQ_IS_NOISE_MEASUREMENT, ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,
    ismrmrd.ACQ_IS_NAVIGATION_DATA, ismrmrd.ACQ_IS_PHASECORR_DATA, ismrmrd.ACQ_IS_HPFEEDBACK_DATA,
    ismrmrd.ACQ_IS_DUMMYSCAN_DATA, ismrmrd.ACQ_IS_RTFEEDBACK_DATA,
    ismrmrd.ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA, ismrmrd.ACQ_IS_PHASE_STABILIZATION_REFERENCE,
    ismrmrd.ACQ_IS_PHASE_STABILIZATION,
)
"""Flags of acquisitions that are not image data (ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING is)."""

REFUSED_COUNTERS = ("contrast", "phase", "kspace_encode_step_2", "segment")
"""idx counters that must not vary: blochmap has no meaning for them in a 2D IR-bSSFP scan."""

_STRING_KEYS = ("inversion", "sequence_type", "receiver_phase", "seq_file")
_TRAJECTORY_KINDS = {"radial": "radial", "goldenangle": "radial", "cartesian": "cartesian"}

# Placeholders the ISMRMRD schema requires but the on-resonance 2D model does not use.
_H1_FREQUENCY_HZ = 123_200_000
_SLICE_THICKNESS_MM = 5.0

_IDX = np.dtype([
    ("kspace_encode_step_1", "<u2"), ("kspace_encode_step_2", "<u2"), ("average", "<u2"),
    ("slice", "<u2"), ("contrast", "<u2"), ("phase", "<u2"), ("repetition", "<u2"),
    ("set", "<u2"), ("segment", "<u2"), ("user", "<u2", (8,)),
])
_HEAD = np.dtype([
    ("version", "<u2"), ("flags", "<u8"), ("measurement_uid", "<u4"), ("scan_counter", "<u4"),
    ("acquisition_time_stamp", "<u4"), ("physiology_time_stamp", "<u4", (3,)),
    ("number_of_samples", "<u2"), ("available_channels", "<u2"), ("active_channels", "<u2"),
    ("channel_mask", "<u8", (16,)), ("discard_pre", "<u2"), ("discard_post", "<u2"),
    ("center_sample", "<u2"), ("encoding_space_ref", "<u2"), ("trajectory_dimensions", "<u2"),
    ("sample_time_us", "<f4"), ("position", "<f4", (3,)), ("read_dir", "<f4", (3,)),
    ("phase_dir", "<f4", (3,)), ("slice_dir", "<f4", (3,)), ("patient_table_position", "<f4", (3,)),
    ("idx", _IDX), ("user_int", "<i4", (8,)), ("user_float", "<f4", (8,)),
])
ACQUISITION_DTYPE = np.dtype([
    ("head", _HEAD),
    ("traj", h5py.vlen_dtype(np.dtype("<f4"))),
    ("data", h5py.vlen_dtype(np.dtype("<f4"))),
])
"""The compound type of ``/dataset/data`` as the official ISMRMRD library writes it (v1)."""


def _flag_mask(*bits: int) -> np.uint64:
    """Bit mask of ISMRMRD flags (flag n has the value 1 << (n − 1))."""
    return np.uint64(sum(1 << (bit - 1) for bit in bits))


# --- the XML header -------------------------------------------------------------------------


def _header(text: str, source: str) -> schema.ismrmrdHeader:
    """The schema-typed header; anything else is one InputError line."""
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise InputError(f"{source}: /dataset/xml is not well-formed XML ({error})") from None
    if root.tag not in ("ismrmrdHeader", f"{{{ISMRMRD_NAMESPACE}}}ismrmrdHeader"):
        raise InputError(f"{source}: /dataset/xml is not an ISMRMRD header (root element {root.tag!r})")
    if root.tag == "ismrmrdHeader":  # written without the ISMRMRD namespace
        text = text.replace("<ismrmrdHeader", f'<ismrmrdHeader xmlns="{ISMRMRD_NAMESPACE}"', 1)
    for element in _read_elements(root):  # float() reads "4_5" as 45; xs:double does not
        value = (element.text or "").strip()
        if "_" in value and _is_float(value):
            raise InputError(f"{source}: /dataset/xml element <{_local(element.tag)}> holds "
                             f"{value!r}, not a number (XML numbers have no '_')")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", ConverterWarning)  # a value of the wrong type
            header = schema.CreateFromDocument(text)
    except (ValueError, TypeError, ConverterWarning) as error:
        raise InputError(f"{source}: /dataset/xml does not follow the ISMRMRD schema "
                         f"({_schema_problem(error)})") from None
    _check_read_numbers(header, source)
    return header


def _check_read_numbers(header: schema.ismrmrdHeader, source: str) -> None:
    """InputError naming the first empty number among the elements blochmap reads (the parser
    keeps ``<TE></TE>`` as the text ''); elsewhere, a converter's empty field is no concern."""
    sequence, read = header.sequenceParameters, []
    for name in _READ_SEQUENCE if sequence is not None else ():
        if any(isinstance(value, str) for value in getattr(sequence, name)):  # lists of floats
            raise InputError(f"{source}: /dataset/xml element <sequenceParameters><{name}> is "
                             f"empty; {_EMPTY_ADVICE}")
    for encoding in header.encoding:
        read += [(encoding.reconSpace, "encoding/reconSpace"),
                 (encoding.encodedSpace, "encoding/encodedSpace"),
                 (getattr(encoding.encodingLimits, "kspace_encoding_step_1", None),
                  "encoding/encodingLimits/kspace_encoding_step_1")]
    if header.userParameters is not None:
        for kind in ("userParameterDouble", "userParameterLong"):
            read += [(entry, f"userParameters/{kind}")
                     for entry in getattr(header.userParameters, kind) if _read_name(entry.name)]
    empty = next(filter(None, (_empty_number(node, path) for node, path in read)), None)
    if empty:
        raise InputError(f"{source}: /dataset/xml element {empty} is empty; {_EMPTY_ADVICE}")


_READ_SEQUENCE = ("TR", "TE", "TI", "flipAngle_deg")  #: the sequenceParameters blochmap reads
_EMPTY_ADVICE = "the ISMRMRD schema needs a number there (give its value or leave the element out)"


def _read_name(name) -> bool:
    """Whether blochmap reads the user parameter ``name``."""
    return name in PROTOCOL_KEYS or name == "flip_angles_deg"


def _read_elements(root):
    """The leaf elements of the header that blochmap reads (those :func:`_check_read_numbers`
    checks): TR, TE, TI, the flip angles, reconSpace, encodedSpace, the k-space line limits and
    the values of the user parameters it knows by name."""
    for element in root:
        name = _local(element.tag)
        if name == "sequenceParameters":
            yield from (leaf for leaf in element if _local(leaf.tag) in _READ_SEQUENCE)
        elif name == "encoding":
            for part in element:
                if _local(part.tag) == "encodingLimits":
                    part = next((limit for limit in part
                                 if _local(limit.tag) == "kspace_encoding_step_1"), None)
                elif _local(part.tag) not in ("reconSpace", "encodedSpace"):
                    continue
                if part is not None:
                    yield from (leaf for leaf in part.iter() if len(leaf) == 0)
        elif name == "userParameters":
            for entry in element:
                names = [child.text for child in entry if _local(child.tag) == "name"]
                if names and _read_name((names[0] or "").strip()):
                    yield from (child for child in entry if _local(child.tag) == "value")


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _local(tag: str) -> str:
    """An element's name without its namespace."""
    return tag.rpartition("}")[2]


def _numeric(hint) -> bool:
    """Whether a schema field's type admits only numbers (int, float, or lists or options of them)."""
    if hint in (int, float):
        return True
    arguments = [argument for argument in typing.get_args(hint) if argument is not type(None)]
    return bool(arguments) and all(_numeric(argument) for argument in arguments)


def _empty_number(node, path: str) -> str | None:
    """The path (<a>/<b>) of the first element that the schema types as a number but whose text
    the parser kept as a string (an empty element: ``<TE></TE>``, ``<TR/>``); None if none."""
    if isinstance(node, list):
        return next(filter(None, (_empty_number(item, path) for item in node)), None)
    if not dataclasses.is_dataclass(node):
        return None
    hints = typing.get_type_hints(type(node))
    for field in dataclasses.fields(node):
        value, where = getattr(node, field.name), f"{path}/{field.name}"
        items = value if isinstance(value, list) else [value]
        if _numeric(hints.get(field.name)) and any(isinstance(item, str) for item in items):
            return "<" + where.replace("/", "><") + ">"
        found = _empty_number(value, where)
        if found:
            return found
    return None


def _schema_problem(error: Exception) -> str:
    """The parser's complaint in the schema's words: a missing required element is named as
    such, not as the Python class whose constructor missed it."""
    text = " ".join(str(error).split())
    missing = re.search(r"(\w+)\.__init__\(\) missing \d+ required (?:keyword-only )?"
                        r"arguments?: (.+)$", text)
    if missing:
        element = missing.group(1).removesuffix("Type")
        names = ", ".join(f"<{name}>" for name in re.findall(r"'(\w+)'", missing.group(2)))
        return f"<{element}> lacks the required element {names}"
    return text


def _geometry(header: schema.ismrmrdHeader, source: str) -> dict[str, Any]:
    """Trajectory kind, image shape (ny, nx), FOV [m] and slice thickness [m]."""
    if len(header.encoding) != 1:
        raise InputError(f"{source}: the XML header has {len(header.encoding)} encodings; "
                         "blochmap reads files with exactly one")
    encoding = header.encoding[0]
    kind = getattr(encoding.trajectory, "value", str(encoding.trajectory))
    if kind not in _TRAJECTORY_KINDS:
        raise InputError(f"{source}: encoding/trajectory {kind!r} is not supported (radial or cartesian)")
    matrix, fov = encoding.reconSpace.matrixSize, encoding.reconSpace.fieldOfView_mm
    if matrix.z not in (None, 1):
        raise InputError(f"{source}: encoding/reconSpace/matrixSize/z is {matrix.z}; "
                         "blochmap reconstructs 2D slices")
    encoded_fov = encoding.encodedSpace.fieldOfView_mm
    width, height = float(fov.x or 0), float(fov.y or 0)
    if max(width, height) > 1e3 * MAX_FOV_M:  # not the generic 'is it in mm?' of metres
        raise InputError(f"{source}: encoding/reconSpace/fieldOfView_mm is ({width:g}, "
                         f"{height:g}) mm (x, y), more than {MAX_FOV_M:g} m across: not the field "
                         f"of view of an image slice (ISMRMRD gives it in millimetres)")
    if _TRAJECTORY_KINDS[kind] == "cartesian":
        _check_cartesian_encoding(encoding, matrix, source)
    return {"trajectory_kind": _TRAJECTORY_KINDS[kind], "image_shape": (matrix.y, matrix.x),
            "fov": (metres_from_mm(fov.y), metres_from_mm(fov.x)),
            "thickness": metres_from_mm(encoded_fov.z or fov.z or _SLICE_THICKNESS_MM),
            "encoded": (getattr(encoding.encodedSpace.matrixSize, "x", None),
                        encoded_fov.x, encoded_fov.y, width, height)}


SPACING_TOLERANCE = 0.01
"""Relative difference of the encoded and the reconstructed k-space spacing above which
Cartesian data are refused or noted (:func:`_check_cartesian_spacing`)."""


def _check_cartesian_spacing(encoded: tuple, n_samples: int, nx: int, source: str) -> tuple:
    """InputError when the header's encodedSpace puts the samples of Cartesian readouts at
    another k-space spacing than blochmap's grid, 1 / (the reconSpace FOV) (after cropping a
    readout of m·nx samples, m even, to nx): when the encoded matrix has the readout's sample
    count, the samples are 1 / (encoded FOV x) apart.  An interpolated reconSpace (24 pixels
    over 200 mm from 24 samples over an encoded 400 mm) had given T1 -100 %, T2 +3951 %,
    reported converged.  An encoded matrix that is not the sample count (a header that still
    describes a readout the converter has decimated) says nothing about these samples and is
    passed over.  Returns the note for an encoded FOV along y that is not reconSpace's: the
    lines are read 1 / (reconSpace FOV y) apart, as the header's other numbers may be a
    writer's loose ends (an encoded FOV of 400 × 400 mm for a square image read 2×
    oversampled)."""
    matrix_x, encoded_x, encoded_y, width, height = encoded
    crop = readout_oversampling(n_samples, nx) or 1
    if matrix_x == n_samples and encoded_x and width and \
            abs(encoded_x / (width * crop) - 1) > SPACING_TOLERANCE:
        raise InputError(f"{source}: encodedSpace gives the readouts' {n_samples} samples a "
                         f"field of view of {encoded_x:g} mm along x, but reconSpace's "
                         f"{nx} pixels over {width:g} mm need {width * crop:g} mm"
                         f"{f' ({crop}× oversampled)' if crop > 1 else ''}: the samples do not "
                         f"lie on the image's k-space grid (an interpolated or decimated "
                         f"Cartesian reconSpace is not supported; make reconSpace the encoded "
                         f"resolution)")
    if encoded_y and height and abs(encoded_y / height - 1) > SPACING_TOLERANCE:
        return (f"encodedSpace's field of view along y is {encoded_y:g} mm, reconSpace's "
                f"{height:g} mm: the phase-encode lines are read 1/{height:g} mm⁻¹ apart "
                f"(reconSpace); if they were acquired 1/{encoded_y:g} mm⁻¹ apart, the maps are "
                f"stretched along y",)
    return ()


def _check_cartesian_encoding(encoding, matrix, source: str) -> None:
    """Cartesian lines are read one per reconSpace row, line ⌊ny/2⌋ at k_y = 0: refuse, naming
    the header's values, phase oversampling (more encoded lines than image rows) and an
    encodingLimits centre elsewhere (partial Fourier; 0 is taken as unset), which would put
    lines at the wrong k_y."""
    encoded = encoding.encodedSpace.matrixSize
    if encoded is not None and encoded.y is not None and encoded.y > matrix.y:
        raise InputError(f"{source}: encodedSpace has {encoded.y} phase-encode lines for "
                         f"reconSpace's {matrix.y} rows (phase oversampling), which blochmap does "
                         f"not reconstruct: it needs one Cartesian line per image row (to "
                         f"reconstruct the whole encoded FOV, set reconSpace's matrix and FOV "
                         f"to encodedSpace's)")
    limits = getattr(encoding.encodingLimits, "kspace_encoding_step_1", None)
    centre = getattr(limits, "center", None)
    # a centre of 0 (all of k-space on one side) is a field left unset, as radial writers do
    if centre not in (None, 0) and centre != matrix.y // 2 and (limits.maximum or 0) > 0:
        raise InputError(f"{source}: encodingLimits kspace_encoding_step_1 centre is {centre}, "
                         f"but blochmap places line {matrix.y // 2} of {matrix.y} at k_y = 0 "
                         f"(line numbers shifted from the full matrix's are not supported; "
                         f"partial Fourier numbered as the full matrix, centre {matrix.y // 2}, is)")


def _one(values: list, name: str) -> float | SeveralValues | None:
    """The value [ms] of a repeatable sequence parameter that blochmap needs once (None if
    absent; values equal to 1e-6 are one); several different ones are kept as SeveralValues,
    refused unless the user's protocol table gives the value (io.raw.protocol_fields)."""
    if not values:
        return None
    first = float(values[0])
    if all(math.isclose(float(value), first, rel_tol=1e-6, abs_tol=1e-9) for value in values):
        return first
    return SeveralValues(name, tuple(float(value) for value in values), "ms")


def _seconds(value: float | SeveralValues | None) -> float | SeveralValues | None:
    return value if value is None or isinstance(value, SeveralValues) else seconds_from_ms(value)


def _found_protocol(header: schema.ismrmrdHeader, source: str) -> tuple[dict[str, Any], tuple]:
    """(protocol-table values (TOML keys and units) that the header holds, notes on user
    parameters that replace a different sequenceParameters value).

    sequenceParameters gives TR, TE [ms], the flip angle (repeated once per TR for a variable
    train), TI [ms] and sequence_type; userParameterDouble/String entries named like a protocol key
    (rf_duration_s, bwtp, rf_window, inversion, receiver_phase, …) add to or override them.
    """
    found: dict[str, Any] = {}
    sequence = header.sequenceParameters
    if sequence is not None:
        found["tr_s"], found["te_s"] = _seconds(_one(sequence.TR, "TR")), _seconds(_one(sequence.TE, "TE"))
        angles = [float(angle) for angle in sequence.flipAngle_deg]
        if angles:
            found["flip_angle_deg"] = angles[0]
            found["flip_angles_deg"] = tuple(angles) if len(angles) > 1 else None
        if sequence.sequence_type:
            found["sequence_type"] = sequence.sequence_type
        found["ti_s"] = _seconds(_one(sequence.TI, "TI"))
    user = header.userParameters
    overridden = []
    if user is not None:
        angles, named = [], set()
        for entry in user.userParameterDouble + user.userParameterLong:
            if entry.name == "flip_angles_deg":  # one entry per TR, in order
                angles.append(float(entry.value))
                continue
            if entry.name in _STRING_KEYS:
                raise InputError(f"{source}: the user parameter {entry.name!r} is a number "
                                 "here; it must be a userParameterString")
            if entry.name in PROTOCOL_KEYS:
                _once(entry.name, named, source)
                before = found.get(entry.name)
                several = isinstance(before, SeveralValues)
                if several or before is not None and not math.isclose(
                        before, float(entry.value), rel_tol=1e-6, abs_tol=1e-12):
                    replaced = repr(before) if several else f"{before:g}"
                    overridden.append(f"the header's user parameter {entry.name} "
                                      f"{float(entry.value):g} replaces its sequenceParameters' "
                                      f"{replaced}")
                found[entry.name] = float(entry.value)
        if angles:
            found["flip_angles_deg"] = tuple(angles)
        for entry in user.userParameterString:
            if entry.name in _STRING_KEYS:
                _once(entry.name, named, source)
                found[entry.name] = entry.value
    return {key: value for key, value in found.items() if value is not None}, tuple(overridden)


def _once(name: str, named: set, source: str) -> None:
    """InputError when the user parameter ``name`` came before (two values, which one?)."""
    if name in named:
        raise InputError(f"{source}: the user parameter {name!r} is given twice in the header; "
                         "give it once")
    named.add(name)


def _xml_text(file: h5py.File) -> str:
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


# --- the acquisition table -----------------------------------------------------------------


def _table(file: h5py.File) -> np.ndarray:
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
    missing = [name for name in _HEAD.names if name not in (head.names or ())]
    if "idx" in (head.names or ()):
        missing += [f"idx.{name}" for name in _IDX.names if name not in (head.fields["idx"][0].names or ())]
    if missing:
        raise InputError(f"{file.filename}: /dataset/data head lacks {', '.join(missing)}")
    if node.ndim != 1 or node.shape[0] == 0:
        raise InputError(f"{file.filename}: /dataset/data holds no acquisitions")
    files.check_sequence_lengths(node, ("traj", "data"))
    return node[()]


def _constant(values: np.ndarray, name: str, source: str) -> int:
    distinct = np.unique(values)
    if distinct.size != 1:
        raise InputError(f"{source}: head.{name} varies between imaging acquisitions "
                         f"({distinct[:4].tolist()} ...); blochmap needs it constant")
    return int(distinct[0])


def _stacked(column: np.ndarray, length: int, name: str, source: str,
             rows: np.ndarray) -> np.ndarray:
    """Stack a column of variable-length float arrays into (n, length) float32, all finite;
    ``rows`` are the entries' rows of /dataset/data (for the messages)."""
    lengths = np.fromiter((entry.size for entry in column), dtype=np.int64, count=column.size)
    wrong = np.flatnonzero(lengths != length)
    if wrong.size:
        raise InputError(f"{source}: acquisition {rows[wrong[0]]} (row of /dataset/data) has "
                         f"{lengths[wrong[0]]} {name} values, expected {length}")
    if length == 0:
        return np.zeros((column.size, 0), np.float32)
    values = np.concatenate(list(column)).astype(np.float32, copy=False).reshape(column.size, length)
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if bad.size:
        raise InputError(f"{source}: acquisition {rows[bad[0]]} (row of /dataset/data) has NaN or "
                         f"infinite {name} values ({bad.size} of the imaging acquisitions in all)")
    return values


def noise_covariance(noise: np.ndarray, n_coils: int, source: str,
                     rows: np.ndarray | None = None) -> np.ndarray | None:
    """Ψ = X Xᴴ / n over all samples X (n_coils, n) of the noise-scan rows, or None if none;
    ``rows`` (their rows of /dataset/data) name a noise scan that is refused."""
    if noise.size == 0:
        return None

    def where(index: int) -> str:
        return (f"acquisition {rows[index]} (row of /dataset/data), a noise scan,"
                if rows is not None else f"noise scan {index}")
    channels = noise["head"]["active_channels"]
    other = np.flatnonzero(channels != n_coils)
    if other.size:
        raise InputError(f"{source}: {where(other[0])} has {int(channels[other[0]])} coils, the "
                         f"imaging data {n_coils}")
    lengths = np.fromiter((row.size for row in noise["data"]), np.int64, count=noise.size)
    expected = 2 * n_coils * noise["head"]["number_of_samples"].astype(np.int64)
    wrong = np.flatnonzero(lengths != expected)
    if wrong.size:
        raise InputError(f"{source}: {where(wrong[0])} has {lengths[wrong[0]]} data values, "
                         f"expected {expected[wrong[0]]} ({n_coils} coils x number_of_samples, "
                         "real and imaginary)")
    broken = [i for i, row in enumerate(noise["data"]) if not np.isfinite(row).all()]
    if broken:
        raise InputError(f"{source}: {where(broken[0])} has NaN or infinite values "
                         f"({len(broken)} of the {noise.size} noise scans in all)")
    samples = np.concatenate([np.asarray(row, np.float32).view(np.complex64).reshape(n_coils, -1)
                              for row in noise["data"]], axis=1).astype(np.complex128)
    if samples.shape[1] < n_coils:
        raise InputError(f"{source}: the noise scans hold {samples.shape[1]} samples per coil, "
                         f"too few for a {n_coils}-coil noise covariance")
    return samples @ samples.conj().T / samples.shape[1]


def _without_dead_coils(arrays: dict) -> dict:
    """The k-space, noise covariance and notes without the coils that record only zeros in the
    noise scans and in the data alike (a dead or disconnected channel: its zero noise variance
    cannot be whitened, and it holds nothing); a coil silent in the noise scans only is left for
    the covariance check to refuse."""
    covariance, kspace = arrays["noise_covariance"], arrays["kspace"]
    if covariance is None:
        return {}
    dead = np.flatnonzero(covariance.diagonal().real <= 0)
    if not dead.size or np.any(kspace[:, dead]) or dead.size == kspace.shape[1]:
        return {}
    keep = np.setdiff1d(np.arange(kspace.shape[1]), dead)
    names = ", ".join(map(str, dead.tolist()))
    return {"kspace": kspace[:, keep], "noise_covariance": covariance[np.ix_(keep, keep)],
            "notes": (*arrays["notes"], f"coil {names} (counted from 0) records only zeros, in "
                      f"the noise scans and the data: left out, {keep.size} coils used (later "
                      f"lines count these from 0)")}


def _readouts(table: np.ndarray, trajectory_kind: str, source: str,
              rows: np.ndarray, encoded_x: int | None = None) -> dict[str, Any]:
    """k-space (n, coils, samples) and trajectory (n, samples, 2) of imaging rows (``rows`` of
    /dataset/data), trimmed by discard_pre/post, reversed where flagged ACQ_IS_REVERSE, centre
    sample checked; Cartesian asymmetric echoes placed in readouts of `encoded_x` samples (the
    header's encoded matrix x), with the mask of the samples measured."""
    head = table["head"]
    n_samples, n_coils, n_dims, pre, post = (_constant(head[name], name, source) for name in (
        "number_of_samples", "active_channels", "trajectory_dimensions", "discard_pre", "discard_post"))
    centre_sample = head["center_sample"].astype(np.int64)  # per readout: 0 when not set
    kept = slice(pre, n_samples - post)
    if pre + post >= n_samples:
        raise InputError(f"{source}: discard_pre {pre} + discard_post {post} leave none of the "
                         f"{n_samples} samples")
    data = _stacked(table["data"], 2 * n_coils * n_samples, "data", source, rows)
    kspace = data.view(np.complex64).reshape(table.size, n_coils, n_samples)[:, :, kept]
    largest = np.abs(kspace).max(axis=(1, 2)) if kspace.size else np.zeros(0)
    huge = np.flatnonzero(largest > MAX_SAMPLE)  # the kept samples: the discarded are not read
    if huge.size:  # named by its row here; RawData's own check knows only the imaging index
        raise InputError(f"{source}: acquisition {rows[huge[0]]} (row of /dataset/data) has a "
                         f"sample of magnitude {largest[huge[0]]:.3g}, above {MAX_SAMPLE:g} "
                         f"({huge.size} of the imaging acquisitions in all): the "
                         "reconstruction's single-precision sums would overflow")
    reverse = (head["flags"].astype(np.uint64) & _flag_mask(ismrmrd.ACQ_IS_REVERSE)) != 0
    kspace[reverse] = kspace[reverse, :, ::-1]
    centre, given = centre_sample - pre, centre_sample != 0
    if trajectory_kind == "cartesian":
        # the middle in the order stored (n/2 − 1 for a reversed readout of even n)
        n_kept = kspace.shape[2]
        middle = centre == n_kept // 2
        if n_kept % 2 == 0:
            middle |= reverse & (centre == n_kept // 2 - 1)
        wrong = np.flatnonzero(given & ~middle)
        # an asymmetric echo: shorter than the encoded readout, cut on one side (its centre may
        # still be the middle of the kept samples when 1 or 2 are missing)
        echo = _asymmetric_echo(kspace, np.where(reverse, n_kept - 1 - centre, centre), given,
                                encoded_x)
        if wrong.size and not echo:
            raise InputError(
                f"{source}: acquisition {rows[wrong[0]]} (row of /dataset/data): "
                f"center_sample {centre_sample[wrong[0]]} is not the middle of the {n_kept} "
                f"kept samples, and the header's encodedSpace/matrixSize/x ({encoded_x}) is no "
                f"full readout that this echo fills up to one end (an asymmetric echo needs "
                f"center_sample in every readout and the full readout's length there; a "
                f"converter that removed the readout oversampling of one leaves a header that "
                f"does not describe it)")
        _check_cartesian_lines(table, n_dims, n_samples, source, rows)
        return {"kspace": kspace, "trajectory": None, "reversed": reverse, **echo}
    if n_dims == 0:
        raise InputError(f"{source}: the radial readouts carry no trajectory "
                         "(head.trajectory_dimensions 0); blochmap needs every spoke's k-space "
                         "positions in the file (traj, in cycles per FOV) or the data as BART "
                         "k-space with a trajectory such as `bart traj` writes (docs/formats.md)")
    if n_dims not in (2, 3):
        raise InputError(f"{source}: head.trajectory_dimensions is {n_dims}; radial data needs 2")
    points = _stacked(table["traj"], n_dims * n_samples, "trajectory", source, rows).reshape(
        table.size, n_samples, n_dims)[:, kept]
    if n_dims == 3 and np.abs(points[..., 2]).max() > 0:
        raise InputError(f"{source}: the trajectory has a kz component; blochmap reconstructs 2D slices")
    trajectory = points[..., :2]
    if given.any():  # per readout, in the order stored (reversed readouts: either order, ±1)
        nearest = np.argmin(np.linalg.norm(trajectory, axis=-1), axis=1)
        wrong = np.flatnonzero(given & (np.abs(nearest - centre) > 1))
        if wrong.size:
            raise InputError(f"{source}: acquisition {rows[wrong[0]]} (row of /dataset/data): "
                             f"center_sample {centre_sample[wrong[0]]} disagrees with the "
                             f"trajectory, whose k = 0 lies at sample {nearest[wrong[0]] + pre}")
    trajectory[reverse] = trajectory[reverse, ::-1]
    return {"kspace": kspace, "trajectory": trajectory, "reversed": reverse}


def _check_short_readouts(arrays: dict, full: int | None, nx: int, source: str) -> None:
    """InputError for Cartesian readouts of neither nx nor an even multiple of nx samples,
    shorter than the header's encoded readout, that no center_sample places: an asymmetric
    echo whose k = 0 nothing in the file gives (the encodingLimits of kspace_encoding_step_0
    describe the full readout, not which of its samples were kept).  Readouts of nx samples
    under a larger encoded matrix (a converter that removed the oversampling) pass."""
    n_kept = arrays["kspace"].shape[2]
    if arrays.get("sampled") is not None or not full or n_kept >= int(full) \
            or readout_oversampling(n_kept, nx):
        return
    raise InputError(f"{source}: the Cartesian readouts have {n_kept} samples, fewer than the "
                     f"{full} of the encoded readout (encodedSpace/matrixSize/x): an asymmetric "
                     f"echo? blochmap places one by each readout's center_sample (the sample at "
                     f"k = 0), which these readouts leave unset (0) or set to their middle")


def _echo_note(sampled: np.ndarray | None) -> tuple[str, ...]:
    """The log's note on an asymmetric Cartesian echo (nothing for full echoes)."""
    if sampled is None:
        return ()
    counts = np.unique(sampled.sum(axis=1))
    kept = "/".join(str(int(count)) for count in counts[:3])
    return (f"asymmetric echo: {kept} of the {sampled.shape[1]} samples of a full readout "
            f"measured (k = 0 at center_sample); the samples not measured are left out of the "
            f"fit (docs/formats.md)",)


def _asymmetric_echo(kspace: np.ndarray, centre: np.ndarray, given: np.ndarray,
                     full: int | None) -> dict[str, Any]:
    """Cartesian readouts of an asymmetric echo (k = 0 at sample `centre` of each, in the order
    read) placed in readouts of `full` samples with k = 0 at the middle, ``full // 2``, the
    samples not measured 0: ``{"kspace", "sampled"}`` (the mask of the samples measured,
    RawData.sampled), or {} when that cannot be done: a readout without center_sample, no full
    length in the header, or an echo that does not fit in it up to one of its ends (an
    asymmetric echo is cut on one side; 20 samples with k = 0 at 8 in the middle of an encoded
    48, a converter's decimated readout under the header of the oversampled one, had been
    read at half the k-space spacing: T1 +228 %, reported converged)."""
    n, n_coils, n_kept = kspace.shape
    if not given.all() or not full or int(full) <= n_kept:
        return {}
    full = int(full)
    offset = full // 2 - centre
    if np.any(offset < 0) or np.any(offset + n_kept > full) or \
            not np.all((offset == 0) | (offset + n_kept == full)):
        return {}
    padded = np.zeros((n, n_coils, full), np.complex64)
    sampled = np.zeros((n, full), bool)
    for shift in np.unique(offset):
        chosen = np.flatnonzero(offset == shift)
        padded[chosen, :, shift:shift + n_kept] = kspace[chosen]
        sampled[chosen, shift:shift + n_kept] = True
    return {"kspace": padded, "sampled": sampled}


PAIRING_MISFIT_RATIO = 0.5
"""The trajectory of ACQ_IS_REVERSE readouts is taken as stored in forward order (beside
reversed data) when their image's misfit to the other readouts' image is below this fraction
of its misfit with the trajectory reversed too (:func:`_reversed_pairing`)."""


def _reversed_pairing(arrays: dict, reverse: np.ndarray) -> tuple[str, ...]:
    """Pair the data of ACQ_IS_REVERSE readouts with their trajectory as their image says;
    ``arrays`` (k-space and trajectory both reversed where flagged, the ISMRMRD reading) may
    get the flagged readouts' trajectory back in the order stored, and the note saying so.

    Converters differ: the flag may cover the data only, the trajectory being stored in
    forward order beside reversed data.  Read the ISMRMRD way, every sample of such a
    readout sits at the mirrored k position, and the run still said it had converged.  So when some but not all
    readouts are flagged, a low-resolution image of the flagged readouts (|k| ≤ 6 cycles per
    FOV, each readout's phase at k = 0 taken out, which removes the RF phase cycling and the
    inversion's sign) is compared, by its normalised inner product with the other readouts'
    image, under both pairings; the forward pairing is taken when its misfit (1 − the
    product) is below :data:`PAIRING_MISFIT_RATIO` of the other's.  On the shared tubes file
    (every 2nd, 3rd or 5th readout flagged) and five phantoms (every 2nd, 3rd or 7th):
    misfits 1e-5–0.09 for the right pairing, 0.13–0.32 for the wrong one, both ways round
    (T1 45 % and T2 67 % off on the tubes file before)."""
    trajectory = arrays["trajectory"]
    if trajectory is None or not reverse.any() or reverse.all():
        return ()
    forward = trajectory.copy()
    forward[reverse] = trajectory[reverse, ::-1]
    slices = [arrays["slice"] == index for index in np.unique(arrays["slice"])]
    slices = [chosen for chosen in slices if (chosen & reverse).any() and (chosen & ~reverse).any()]
    kspace = arrays["kspace"]
    others = [_low_resolution(kspace, trajectory, np.flatnonzero(chosen & ~reverse))
              for chosen in slices]
    misfits = []
    for flagged in (trajectory, forward):
        products = np.zeros(3, complex)
        for chosen, other in zip(slices, others):
            mine = _low_resolution(kspace, flagged, np.flatnonzero(chosen & reverse))
            products += (np.vdot(other, mine), np.vdot(other, other).real, np.vdot(mine, mine).real)
        norms = products[1].real * products[2].real
        if norms <= 0:
            return ()
        misfits.append(1 - abs(products[0]) / np.sqrt(norms))
    as_read, stored = misfits
    if not stored < PAIRING_MISFIT_RATIO * as_read:
        return ()
    arrays["trajectory"] = forward
    return (f"the {int(reverse.sum())} ACQ_IS_REVERSE readouts (of {reverse.size}) store reversed "
            f"data beside a trajectory in forward order (the flag applied to the data only): "
            f"their data are paired with the trajectory as stored, whose image fits the other "
            f"readouts' (misfit {stored:.3g}; {as_read:.3g} with the trajectory reversed too, "
            f"the ISMRMRD reading)",)


def _low_resolution(kspace: np.ndarray, trajectory: np.ndarray, rows: np.ndarray,
                    radius: float = 6.0, size: int = 12, most: int = 1000) -> np.ndarray:
    """(coils, size, size) gridded image (solver.trajectory.grid_frames) of the samples within
    `radius` cycles per FOV of k = 0 of readouts `rows` (at most `most` of them, evenly
    spread; only those are copied), each divided by the phase of its coil-summed sample
    nearest k = 0; zero when no sample lies that near."""
    from blochmap.solver.trajectory import grid_frames  # finufft, only for flagged files

    if rows.size > most:
        rows = rows[np.linspace(0, rows.size - 1, most).astype(int)]
    kspace, trajectory = kspace[rows], trajectory[rows]
    distance = np.linalg.norm(trajectory, axis=-1)
    centre = kspace[np.arange(kspace.shape[0]), :, np.argmin(distance, axis=1)].sum(axis=1)
    phase = np.divide(np.conj(centre), np.abs(centre), out=np.zeros_like(centre),
                      where=np.abs(centre) > 0)
    near = distance <= radius  # the others are zeroed: on the small grid they would alias
    if not near.any():  # e.g. a trajectory in other units (refused later, with its hint)
        return np.zeros((kspace.shape[1], size, size), complex)
    data = np.moveaxis(kspace * phase[:, None, None] * near[:, None, :], 1, 0)[None]
    return grid_frames(data, trajectory[None], (size, size))[0]


def _check_cartesian_lines(table: np.ndarray, n_dims: int, n_samples: int, source: str,
                           rows: np.ndarray) -> None:
    """InputError when a header says Cartesian but the readouts carry a trajectory that is
    not a line along k_x (radial spokes read as Cartesian went, every one, onto line 0, and
    the run ended only in a 'not converged' warning).  Readouts without trajectory points, or
    with Cartesian lines written into them, pass."""
    if n_dims not in (2, 3):
        return
    points = _stacked(table["traj"], n_dims * n_samples, "trajectory", source, rows).reshape(
        table.size, n_samples, n_dims)[..., :2]
    span = points[:, -1] - points[:, 0]
    length = np.linalg.norm(span, axis=-1)
    tilted = np.flatnonzero(np.abs(span[:, 1]) > 1e-3 * np.maximum(length, 1e-12))
    if tilted.size:
        raise InputError(f"{source}: the header's encoding trajectory is 'cartesian', but "
                         f"acquisition {rows[tilted[0]]} (row of /dataset/data) carries a "
                         f"trajectory that is no line along k_x; radial data need "
                         f"<trajectory>radial</trajectory>")


def _check_counters(idx: np.ndarray, source: str) -> None:
    for name in REFUSED_COUNTERS:
        distinct = np.unique(idx[name])
        if distinct.size > 1:
            raise InputError(f"{source}: idx.{name} varies ({distinct[:4].tolist()} ...); blochmap "
                             f"reconstructs one {name.replace('_', ' ')} per file (split the file)")


def _averaged(arrays: dict[str, Any], average: np.ndarray, source: str) -> dict[str, Any]:
    """Average the acquisitions that differ only in idx.average (all other indices equal)."""
    if np.unique(average).size == 1:
        return arrays
    keys = np.stack([arrays[name] for name in ("slice", "inversion", "repetition", "spoke")])
    groups, group_of, counts = np.unique(keys, axis=1, return_inverse=True, return_counts=True)
    if np.any(counts != counts[0]):
        raise InputError(f"{source}: readouts repeat unevenly over idx.average "
                         f"({sorted(set(counts.tolist()))} averages per readout)")
    group_of = group_of.reshape(-1)
    first = np.zeros(groups.shape[1], np.int64)
    first[group_of[::-1]] = np.arange(group_of.size)[::-1]
    kspace = np.zeros((groups.shape[1],) + arrays["kspace"].shape[1:], np.complex128)
    np.add.at(kspace, group_of, arrays["kspace"])
    result = {name: arrays[name][first] for name in ("slice", "inversion", "repetition", "spoke")}
    result["kspace"] = (kspace / counts[0]).astype(np.complex64)
    trajectory = arrays["trajectory"]
    if trajectory is not None and not np.allclose(trajectory, trajectory[first][group_of], atol=1e-4):
        raise InputError(f"{source}: averaged readouts (idx.average) have different trajectories")
    result["trajectory"] = None if trajectory is None else trajectory[first]
    sampled = arrays.get("sampled")
    if sampled is not None:
        if np.any(sampled != sampled[first][group_of]):
            raise InputError(f"{source}: averaged readouts (idx.average) have different "
                             "asymmetric echoes (center_sample)")
        result["sampled"] = sampled[first]
    return result


def _read_tr_counters(arrays: dict[str, Any], trajectory_kind: str) -> tuple[str, ...]:
    """TR counters written in another convention than docs/formats.md's (idx.repetition the TR
    after the inversion, idx.set the inversion): ``arrays`` read so, and the notes the log
    gives (RawData.notes), per slice:

    * a radial scan with one inversion, idx.repetition the same in every readout and the readouts
      numbered by idx.kspace_encode_step_1 (a line counter): one TR cannot be reconstructed, so
      the line counter is read as the TR (a single shot), and ``arrays`` are changed so;
    * several inversions whose idx.repetition ranges follow one another (set 1 starting after
      set 0's last): read as docs/formats.md says (each set's TRs counted from that inversion,
      so set 1 starts late in the recovery), with a note saying so and what to change if the
      counter ran over the whole scan instead: both designs write the same counters."""
    notes = []
    repetition, inversion, spoke, slices = (arrays[name].copy() for name in ("repetition", "inversion",
                                                                          "spoke", "slice"))
    for index in np.unique(slices):
        chosen = slices == index
        sets = np.unique(inversion[chosen])
        where = f" (slice {int(index)})" if np.unique(slices).size > 1 else ""
        if sets.size > 1:
            ranges = [(int(repetition[chosen & (inversion == s)].min()),
                       int(repetition[chosen & (inversion == s)].max())) for s in sets]
            if all(end < start for (_, end), (start, _) in zip(ranges, ranges[1:])):
                notes.append(
                    f"idx.repetition{where} does not restart at the inversions (idx.set {int(sets[1])} "
                    f"starts at repetition {ranges[1][0]}, after set {int(sets[0])}'s last, {ranges[0][1]}): "
                    "read as the TR after each inversion, so each set samples a later part of "
                    "the recovery; if the counter ran over the whole scan instead, count "
                    "idx.repetition from 0 after every inversion (docs/formats.md)")
        elif (trajectory_kind != "cartesian" and chosen.sum() > 1
              and np.unique(repetition[chosen]).size == 1
              and np.unique(spoke[chosen]).size == chosen.sum()):
            lines = spoke[chosen]
            repetition[chosen], spoke[chosen] = lines, 0
            notes.append(f"idx.repetition{where} is {int(arrays['repetition'][chosen][0])} in every "
                         f"readout and idx.kspace_encode_step_1 numbers them {int(lines.min())}…"
                         f"{int(lines.max())}: read as a single shot with the TR in "
                         "kspace_encode_step_1 (docs/formats.md counts it in idx.repetition)")
    arrays["repetition"], arrays["spoke"] = repetition, spoke
    return tuple(dict.fromkeys(notes))


def _axial_stack(geometry: tuple[SliceGeometry, ...]) -> bool:
    """True when the slice centres form one regular stack along z (or there is one slice):
    only then can a position without directions be placed axially."""
    if len(geometry) == 1:
        return True
    centres = np.array([g.position for g in geometry])
    steps = np.diff(centres[:, 2])
    return bool(np.allclose(centres[:, :2], centres[0, :2]) and np.all(steps != 0)
                and np.allclose(steps, steps[0]))


def _slice_geometries(head: np.ndarray, slices: np.ndarray, thickness: float,
                      rows: np.ndarray) -> tuple[SliceGeometry, ...]:
    """Geometry of every slice (ascending index) from its first imaging readout's header;
    ``rows`` are the readouts' rows in /dataset/data (for the messages)."""
    geometries = []
    for index in np.unique(slices):
        first = np.flatnonzero(slices == index)[0]
        row = head[first]
        with naming(f"acquisition {rows[first]} (slice {index})"):
            geometries.append(SliceGeometry(
                position=tuple(metres_from_mm(float(v)) for v in row["position"]),
                read_dir=tuple(row["read_dir"]), phase_dir=tuple(row["phase_dir"]),
                slice_dir=tuple(row["slice_dir"]), thickness=thickness))
    return tuple(geometries)


def _imaging_arrays(table: np.ndarray, trajectory_kind: str, thickness: float, source: str,
                    encoded_x: int | None = None) -> dict[str, Any]:
    """RawData arrays (k-space, trajectory, indices, noise covariance, geometry) of a table."""
    flags = table["head"]["flags"].astype(np.uint64)
    imaging = (flags & _flag_mask(*NON_IMAGING_FLAGS)) == 0
    if not imaging.any():
        raise InputError(f"{source}: /dataset/data holds no imaging acquisitions "
                         "(all are noise, calibration or other non-image scans)")
    is_noise = (flags & _flag_mask(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)) != 0
    noise, noise_rows = table[is_noise], np.flatnonzero(is_noise)
    rows = np.flatnonzero(imaging)
    table = table[imaging]
    head, idx = table["head"], table["head"]["idx"]
    _check_counters(idx, source)
    arrays = _readouts(table, trajectory_kind, source, rows, encoded_x)
    arrays.update(repetition=idx["repetition"].astype(np.int64), inversion=idx["set"].astype(np.int64),
                  spoke=idx["kspace_encode_step_1"].astype(np.int64), slice=idx["slice"].astype(np.int64))
    pairing = _reversed_pairing(arrays, arrays.pop("reversed"))
    with naming(source):
        geometry = _slice_geometries(head, arrays["slice"], thickness, rows)
    arrays = _averaged(arrays, idx["average"], source)
    arrays["notes"] = (*pairing, *_echo_note(arrays.get("sampled")),
                       *_read_tr_counters(arrays, trajectory_kind))
    arrays["noise_covariance"] = noise_covariance(noise, arrays["kspace"].shape[1], source,
                                                  noise_rows)
    arrays.update(_without_dead_coils(arrays))
    labelled = np.unique(noise["head"]["idx"]["slice"]) if noise.size else ()
    if len(labelled) > 1 and len(np.unique(arrays["slice"])) > 1:
        arrays["notes"] += (f"the noise scans carry {len(labelled)} slice numbers (idx.slice): "
                            "they are pooled into one noise covariance, used for every slice",)
    has_geometry = any(np.any(np.asarray(g.read_dir)) for g in geometry)
    placed = any(np.any(np.asarray(g.position)) for g in geometry) and _axial_stack(geometry)
    if not has_geometry and placed:  # a position without directions: keep it, axially
        geometry = tuple(dataclasses.replace(g, read_dir=(1.0, 0.0, 0.0), phase_dir=(0.0, 1.0, 0.0),
                                             slice_dir=(0.0, 0.0, 1.0)) for g in geometry)
        arrays["notes"] += ("the readouts give a position but no read/phase/slice directions: "
                            "NIfTI maps are placed there axially (read along x, phase along y)",)
    arrays["geometry"] = geometry if has_geometry or placed else None
    return arrays


def read_ismrmrd(path: str | os.PathLike, protocol: ProtocolTable | None = None) -> RawData:
    """Read an ISMRMRD HDF5 raw-data file (layout: docs/formats.md, "ISMRMRD").

    `protocol` (a ``--protocol`` table) supplies what the header lacks and overrides what it
    has. Raises InputError with one line naming the file for anything that cannot be used.
    """
    source = str(path)
    with files.open_hdf5(path) as file:
        header = _header(_xml_text(file), source)
        geometry = _geometry(header, source)
        found, header_notes = _found_protocol(header, source)
        table = _table(file)
    fields = protocol_fields(found, protocol, source)
    fields["trajectory_kind"] = geometry["trajectory_kind"]
    nx, full = geometry["image_shape"][1], geometry["encoded"][0]
    # an asymmetric echo is placed only in a readout of a length that blochmap reads
    placeable = full if full and readout_oversampling(int(full), nx) else None
    arrays = _imaging_arrays(table, geometry["trajectory_kind"], geometry["thickness"], source,
                             placeable)
    if geometry["trajectory_kind"] == "cartesian":
        _check_short_readouts(arrays, geometry["encoded"][0], geometry["image_shape"][1], source)
    spacing = () if geometry["trajectory_kind"] != "cartesian" else _check_cartesian_spacing(
        geometry["encoded"], arrays["kspace"].shape[2], geometry["image_shape"][1], source)
    arrays["notes"] = (*header_notes, *spacing, *override_notes(found, protocol, "the header's"),
                       *arrays.get("notes", ()))
    return assemble_raw(source, fields, image_shape=geometry["image_shape"], fov=geometry["fov"], **arrays)


# --- writing ----------------------------------------------------------------------------------


def _limit(values: np.ndarray, center: int = 0) -> schema.limitType:
    return schema.limitType(minimum=0, maximum=int(values.max()), center=center)


def header_xml(raw: RawData) -> str:
    """The ISMRMRD XML header of `raw` (schema-typed, from the official package)."""
    p, (ny, nx), (fov_y, fov_x) = raw.protocol, raw.image_shape, raw.fov
    thickness = mm_from_metres(raw.geometry[0].thickness) if raw.geometry else _SLICE_THICKNESS_MM
    encoded_fov_x = mm_from_metres(fov_x) * raw.n_samples / nx
    space = {name: schema.encodingSpaceType(
        matrixSize=schema.matrixSizeType(x=size[0], y=size[1], z=1),
        fieldOfView_mm=schema.fieldOfViewMm(x=fov[0], y=fov[1], z=thickness))
        for name, size, fov in (("encodedSpace", (raw.n_samples, ny), (encoded_fov_x, mm_from_metres(fov_y))),
                                ("reconSpace", (nx, ny), (mm_from_metres(fov_x), mm_from_metres(fov_y))))}
    centre = ny // 2 if p.trajectory_kind == "cartesian" else 0
    limits = schema.encodingLimitsType(
        kspace_encoding_step_1=_limit(raw.spoke, centre), slice=_limit(raw.slice),
        repetition=_limit(raw.repetition), set=_limit(raw.inversion))
    encoding = schema.encodingType(**space, encodingLimits=limits,
                                   trajectory=schema.trajectoryType(p.trajectory_kind))
    angles = [p.flip_angle_deg] if p.flip_angles_deg is None else list(p.flip_angles_deg)
    sequence = schema.sequenceParametersType(
        TR=[ms_from_seconds(p.tr)], TE=[ms_from_seconds(p.te)], TI=[ms_from_seconds(p.ti)], flipAngle_deg=angles,
        sequence_type=p.sequence_type)
    user = schema.userParametersType(
        userParameterDouble=[schema.userParameterDoubleType(name=name, value=value) for name, value in
                             (("rf_duration_s", p.rf_duration), ("bwtp", p.bwtp), ("rf_window", p.rf_window))],
        userParameterString=[schema.userParameterStringType(name=name, value=value) for name, value in
                             (("inversion", p.inversion), ("receiver_phase", p.receiver_phase))])
    header = schema.ismrmrdHeader(
        acquisitionSystemInformation=schema.acquisitionSystemInformationType(receiverChannels=raw.n_coils),
        experimentalConditions=schema.experimentalConditionsType(H1resonanceFrequency_Hz=_H1_FREQUENCY_HZ),
        encoding=[encoding], sequenceParameters=sequence, userParameters=user)
    return schema.ToXML(header)


def acquisition_table(raw: RawData) -> np.ndarray:
    """The /dataset/data compound rows for `raw`; head fields blochmap does not use are zero."""
    largest = max(raw.n_samples, raw.n_coils, int(raw.spoke.max()), int(raw.repetition.max()),
                  int(raw.inversion.max()), int(raw.slice.max()))
    if largest > np.iinfo(np.uint16).max:
        raise InputError(f"{raw.source or 'raw data'}: a size or index ({largest}) exceeds the "
                         "16-bit fields of the ISMRMRD acquisition header")
    table = np.zeros(raw.n_acquisitions, ACQUISITION_DTYPE)
    head = table["head"]
    head["version"] = 1
    head["scan_counter"] = np.arange(raw.n_acquisitions)
    head["number_of_samples"] = raw.n_samples
    head["available_channels"] = head["active_channels"] = raw.n_coils
    head["center_sample"] = raw.n_samples // 2
    for name, values in (("kspace_encode_step_1", raw.spoke), ("repetition", raw.repetition),
                         ("set", raw.inversion), ("slice", raw.slice)):
        head["idx"][name] = values
    if raw.geometry is not None:
        position = {index: geometry for index, geometry in zip(raw.slice_indices, raw.geometry)}
        for name in ("position", "read_dir", "phase_dir", "slice_dir"):
            scale = mm_from_metres(1.0) if name == "position" else 1.0
            head[name] = np.array([getattr(position[s], name) for s in raw.slice]) * scale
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
    ISMRMRD tools read), atomically. The noise covariance is not written (ISMRMRD stores noise
    scans, not their covariance; the native layout keeps it)."""
    header = header_xml(raw)
    table = acquisition_table(raw)
    with files.hdf5_output(path) as file:
        group = file.create_group("dataset")
        xml = group.create_dataset("xml", shape=(1,), dtype=h5py.string_dtype("ascii"))
        xml[0] = header.encode("ascii")
        group.create_dataset("data", data=table, maxshape=(None,), chunks=(min(table.size, 1024),))
