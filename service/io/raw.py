"""The raw-data model shared by every reader and writer: protocol, acquisitions, slices, noise.

No file format lives here (and no h5py): the format modules of this package read their files
into one frozen, validated :class:`RawData` and write it back. A protocol can be completed or
overridden by a protocol table (``--protocol FILE.toml``, a watch ``[protocol]`` table or
sidecar) whose keys are :data:`PROTOCOL_KEYS`; :func:`protocol_fields` merges such a table with
what a file's header holds and names every missing value at once.

Units: SI inside (s, m); the flip angle stays in degrees as the user gave it
(:attr:`Protocol.flip_angle_deg`); the ms/mm of file formats are converted with the helpers
below and nowhere else.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from blochmap.service.errors import InputError
from blochmap.solver import protocols
from blochmap.solver.pulses import MAX_BWTP
from blochmap.solver.sequence import Readout, RFPulse, Sequence, SequenceError

# --- vocabulary and limits ----------------------------------------------------------------

SEQUENCE_TYPES = protocols.SEQUENCE_TYPES
"""Sequence types the signal model knows: IR-bSSFP, bSSFP, IR-FLASH, FLASH."""
BSSFP_TYPES = ("IR-bSSFP", "bSSFP")
"""Sequence types with the α/2 – TR/2 preparation (the pulse must fit into TR/2)."""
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
"""Window parameter of a Hamming-windowed sinc pulse [1]; the default for ``rf_window``."""
RECEIVER_PHASES = ("auto", "rf", "fixed")
"""``"rf"``: the receiver (ADC) phase follows the RF phase, so bSSFP data do not alternate from
TR to TR (scanners, BART, converted ISMRMRD files); ``"fixed"``: the data alternate with the RF
phase like the magnetisation of ``blochmap simulate``; ``"auto"``: decided from the data."""
NORMALISED_TRAJECTORY_REACH = 0.5 * TRAJECTORY_MARGIN
"""A radial trajectory reaching no further than this [cycles per FOV] is in normalised units."""
SHORT_TRAJECTORY_FRACTION = 0.2
"""A radial trajectory reaching less than this fraction of the image size [cycles per FOV] on
both axes (0.4 of the ±N/2 a spoke spans) is taken to be in other units: the image would hold
2.5 times the resolution the data have (a reconstruction matrix twice the acquired one, as
scanners interpolate, reaches 0.25 and is read)."""

PROTOCOL_KEYS = {
    "tr_s": "tr", "te_s": "te", "flip_angle_deg": "flip_angle_deg",
    "flip_angles_deg": "flip_angles_deg", "rf_duration_s": "rf_duration", "bwtp": "bwtp",
    "rf_window": "rf_window", "inversion": "inversion", "sequence_type": "sequence_type",
    "receiver_phase": "receiver_phase", "ti_s": "ti", "seq_file": "seq_file",
}
"""Protocol table key (TOML, unit in the name) → :class:`Protocol` field."""
REQUIRED_PROTOCOL_KEYS = ("tr_s", "te_s", "flip_angle_deg", "rf_duration_s", "bwtp")
"""Keys without a default: a file's header or a protocol table must give them."""
PROTOCOL_DEFAULTS = {"rf_window": HAMMING_WINDOW, "inversion": "ideal",
                     "sequence_type": "IR-bSSFP", "receiver_phase": "auto", "ti_s": 0.0}
"""Values used when neither the header nor a protocol table gives them."""
SEQUENCE_FILE_TYPE = "file"
"""``sequence_type`` of a protocol whose sequence is a sequence file (``seq_file``)."""
SEQUENCE_FILE_DEFINES = ("tr_s", "te_s", "flip_angle_deg", "flip_angles_deg", "rf_duration_s",
                         "bwtp", "rf_window", "sequence_type", "ti_s")
"""Protocol keys a sequence file defines: a protocol table giving them with ``seq_file`` is
refused; the header's values are replaced by the sequence's (:func:`sequence_summary`)."""

def seconds_from_ms(value: float) -> float:
    return value / 1000.0


def ms_from_seconds(value: float) -> float:
    return value * 1000.0


def metres_from_mm(value: float) -> float:
    return value / 1000.0


def mm_from_metres(value: float) -> float:
    return value * 1000.0


# --- the raw data model -------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Protocol:
    """The sequence as the signal model needs it: IR-bSSFP or bSSFP with α/2 – TR/2
    preparation, IR-FLASH (inversion time :attr:`ti`) or FLASH (solver/protocols.py).

    Validated on construction; a bad value raises :class:`InputError`.
    """

    tr: float
    """Repetition time [s]."""
    te: float
    """Echo time, counted from the start of the TR [s]."""
    flip_angle_deg: float
    """Nominal flip angle [deg]; the user-interface unit, kept as given."""
    rf_duration: float
    """Duration of each sinc RF pulse [s]; bSSFP: shorter than TR/2 (α/2 preparation);
    FLASH: at most TE."""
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
    receiver_phase: str = "auto"
    """Receiver phase convention of the data, one of :data:`RECEIVER_PHASES`."""
    ti: float = 0.0
    """Inversion time [s] of IR-FLASH: from the ideal inversion to the start of the first TR
    (ISMRMRD ``sequenceParameters/TI`` [ms], protocol key ``ti_s``); unused by the others."""
    seq_file: str | None = None
    """Path of the sequence file (protocol key ``seq_file``) whose :attr:`sequence` is the
    model; None: the sequence of :attr:`sequence_type`."""
    sequence: Sequence | None = None
    """The sequence read from :attr:`seq_file` (one readout per repetition); with it,
    :attr:`sequence_type` is ``"file"`` and the timing fields only summarise it
    (:func:`sequence_summary`)."""

    def __post_init__(self):
        for name in ("tr", "te", "flip_angle_deg", "rf_duration", "bwtp", "rf_window", "ti"):
            object.__setattr__(self, name, finite_number(getattr(self, name), name))
        object.__setattr__(self, "n_repetitions", whole_number(self.n_repetitions, "n_repetitions"))
        if self.flip_angles_deg is not None:
            angles = tuple(finite_number(value, "flip_angles_deg") for value in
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

    def table(self) -> dict[str, Any]:
        """The protocol as a protocol table (keys of :data:`PROTOCOL_KEYS`, TOML units), as
        recorded in the maps file."""
        table = {key: getattr(self, name) for key, name in PROTOCOL_KEYS.items()}
        if table["flip_angles_deg"] is None:
            del table["flip_angles_deg"]
        else:
            table["flip_angles_deg"] = list(table["flip_angles_deg"])
        if self.sequence_type != "IR-FLASH":  # TI is IR-FLASH's alone
            del table["ti_s"]
        if self.seq_file is None:
            del table["seq_file"]
        else:  # the sequence file defines the rest
            table = {key: value for key, value in table.items() if key not in SEQUENCE_FILE_DEFINES}
        return table


SHORTEST_TIME = 1e-4
"""[s] A TR or TE below this (100 µs) is a unit slip: ISMRMRD headers give TR, TE and TI in
milliseconds, protocol files (tr_s, te_s) in seconds."""


def _seconds_hint(p: Protocol) -> str:
    """'' or a hint appended to a protocol refusal when TR or TE lie below :data:`SHORTEST_TIME`
    (a header written in seconds under its millisecond fields gave "TE (2.25e-06 s) falls
    inside the RF pulse")."""
    short = [f"{name} {value:g} s" for name, value in (("TR", p.tr), ("TE", p.te))
             if 0 < value < SHORTEST_TIME]
    if not short:
        return ""
    return (f" ({' and '.join(short)} below 100 µs: an ISMRMRD header gives TR, TE and TI in "
            "milliseconds, a protocol file's tr_s, te_s in seconds)")


def _check_protocol_values(protocol: Protocol) -> None:
    """Raise InputError for the first physically impossible or unsupported protocol value."""
    p = protocol
    if p.sequence is not None:
        _check_sequence_file_protocol(p)
        return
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
        (p.sequence_type in BSSFP_TYPES and p.rf_duration >= p.tr / 2,
         f"RF pulse duration ({p.rf_duration:g} s) must be shorter than TR/2 ({p.tr / 2:g} s) "
         "for the alpha/2 - TR/2 preparation"),
        (p.sequence_type not in BSSFP_TYPES and p.rf_duration > p.te,
         f"TE ({p.te:g} s) falls inside the RF pulse ({p.rf_duration:g} s); TE is counted from "
         "the start of the TR"),
        (p.ti < 0, f"the inversion time TI must be >= 0 s, got {p.ti:g} s"),
        (p.bwtp <= 0, f"bandwidth-time product bwtp must be positive, got {p.bwtp:g}"),
        (p.bwtp > MAX_BWTP, f"bandwidth-time product bwtp must be at most {MAX_BWTP:g}, "
                            f"got {p.bwtp:g}"),
        (not 0 <= p.rf_window <= 1, f"rf_window must lie in [0, 1], got {p.rf_window:g}"),
        (p.n_repetitions < 1, f"there must be at least one repetition, got {p.n_repetitions}"),
        (p.trajectory_kind not in TRAJECTORY_KINDS,
         f"unknown trajectory {p.trajectory_kind!r} (known: {', '.join(TRAJECTORY_KINDS)})"),
        (p.inversion not in INVERSION_KINDS,
         f"unknown inversion {p.inversion!r} (known: {', '.join(INVERSION_KINDS)})"),
        (p.sequence_type not in SEQUENCE_TYPES,
         f"unknown sequence_type {p.sequence_type!r} (known: {', '.join(SEQUENCE_TYPES)}; "
         "a --protocol file can set it)"),
        (p.receiver_phase not in RECEIVER_PHASES,
         f"unknown receiver_phase {p.receiver_phase!r} (known: {', '.join(RECEIVER_PHASES)})"),
    ]
    for failed, message in problems:
        if failed:
            raise InputError(message + _seconds_hint(p))


def _check_sequence_file_protocol(p: Protocol) -> None:
    """Raise InputError when the sequence of a sequence file does not fit the data."""
    problems = [
        (p.sequence.n_readouts != p.n_repetitions,
         f"the sequence file {p.seq_file} has {p.sequence.n_readouts} readouts but the data "
         f"have {p.n_repetitions} repetitions (one readout per repetition)"),
        (p.trajectory_kind not in TRAJECTORY_KINDS,
         f"unknown trajectory {p.trajectory_kind!r} (known: {', '.join(TRAJECTORY_KINDS)})"),
        (p.inversion not in INVERSION_KINDS,
         f"unknown inversion {p.inversion!r} (known: {', '.join(INVERSION_KINDS)})"),
        (p.receiver_phase not in RECEIVER_PHASES,
         f"unknown receiver_phase {p.receiver_phase!r} (known: {', '.join(RECEIVER_PHASES)})"),
    ]
    for failed, message in problems:
        if failed:
            raise InputError(message)


def sequence_summary(sequence: Sequence) -> dict[str, Any]:
    """Protocol fields that describe a sequence file's `sequence` for the record (the model
    uses the sequence itself): TR the median spacing of the readouts (the duration for one),
    TE the time from the start of the pulse before the first readout to it, the flip angle
    [deg], duration, bwtp and window of the first RF pulse (1°, 0 s, 1, 0 without one)."""
    pulses = [block for block in sequence.blocks if isinstance(block, RFPulse)]
    times = sequence.readout_times()
    t, pulse_start = 0.0, 0.0
    for block in sequence.blocks:
        if isinstance(block, RFPulse):
            pulse_start = t
        if isinstance(block, Readout):
            break
        t += block.duration()
    first = pulses[0] if pulses else None
    return {"tr": float(np.median(np.diff(times))) if len(times) > 1 else sequence.duration,
            "te": t - pulse_start, "flip_angle_deg": math.degrees(first.flip_angle) if first else 1.0,
            "rf_duration": first.shape.duration if first else 0.0,
            "bwtp": first.shape.bwtp if first else 1.0, "rf_window": first.shape.window if first else 0.0,
            "sequence_type": SEQUENCE_FILE_TYPE, "ti": 0.0, "flip_angles_deg": None}


@dataclass(frozen=True, kw_only=True)
class SliceGeometry:
    """Where one slice lies (ISMRMRD acquisition header of its first imaging readout)."""

    position: tuple[float, float, float]
    """Centre of the slice [m] in the scanner's patient coordinates (ISMRMRD ``position``)."""
    read_dir: tuple[float, float, float]
    """Unit vector of the readout direction, image axis 1 (x, columns)."""
    phase_dir: tuple[float, float, float]
    """Unit vector of the phase-encode direction, image axis 0 (y, rows)."""
    slice_dir: tuple[float, float, float]
    """Unit vector normal to the slice."""
    thickness: float
    """Slice thickness [m] (ISMRMRD ``encodedSpace/fieldOfView_mm/z``)."""

    def __post_init__(self):
        for name in ("position", "read_dir", "phase_dir", "slice_dir"):
            values = tuple(finite_number(float(v), name) for v in np.ravel(getattr(self, name)))
            if len(values) != 3:
                raise InputError(f"slice {name} must have three components, got {len(values)}")
            object.__setattr__(self, name, values)
        object.__setattr__(self, "thickness", finite_number(self.thickness, "slice thickness"))


@dataclass(frozen=True, kw_only=True)
class RawData:
    """Multi-coil k-space of 2D IR-bSSFP experiments (one or more slices), with the protocol.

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
    slice: np.ndarray | None = None
    """int64 (n_acquisitions,): slice index (ISMRMRD ``idx.slice``); None: all in slice 0."""
    noise_covariance: np.ndarray | None = None
    """complex128 (n_coils, n_coils): coil noise covariance Ψ from noise-scan acquisitions
    (per sample, data units squared); None when the file had no noise scan."""
    geometry: tuple[SliceGeometry, ...] | None = None
    """Position and orientation of every slice, in the order of :attr:`slice_indices`; None
    when the file does not say."""
    notes: tuple[str, ...] = ()
    """How the reader interpreted something the file says in another convention than
    docs/formats.md's (logged by the reconstruction, e.g. how the TR was counted)."""
    sampled: np.ndarray | None = None
    """bool (n_acquisitions, n_samples): the samples of each Cartesian readout that were
    measured, one run through k = 0 (an asymmetric echo: the samples on one side stop short of
    the k-space edge; stored as 0 and left out of the fit); None: every sample (full echoes,
    radial readouts)."""

    def __post_init__(self):
        where = self.source or "raw data"
        with naming(where):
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
    def slice_indices(self) -> tuple[int, ...]:
        """The slice indices present, ascending (the order of multi-slice maps)."""
        return tuple(int(value) for value in np.unique(self.slice))

    def slice_data(self, index: int) -> "RawData":
        """The acquisitions of slice `index` as single-slice RawData (slice index 0)."""
        chosen = np.flatnonzero(self.slice == index)
        if chosen.size == 0:
            raise ValueError(f"there is no slice {index}")
        position = self.slice_indices.index(index)
        arrays = {name: getattr(self, name)[chosen] for name in ("kspace", "repetition", "inversion", "spoke")}
        arrays["trajectory"] = None if self.trajectory is None else self.trajectory[chosen]
        arrays["sampled"] = None if self.sampled is None else self.sampled[chosen]
        geometry = None if self.geometry is None else (self.geometry[position],)
        source = self.source if len(self.slice_indices) == 1 else f"{self.source} (slice {index})"
        n_repetitions = int(arrays["repetition"].max()) + 1  # a slice may have fewer TRs
        angles, sequence = self.protocol.flip_angles_deg, self.protocol.sequence
        protocol = dataclasses.replace(
            self.protocol, n_repetitions=n_repetitions,
            flip_angles_deg=None if angles is None else angles[:n_repetitions],
            sequence=sequence if sequence is None or sequence.n_readouts == n_repetitions
            else sequence.first_readouts(n_repetitions))
        return RawData(**arrays, image_shape=self.image_shape, fov=self.fov, protocol=protocol,
                       source=source, noise_covariance=self.noise_covariance, geometry=geometry,
                       notes=self.notes)

    @property
    def phase_encode_lines(self) -> np.ndarray:
        """Cartesian phase-encode line per acquisition (0 … ny-1, centre ny // 2)."""
        if self.protocol.trajectory_kind != "cartesian":
            raise ValueError("phase-encode lines exist only for Cartesian data")
        return self.spoke


#: largest |k-space sample| accepted: single precision (≤ 3.4e38) must hold sums over all samples
MAX_SAMPLE = 1e30


def _normalise_raw(raw: RawData) -> None:
    """Validate `raw` and store read-only, correctly typed arrays in it."""
    if not isinstance(raw.protocol, Protocol):
        raise InputError("protocol is missing")
    kspace = readonly(finite_array(raw.kspace, np.complex64, "k-space data"))
    if kspace.ndim != 3 or 0 in kspace.shape:
        raise InputError(
            f"k-space must be a non-empty (acquisitions, coils, samples) array, got shape {kspace.shape}")
    largest = np.abs(kspace).max()
    if largest > MAX_SAMPLE:
        first = np.unravel_index(int(np.abs(kspace).argmax()), kspace.shape)
        raise InputError(f"k-space data have a sample of magnitude {largest:.3g} (at index "
                         f"{tuple(int(i) for i in first)}): above {MAX_SAMPLE:g}, the "
                         f"reconstruction's single-precision sums would overflow")
    object.__setattr__(raw, "image_shape", checked_image_shape(raw.image_shape))
    nx = raw.image_shape[1]
    sampled = _checked_sampled(raw, kspace)
    if raw.protocol.trajectory_kind == "cartesian" and \
            (readout_oversampling(kspace.shape[2], nx) or 1) > 1:
        kspace = readonly(without_readout_oversampling(kspace, nx))
        sampled = None if sampled is None else sampled_after_crop(sampled, nx)
        if sampled is not None and not sampled[:, nx // 2].all():
            first = int(np.flatnonzero(~sampled[:, nx // 2])[0])
            raise InputError(f"readout {first}: its asymmetric echo stops within "
                             f"{EDGE_GUARD:g} cycle per FOV of k = 0 on its short side, which "
                             "the oversampling crop cannot give from the samples measured (a "
                             "near-half echo)")
    if sampled is not None:  # what the crop spread into the missing samples is not data
        kspace = readonly(np.where(sampled[:, None, :], kspace, 0).astype(np.complex64))
        sampled = None if sampled.all() else readonly(sampled)
    object.__setattr__(raw, "kspace", kspace)
    object.__setattr__(raw, "sampled", sampled)
    object.__setattr__(raw, "fov", checked_fov(raw.fov))
    for name in ("repetition", "inversion", "spoke"):
        object.__setattr__(raw, name, index_array(getattr(raw, name), name, kspace.shape[0]))
    if raw.repetition.max() + 1 != raw.protocol.n_repetitions:
        raise InputError(f"the largest repetition index is {raw.repetition.max()}, but the protocol "
                         f"announces {raw.protocol.n_repetitions} repetitions")
    slices = np.zeros(kspace.shape[0], np.int64) if raw.slice is None else raw.slice
    object.__setattr__(raw, "slice", index_array(slices, "slice", kspace.shape[0]))
    _check_readouts(raw, kspace)
    object.__setattr__(raw, "trajectory", _checked_trajectory(raw))
    object.__setattr__(raw, "noise_covariance", _checked_covariance(raw.noise_covariance, raw.n_coils))
    if raw.geometry is not None:
        geometry = tuple(raw.geometry)
        if len(geometry) != len(raw.slice_indices) or not all(isinstance(g, SliceGeometry) for g in geometry):
            raise InputError(f"{len(geometry)} slice geometries for {len(raw.slice_indices)} slices")
        object.__setattr__(raw, "geometry", geometry)
    object.__setattr__(raw, "notes", tuple(str(note) for note in raw.notes))


def _check_readouts(raw: RawData, kspace: np.ndarray) -> None:
    """InputError for a slice whose k-space is zero everywhere, and for two readouts with the
    same (slice, inversion, repetition, spoke): a mislabelled single-shot TR would pass for
    multi-inversion data (readouts of different TRs averaged as one spoke); repeats of a
    readout belong in idx.average (averaged on reading)."""
    indices = np.unique(raw.slice)
    several = f" of slice {{}}" if len(indices) > 1 else ""
    empty = [int(index) for index in indices if not np.any(kspace[raw.slice == index])]
    if empty:
        raise InputError(f"the k-space data{several.format(', '.join(map(str, empty)))} are zero "
                         "everywhere: there is no signal to reconstruct")
    keys = np.stack([raw.slice, raw.inversion, raw.repetition, raw.spoke])
    unique, counts = np.unique(keys, axis=1, return_counts=True)
    if np.any(counts > 1):
        first = int(np.argmax(counts > 1))
        slice_, inversion, tr, spoke = (int(v) for v in unique[:, first])
        raise InputError(f"TR {tr} (idx.repetition) has {counts[first]} readouts of spoke {spoke} "
                         f"(idx.kspace_encode_step_1) in inversion {inversion} (idx.set)"
                         f"{several.format(slice_)}; each readout needs its own indices "
                         "(repeats belong in idx.average)")


def readout_oversampling(length: int, nx: int) -> int | None:
    """The factor m of Cartesian readouts of `length` samples for nx pixels that blochmap
    reads: 1 (length nx) or an even m (length m·nx, cropped by
    :func:`without_readout_oversampling`); None for any other length."""
    if length == nx:
        return 1
    return length // nx if length % nx == 0 and (length // nx) % 2 == 0 else None


def run_ends(sampled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first and of the last True of each row of `sampled` (n, length)."""
    return (np.argmax(sampled, axis=1),
            sampled.shape[1] - 1 - np.argmax(sampled[:, ::-1], axis=1))


def _checked_sampled(raw: RawData, kspace: np.ndarray) -> np.ndarray | None:
    """`raw.sampled` as a bool array, validated: Cartesian readouts only, one row per
    readout and one column per sample, each row one run of samples through the readout's
    k = 0 (sample n_samples // 2)."""
    if raw.sampled is None:
        return None
    if raw.protocol.trajectory_kind != "cartesian":
        raise InputError("the measured-samples mask is for Cartesian readouts (a radial "
                         "readout's trajectory lists the samples it has)")
    sampled = np.asarray(raw.sampled)
    if sampled.dtype != bool or sampled.shape != (kspace.shape[0], kspace.shape[2]):
        raise InputError(f"the measured-samples mask must be bool of shape "
                         f"{(kspace.shape[0], kspace.shape[2])}, got {sampled.dtype} "
                         f"{sampled.shape}")
    first, last = run_ends(sampled)
    centre = sampled.shape[1] // 2
    runs = sampled.sum(axis=1) == last - first + 1
    bad = np.flatnonzero(~sampled[:, centre] | ~runs | ~(sampled[:, 0] | sampled[:, -1]))
    if bad.size:
        raise InputError(f"readout {bad[0]}: its measured samples are not one run through "
                         f"k = 0 (sample {centre}) to one end of the readout")
    return sampled


EDGE_GUARD = 1.0
"""[cycles per FOV] Samples this close to the missing side of an asymmetric echo are left out
after the oversampling crop (:func:`sampled_after_crop`)."""


def sampled_after_crop(sampled: np.ndarray, nx: int) -> np.ndarray:
    """The measured-samples mask (n, L) of oversampled Cartesian readouts as a mask (n, nx)
    of the samples :func:`without_readout_oversampling` gives: those within each readout's
    measured k_x range, less :data:`EDGE_GUARD` on a side where the echo stops short of the
    readout's edge.  The crop interpolates across the gap's zeros there: on an analytic
    object (boxes along x, 2× oversampled, 25 % or 37.5 % of the readout missing) the sample at
    the gap's edge came out 11–73 % off, the next ones within 2–7 % of their magnitude
    (≤ 0.5 % of the readout's largest sample), the rest as for a full echo."""
    from blochmap.solver.fourier import kspace_coordinates  # finufft only when needed

    length = sampled.shape[1]
    inputs = kspace_coordinates(length) * (nx / length)  # k_x [cycles per FOV]
    outputs = kspace_coordinates(nx)
    first, last = run_ends(sampled)
    low = np.where(first > 0, inputs[first] + EDGE_GUARD, -np.inf)
    high = np.where(last < length - 1, inputs[last] - EDGE_GUARD, np.inf)
    return (outputs[None, :] >= low[:, None] - 1e-9) & (outputs[None, :] <= high[:, None] + 1e-9)


def without_readout_oversampling(kspace: np.ndarray, nx: int) -> np.ndarray:
    """Cartesian readouts of L = k·nx samples (k even: a scanner's 2× oversampled readout) at
    nx samples: the samples at k_x = (s − L/2)/(k·FOV) are the centred DFT of the image on k
    times the FOV, whose central nx pixels are the image (pixel centres (i − nx/2)·FOV/nx), and
    their centred DFT gives the samples at k_x = (s − ⌊nx/2⌋)/FOV (the image outside the FOV is
    dropped, as a scanner's reconstruction does).  For odd nx the pixel centres lie half a pixel
    off the oversampled image's grid: the image is taken there (a phase of the samples), so that
    an image on those centres comes back exactly, as for even nx."""
    from blochmap.solver.fourier import kspace_coordinates  # finufft only when needed

    length = kspace.shape[-1]
    shift = nx // 2 - nx / 2  # [px] the pixel centres against the FFT grid: 0 or −1/2
    inputs = kspace_coordinates(length) * (nx / length)  # k_x [cycles per FOV]
    outputs = kspace_coordinates(nx)
    image = np.fft.fftshift(np.fft.ifft(np.fft.ifftshift(
        kspace * np.exp(2j * np.pi * shift * inputs / nx), -1), axis=-1), -1)
    start = length // 2 - nx // 2
    cropped = image[..., start:start + nx]
    samples = np.fft.fftshift(np.fft.fft(np.fft.ifftshift(cropped, -1), axis=-1), -1)
    return (samples * np.exp(-2j * np.pi * shift * outputs / nx)).astype(np.complex64)


def _checked_covariance(covariance: Any, n_coils: int) -> np.ndarray | None:
    """A validated Hermitian noise covariance with a positive diagonal, or None."""
    if covariance is None:
        return None
    values = readonly(finite_array(covariance, np.complex128, "noise covariance"))
    if values.shape != (n_coils, n_coils):
        raise InputError(f"the noise covariance has shape {values.shape}, expected ({n_coils}, {n_coils}) "
                         "for the coils of the data")
    silent = np.flatnonzero(values.diagonal().real <= 0)
    if silent.size:
        raise InputError(f"the noise scans of coil {', '.join(map(str, silent.tolist()))} "
                         f"(counted from 0) hold no noise (a dead or disconnected channel?); "
                         "the noise covariance needs a positive variance for every coil")
    if not np.allclose(values, values.conj().T, rtol=1e-6, atol=0):
        raise InputError("the noise covariance must be Hermitian")
    return values


def _checked_trajectory(raw: RawData) -> np.ndarray | None:
    """The validated trajectory of `raw` (None for Cartesian data)."""
    ny, nx = raw.image_shape
    if raw.protocol.trajectory_kind == "cartesian":
        if raw.trajectory is not None:
            raise InputError("Cartesian data must not carry a trajectory (radial data need the "
                             "trajectory kind 'radial')")
        if raw.spoke.max() >= ny:
            raise InputError(f"phase-encode line {raw.spoke.max()} lies outside the {ny} image rows")
        return None
    if raw.trajectory is None:
        raise InputError("radial data needs a trajectory")
    trajectory = readonly(finite_array(raw.trajectory, np.float32, "trajectory"))
    expected = (raw.kspace.shape[0], raw.kspace.shape[2], 2)
    if trajectory.shape != expected:
        raise InputError(f"trajectory has shape {trajectory.shape}, expected {expected} "
                         "(acquisitions, samples, kx/ky)")
    reach = float(np.abs(trajectory).max())
    reaches = [float(np.abs(trajectory[..., axis]).max()) for axis in (0, 1)]
    hint = _unit_hint(reaches[0], nx, raw.fov[1] if raw.fov else None)
    if 0 < reach <= NORMALISED_TRAJECTORY_REACH and min(ny, nx) >= 4:
        raise InputError(f"the trajectory reaches only |k| = {reach:g}; blochmap needs cycles per "
                         f"FOV{hint or f' (normalised to [-0.5, 0.5]? multiply by the matrix size, {nx} x {ny})'}")
    short = all(r < size * SHORT_TRAJECTORY_FRACTION for r, size in zip(reaches, (nx, ny)))
    if min(ny, nx) >= 8 and max(reaches) > 0 and short:
        raise InputError(f"the trajectory reaches only |k| = {max(reaches):g} cycles/FOV for an "
                         f"image of {nx} x {ny} pixels (a radial spoke reaches +/-{nx / 2:g}): "
                         f"blochmap needs cycles per FOV"
                         f"{hint or ' (is it normalised to [-1, 1], or in radians?)'}")
    for axis, (name, size) in enumerate((("kx", nx), ("ky", ny))):
        if reaches[axis] > size / 2 * TRAJECTORY_MARGIN:
            raise InputError(f"trajectory {name} reaches {reaches[axis]:g} cycles/FOV, beyond "
                             f"+/-{size / 2:g} for an image {size} pixels wide (is it in cycles "
                             f"per FOV?){_unit_hint(reaches[axis], size, raw.fov[1 - axis])}")
    return trajectory


def _unit_hint(reach: float, size: int, fov: float | None) -> str:
    """'; …' naming the units in which a radial trajectory reaching ``reach`` along an axis of
    ``size`` pixels over ``fov`` [m] would reach ±size/2 cycles per FOV, and the factor that
    converts it (within 5 %); '' when none fits."""
    if not reach > 0:
        return ""
    factor = (size / 2) / reach  # what the trajectory must be multiplied by
    units = [(size, "normalised to [-0.5, 0.5]", f"multiply by the matrix size, {size}"),
             (size / 2, "normalised to [-1, 1]", f"multiply by {size / 2:g}"),
             (size / (2 * math.pi), "in radians, [-π, π]", f"multiply by {size}/(2π)")]
    if fov:
        millimetres = 1e3 * fov
        units += [(millimetres, "in cycles per mm", f"multiply by the FOV in mm, {millimetres:g}"),
                  (fov, "in cycles per metre", f"multiply by the FOV in metres, {fov:g}"),
                  (millimetres / (2 * math.pi), "in rad/mm", f"multiply by {millimetres:g}/(2π)"),
                  (fov / (2 * math.pi), "in rad/m", f"multiply by {fov:g}/(2π)")]
    ratio = 1 / factor
    if 1.5 <= ratio <= 8.5 and abs(ratio - round(ratio)) < 0.05 * ratio:
        units.append((1 / round(ratio), f"in cycles per the FOV of a {round(ratio)}× oversampled "
                      f"readout (ISMRMRD encodedSpace)", f"divide it by {round(ratio)}"))
    fits = [f"{what} ({how})" for scale, what, how in units if abs(factor / scale - 1) < 0.05]
    return f"; it looks {' or '.join(fits)}" if fits else ""


# --- small validation helpers -------------------------------------------------------------


@contextlib.contextmanager
def naming(where: str) -> Iterator[None]:
    """Prefix InputErrors raised inside with `where` (a file name), unless they name it."""
    try:
        yield
    except InputError as error:
        if str(error).startswith(f"{where}:"):
            raise
        raise InputError(f"{where}: {error}") from None


def finite_number(value: Any, name: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise InputError(f"{name} must be finite, got {value!r}")
    return float(value)


def whole_number(value: Any, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be a whole number, got {value!r}")
    return int(value)


def readonly(array: np.ndarray) -> np.ndarray:
    """A read-only view of `array` (the array itself keeps its flags)."""
    view = array.view()
    view.flags.writeable = False
    return view


def finite_array(values: Any, dtype: type, name: str) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype.kind not in "biufc" or (array.dtype.kind == "c" and np.dtype(dtype).kind != "c"):
        raise InputError(f"{name} has data type {array.dtype}, expected {np.dtype(dtype)}")
    array = array.astype(dtype, copy=False)
    if not np.isfinite(array).all():
        first = np.argwhere(~np.isfinite(array))[0]
        raise InputError(f"{name} contains NaN or infinite values (first at index {tuple(first.tolist())})")
    return array


def index_array(values: Any, name: str, length: int) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype.kind not in "iu":
        raise InputError(f"{name} indices must be integers, got data type {array.dtype}")
    if array.shape != (length,):
        raise InputError(f"{name} has shape {array.shape}, expected ({length},), one per acquisition")
    if array.min() < 0:
        raise InputError(f"{name} indices must not be negative, got {array.min()}")
    return readonly(array.astype(np.int64, copy=False))


def checked_image_shape(shape: Any) -> tuple[int, int]:
    values = tuple(np.atleast_1d(np.asarray(shape)).tolist())
    if len(values) != 2 or not all(isinstance(v, int) for v in values):
        raise InputError(f"image size must be two whole numbers (ny, nx), got {shape!r}")
    if not all(MIN_IMAGE_SIZE <= v <= MAX_IMAGE_SIZE for v in values):
        raise InputError(f"image size ny={values[0]}, nx={values[1]} is outside "
                         f"{MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} pixels per edge")
    return values


def _shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters for a message."""
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    return text if len(text) <= limit else text[:limit - 1] + "…"


#: the largest field of view accepted [m]: larger ones are lengths in other units (mm)
MAX_FOV_M = 2.0
#: the smallest field of view accepted [m]: smaller ones are metres written where millimetres
#: were expected (an ISMRMRD fieldOfView_mm of 0.2 gave NIfTI voxels of 6 µm without a word)
MIN_FOV_M = 1e-3


def checked_fov(fov: Any) -> tuple[float, float]:
    entries = list(fov) if isinstance(fov, (list, tuple, np.ndarray)) else [fov]
    if not all(isinstance(v, (int, float, np.integer, np.floating))
               and not isinstance(v, (bool, np.bool_)) for v in entries):  # "0.2", true, [[…]]
        raise InputError(f"field of view must be two positive lengths (fov_y, fov_x) in m, "
                         f"got {_shown(fov)}")
    values = tuple(float(v) for v in entries)
    if len(values) != 2 or not all(math.isfinite(v) and v > 0 for v in values):
        raise InputError(f"field of view must be two positive lengths (fov_y, fov_x) in m, got {fov!r}")
    if max(values) > MAX_FOV_M:
        raise InputError(f"field of view ({values[0]:g}, {values[1]:g}) m exceeds {MAX_FOV_M:g} m; "
                         f"is it in millimetres ({values[0] / 1000:g}, {values[1] / 1000:g} m)?")
    if min(values) < MIN_FOV_M:
        raise InputError(f"field of view ({values[0]:g}, {values[1]:g}) m is below "
                         f"{MIN_FOV_M * 1e3:g} mm; were metres written where millimetres were "
                         f"expected ({values[0] * 1000:g}, {values[1] * 1000:g} m; ISMRMRD's "
                         f"fieldOfView_mm is in mm)?")
    return values


def assemble_raw(source: str, protocol_values: Mapping[str, Any], **arrays: Any) -> RawData:
    """RawData from a reader's arrays and Protocol keyword values; errors name `source`."""
    with naming(source):
        repetition = np.asarray(arrays["repetition"])
        if repetition.size == 0:
            raise InputError("there are no acquisitions")
        protocol = Protocol(n_repetitions=int(repetition.max()) + 1, **protocol_values)
        return RawData(protocol=protocol, source=source, **arrays)


# --- protocol tables ------------------------------------------------------------------------


BART_LAYOUT_KEYS = ("image_size", "fov_m", "kspace", "trajectory", "spoke_dimension")
"""Keys of a BART description (or of the protocol file read with a BART trajectory) that
describe the files' layout, not the protocol (service/io/bart.py)."""


@dataclass(frozen=True)
class ProtocolTable:
    """Protocol values given by the user (keys of :data:`PROTOCOL_KEYS`) and where from."""

    values: Mapping[str, Any] = field(default_factory=dict)
    where: str = "protocol"
    """Named in error messages: the TOML file, or the watch table."""

    def __post_init__(self):
        object.__setattr__(self, "values", canonical_choices(self.values))
        unknown = sorted(set(self.values) - set(PROTOCOL_KEYS))
        layout = [key for key in BART_LAYOUT_KEYS if key in unknown]
        if layout and len(layout) == len(unknown):
            raise InputError(f"{self.where}: {', '.join(layout)} describe BART files' layout, "
                             "not the protocol: read without --traj, BART data take their "
                             "layout from the description beside them (k.toml beside k.cfl), "
                             "which a --protocol file only overrides in protocol keys; give "
                             "--traj TRAJ to read the data with this file instead")
        if unknown:
            raise InputError(f"{self.where}: unknown protocol key(s) {', '.join(unknown)} "
                             f"(known: {', '.join(PROTOCOL_KEYS)})")
        angles = self.values.get("flip_angles_deg")
        if angles is not None and (not isinstance(angles, (list, tuple)) or not angles):
            raise InputError(f"{self.where}: flip_angles_deg must be a list of numbers [deg], one per TR")
        for key, value in self.values.items():
            problem = protocol_value_problem(key, value)
            if problem:
                raise InputError(f"{self.where}: protocol {key} {problem}, got {_brief(key, value)}")


#: list entries shown in full in an error message (:func:`_brief`)
BRIEF_ENTRIES = 8


def _brief(key: str, value: Any) -> str:
    """``repr(value)`` for a message, a list longer than :data:`BRIEF_ENTRIES` cut short so
    the message stays one readable line (a per-TR flip-angle list has hundreds of values):
    for ``flip_angles_deg`` its length, how many entries are wrong and the first of them;
    for another key its first entries and its length."""
    if not isinstance(value, (list, tuple)) or len(value) <= BRIEF_ENTRIES:
        return repr(value)
    if key != "flip_angles_deg":
        return f"[{', '.join(map(repr, value[:3]))}, …] ({len(value)} values)"
    bad = [i for i, number in enumerate(value) if protocol_value_problem("flip_angle_deg", number)]
    if not bad:
        return f"{len(value)} values"
    return (f"{len(value)} values, {len(bad)} of them wrong, the first {value[bad[0]]!r} at "
            f"index {bad[0]}")


PROTOCOL_CHOICES = {"inversion": INVERSION_KINDS, "sequence_type": SEQUENCE_TYPES,
                    "receiver_phase": RECEIVER_PHASES}
"""Protocol keys whose value is a name, and the names allowed."""


def canonical_choices(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with every name of :data:`PROTOCOL_CHOICES` in its documented spelling when it
    differs only in case ('RF' → 'rf', 'ir-bssfp' → 'IR-bSSFP'); other values unchanged."""
    spelled = dict(values)
    for key, choices in PROTOCOL_CHOICES.items():
        value = spelled.get(key)
        if isinstance(value, str):
            spelled[key] = next((choice for choice in choices
                                 if choice.casefold() == value.strip().casefold()), value)
    return spelled


def protocol_value_problem(key: str, value: Any) -> str:
    """Why one protocol-table value cannot be right on its own ("" when it can be); what needs
    the whole protocol (TE < TR, one flip angle per TR, …) is checked by :class:`Protocol`."""
    if key == "seq_file":
        return "" if isinstance(value, str) and value else "must be the name of a sequence file"
    if key in PROTOCOL_CHOICES:
        choices = PROTOCOL_CHOICES[key]
        return "" if value in choices else f"must be one of {', '.join(map(repr, choices))}"
    numbers = value if key == "flip_angles_deg" else [value]
    if not all(isinstance(number, (int, float)) and not isinstance(number, bool)
               and math.isfinite(number) for number in numbers):
        return "must be a list of numbers" if key == "flip_angles_deg" else "must be a number"
    if key in ("flip_angle_deg", "flip_angles_deg"):
        return "" if all(0 < angle < 180 for angle in numbers) else \
            "must lie between 0 and 180 degrees (exclusive)"
    if key == "rf_window":
        return "" if 0 <= value <= 1 else "must lie in [0, 1]"
    if key == "ti_s":
        return "" if value >= 0 else "must be >= 0"
    return "" if value > 0 else "must be positive"


def read_text(path: str | os.PathLike, what: str) -> str:
    """The UTF-8 text of a file (a byte-order mark, as editors on Windows write, dropped); a
    missing, unreadable or non-UTF-8 file is one InputError line naming it."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a {what}")
    if not path.is_file():
        if path.exists():  # a pipe (bash's <(…)) or a device: read once, it could hang a second read
            raise InputError(f"{path}: is not a regular file (a pipe or device); give the "
                             f"{what} as a file")
        raise InputError(f"{path}: no such {what}")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except OSError as error:
        raise InputError(f"{path}: cannot read the {what} ({error.strerror})") from None
    except UnicodeDecodeError as error:
        raise InputError(f"{path}: the {what} is not UTF-8 text (byte "
                         f"{error.object[error.start]:#04x} at offset {error.start})") from None


def read_toml(path: str | os.PathLike, what: str = "TOML file") -> dict[str, Any]:
    """A TOML document; an unreadable or invalid file is one InputError line naming it."""
    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"{path}: is not valid TOML ({str(error).splitlines()[0]})") from None
    except RecursionError:
        raise InputError(f"{path}: {NESTED_TOO_DEEP}") from None


#: why a document of arrays in arrays in … (thousands deep) is refused: Python's parsers recurse
NESTED_TOO_DEEP = "nests arrays or tables too deeply to be read (a few levels are enough)"


def read_sequence_file(path: str | os.PathLike):
    """The sequence of a TOML or JSON sequence file (``blochmap simulate --seq-file``; format:
    blochmap.solver.protocols.from_dict, docs/physics.md); any problem is one InputError line
    naming the file.  The suffix (.toml or .json, any case) names the format; UTF-8 text, a
    byte-order mark allowed; a key given twice is refused (TOML and JSON alike)."""
    path = Path(path)
    kind = {".toml": "TOML", ".json": "JSON"}.get(path.suffix.lower())
    if kind is None and path.is_file():
        raise InputError(f"{path}: a sequence file is TOML (.toml) or JSON (.json), not "
                         f"{path.suffix or 'a name without suffix'}")
    text = read_text(path, "sequence file")

    def unique_keys(pairs):
        keys = [key for key, _ in pairs]
        twice = sorted({key for key in keys if keys.count(key) > 1})
        if twice:
            raise ValueError(f"key {', '.join(map(repr, twice))} given twice")
        return dict(pairs)

    try:
        document = (tomllib.loads(text) if kind == "TOML"
                    else json.loads(text, object_pairs_hook=unique_keys))
    except ValueError as error:  # TOMLDecodeError and JSONDecodeError are ValueErrors
        raise InputError(f"{path}: is not valid {kind} ({str(error).splitlines()[0]})") from None
    except RecursionError:
        raise InputError(f"{path}: {NESTED_TOO_DEEP}") from None
    try:
        return protocols.from_document(document)
    except SequenceError as error:
        raise InputError(f"{path}: {error}") from None
    except RecursionError:
        raise InputError(f"{path}: {NESTED_TOO_DEEP}") from None


def read_protocol(source: str | os.PathLike | Mapping[str, Any] | ProtocolTable | None) -> ProtocolTable | None:
    """A :class:`ProtocolTable` from a TOML file (top level or a ``[protocol]`` table), a dict
    or a ProtocolTable; None stays None."""
    if source is None or isinstance(source, ProtocolTable):
        return source
    if isinstance(source, Mapping):
        return ProtocolTable(dict(source))
    document = read_toml(source, "protocol file")
    table = document.get("protocol", document)
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: [protocol] must be a table")
    table = ProtocolTable(dict(table), str(source))
    if table.values.get("seq_file"):  # relative to the protocol file
        path = Path(source).parent / table.values["seq_file"]
        table = ProtocolTable({**table.values, "seq_file": str(path)}, str(source))
    return table


@dataclasses.dataclass(frozen=True)
class SeveralValues:
    """A header parameter given with several different values (an ISMRMRD sequenceParameters
    list of TRs, say) where blochmap needs one: refused by :func:`protocol_fields` unless the
    user's table gives the value."""

    name: str
    """The parameter as the file names it (TR)."""
    values: tuple[float, ...]
    """Its values, in the file's unit."""
    unit: str
    """That unit (ms)."""

    def __repr__(self) -> str:
        shown = ", ".join(f"{value:.7g}" for value in self.values[:4])
        return f"{len(self.values)} {self.name} values ({shown}{' …' if len(self.values) > 4 else ''} {self.unit})"


def protocol_fields(found: Mapping[str, Any], given: ProtocolTable | None, source: str) -> dict[str, Any]:
    """Protocol keyword values (SI) from what a file holds (`found`, protocol-table keys) with
    the user's table `given` on top; one InputError names every required value still missing.

    A flip angle given in the table replaces a per-TR train from the header, and a train given
    in the table defines the flip angle.
    """
    found = canonical_choices(found)
    if given is not None and given.values.get("seq_file"):
        return sequence_file_fields(found, given)
    if found.get("seq_file"):  # named by the file itself: relative to its folder
        path = Path(source).parent / str(found["seq_file"])
        where = (f"{source} (its seq_file {path})" if given is None
                 else f"{given.where} with the seq_file {path} that {source} names")
        return sequence_file_fields(found, ProtocolTable({**(given.values if given else {}),
                                                          "seq_file": str(path)}, where))
    values = dict(found)
    if given is not None:
        if "flip_angle_deg" in given.values and "flip_angles_deg" not in given.values:
            values.pop("flip_angles_deg", None)
        if "flip_angles_deg" in given.values and "flip_angle_deg" not in given.values:
            values["flip_angle_deg"] = given.values["flip_angles_deg"][0]
        values.update(given.values)
    elif values.get("flip_angles_deg") and "flip_angle_deg" not in values:
        values["flip_angle_deg"] = values["flip_angles_deg"][0]
    several = [(key, value) for key, value in values.items() if isinstance(value, SeveralValues)]
    if several:
        key, value = several[0]
        raise InputError(f"{source}: the header gives {value!r}; blochmap needs one: give "
                         f"{key} in a --protocol table")
    missing = [key for key in REQUIRED_PROTOCOL_KEYS if values.get(key) is None]
    kind = values.get("sequence_type")
    if missing and kind is not None and kind not in SEQUENCE_TYPES:  # a vendor's name
        missing.append(f"sequence_type (the header's {kind!r} is none of "
                       f"{', '.join(SEQUENCE_TYPES)})")
    if missing:
        where = f" (with {given.where})" if given is not None else ""
        raise InputError(f"{source}{where}: the protocol lacks {', '.join(missing)}; give "
                         f"{'them' if len(missing) > 1 else 'it'} in a --protocol TOML file "
                         "(keys: docs/formats.md, \"Protocol files\")")
    merged = {**PROTOCOL_DEFAULTS, **{key: value for key, value in values.items() if value is not None}}
    fields = {PROTOCOL_KEYS[key]: value for key, value in merged.items() if key in PROTOCOL_KEYS}
    if fields.get("flip_angles_deg") is not None:
        fields["flip_angles_deg"] = tuple(fields["flip_angles_deg"])
    return fields


def override_notes(found: Mapping[str, Any], given: ProtocolTable | None,
                   what: str = "the file's") -> tuple[str, ...]:
    """One note per value of the user's table ``given`` that replaces a different value the
    file holds (``found``): a header TR of 4.5 ms under a protocol's tr_s of 6 ms gave T1 and
    T2 +33 % with converged = true and nothing in the log."""
    if given is None:
        return ()
    notes = []
    train = found.get("flip_angles_deg")
    replaced_train = bool(train) and "flip_angle_deg" in given.values \
        and "flip_angles_deg" not in given.values
    angle = given.values.get("flip_angle_deg")
    if replaced_train and not (isinstance(angle, (int, float)) and all(
            math.isclose(float(old), float(angle), rel_tol=1e-6) for old in train)):
        notes.append(f"{given.where}'s flip_angle_deg {given.values['flip_angle_deg']!r} "
                     f"replaces {what} train of {len(train)} flip angles "
                     f"({', '.join(f'{angle:g}' for angle in train[:3])}{' …' if len(train) > 3 else ''} deg)")
    for key, value in given.values.items():
        if key == "flip_angle_deg" and replaced_train:
            continue  # said above, or the train was that angle throughout
        old = found.get(key)
        if old is None or key == "seq_file" or (key in PROTOCOL_CHOICES
                                                and old not in PROTOCOL_CHOICES[key]):
            continue  # a vendor's name (TrueFISP) is no value of ours to replace
        if isinstance(old, SeveralValues):
            differs = True
        elif isinstance(value, (int, float)) and isinstance(old, (int, float)):
            differs = not math.isclose(float(value), float(old), rel_tol=1e-6, abs_tol=1e-12)
        else:
            differs = (tuple(value) if isinstance(value, (list, tuple)) else value) != \
                (tuple(old) if isinstance(old, (list, tuple)) else old)
        if differs:
            notes.append(f"{given.where}'s {key} {_brief(key, value)} replaces {what} "
                         f"{_brief(key, old)}")
    return tuple(notes)


def sequence_file_fields(found: Mapping[str, Any], given: ProtocolTable) -> dict[str, Any]:
    """Protocol keyword values for the sequence file ``seq_file`` of `given`: the sequence and
    its summary (:func:`sequence_summary`) replace what the header says about the sequence;
    ``inversion`` and ``receiver_phase`` come from the table, else the header, else the
    defaults.  A table that also sets a key the sequence defines is refused in one line."""
    clashing = [key for key in SEQUENCE_FILE_DEFINES if key in given.values]
    if clashing:
        raise InputError(f"{given.where}: seq_file defines the sequence; remove "
                         f"{', '.join(clashing)} from the protocol")
    sequence = read_sequence_file(given.values["seq_file"])
    values = {**PROTOCOL_DEFAULTS, **{k: v for k, v in found.items() if v is not None},
              **given.values}
    fields = {PROTOCOL_KEYS[key]: values[key] for key in ("inversion", "receiver_phase")}
    return {**fields, **sequence_summary(sequence), "seq_file": str(given.values["seq_file"]),
            "sequence": sequence}
