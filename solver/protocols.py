"""Builders for the sequences of the thesis (times [s], angles [rad]) and sequence files.

Timing convention of IR-bSSFP (thesis/BART): ideal inversion at t = 0; the α/2 preparation
pulse (phase π) occupies [0, Trf]; the first TR starts at TR/2; every TR starts with its pulse on
[0, Trf] with phases 0, π, 0, …; the readout is at TE counted from the TR start.
"""
from __future__ import annotations

import difflib
import math

import numpy as np

from blochmap.solver.parameters import Param
from blochmap.solver.pulses import DEFAULT_BWTP, DEFAULT_WINDOW, SHAPES, PulseShape
from blochmap.solver.sequence import (FreePrecession, Inversion, Readout, RFPulse, Sequence,
                             SequenceError, Spoiler)


def _check_tr_te(tr: float, te: float, pulse: PulseShape) -> None:
    if not np.isfinite(tr) or tr <= 0:
        raise SequenceError(f"TR must be positive, got {tr} s")
    if not np.isfinite(te) or te < 0:
        raise SequenceError(f"TE must be >= 0, got {te} s")
    if te > tr:
        raise SequenceError(f"TE ({te} s) is longer than TR ({tr} s)")
    if pulse.duration > tr:
        raise SequenceError(f"the RF pulse ({pulse.duration} s) is longer than TR ({tr} s)")
    if pulse.duration > te:
        raise SequenceError(f"TE ({te} s) falls inside the RF pulse ({pulse.duration} s); "
                            "TE is counted from the start of the TR")


def _interval(time: float) -> list:
    return [FreePrecession(time)] if time > 0 else []


def repetition(tr: float, te: float, flip_angle: float, phase: float, pulse: PulseShape,
               spoil: bool = False) -> list:
    """One TR: pulse on [0, Trf], readout at TE, free precession to TR (optional spoiling)."""
    _check_tr_te(tr, te, pulse)
    blocks = [RFPulse(flip_angle, phase, pulse), *_interval(te - pulse.duration), Readout(),
              *_interval(tr - te)]
    return blocks + ([Spoiler()] if spoil else [])


def pulse_train(tr: float, te: float, flip_angles, phases, pulse: PulseShape,
                spoil: bool = False) -> list:
    """Per-TR flip angles [rad] and phases [rad] (variable flip-angle trains)."""
    flip_angles = np.atleast_1d(np.asarray(flip_angles, dtype=float))
    phases = np.broadcast_to(np.asarray(phases, dtype=float), flip_angles.shape)
    blocks = []
    for flip, phase in zip(flip_angles, phases):
        blocks += repetition(tr, te, float(flip), float(phase), pulse, spoil)
    return blocks


PHASE_RESOLUTION = 1e-12  #: RF phases [rad] are snapped to this grid so equal phases hash equal


def _alternating(n: int, increment: float = np.pi) -> np.ndarray:
    """Phases n·increment modulo 2π [rad], snapped so that repeated phases are identical."""
    phases = np.mod(np.arange(n) * increment, 2 * np.pi)
    phases = np.round(phases / PHASE_RESOLUTION) * PHASE_RESOLUTION
    return np.where(np.isclose(phases, 2 * np.pi, rtol=0, atol=1e-9), 0.0, phases)


def _preparation(tr: float, flip_angle: float, pulse: PulseShape) -> list:
    """α/2 pulse with phase π on [0, Trf], free precession until TR/2."""
    if pulse.duration > tr / 2:
        raise SequenceError(f"the RF pulse ({pulse.duration} s) does not fit into the TR/2 "
                            f"preparation interval ({tr / 2} s)")
    return [RFPulse(flip_angle / 2, np.pi, pulse), *_interval(tr / 2 - pulse.duration)]


def _meta(**values) -> tuple:
    return tuple(sorted(values.items()))


DEGREE_DIGITS = 12
"""Significant digits of the flip angles [deg] a sequence's metadata records: the value the
user gave in degrees survives the round trip through radians (6°, not 6.000000000000001°)."""


def _degrees(flip_angles):
    """Flip angle(s) [rad] → degrees for the metadata: a float, or a tuple for a train."""
    values = [float(f"{angle:.{DEGREE_DIGITS}g}") for angle in np.degrees(np.ravel(flip_angles))]
    return values[0] if np.ndim(flip_angles) == 0 else tuple(values)


def bssfp(tr, te, flip_angle, n_repetitions, pulse=PulseShape(), phase_increment=np.pi,
          preparation=True, inversion=None) -> Sequence:
    """(Inversion-prepared) balanced SSFP with an α/2–TR/2 preparation and phase cycling.

    ``flip_angle`` [rad] is one value or one per TR (a variable flip-angle train, which makes
    B1 identifiable); the preparation pulse is half the first TR's flip angle.
    """
    _check_count(n_repetitions)
    _check_tr_te(tr, te, pulse)
    if np.ndim(flip_angle) and np.shape(flip_angle) != (n_repetitions,):
        raise SequenceError(f"{np.size(flip_angle)} flip angles for {n_repetitions} TRs")
    flip_angles = np.broadcast_to(np.asarray(flip_angle, dtype=float), (n_repetitions,))
    blocks = [] if inversion is None else [inversion]
    if preparation:
        blocks += _preparation(tr, float(flip_angles[0]), pulse)
    blocks += pulse_train(tr, te, flip_angles, _alternating(n_repetitions, phase_increment), pulse)
    name = "ir-bssfp" if inversion is not None else "bssfp"
    angle = _degrees(flip_angles[0] if np.ndim(flip_angle) == 0 else flip_angles)
    return Sequence(tuple(blocks), name, _meta(tr_s=tr, te_s=te, flip_angle_deg=angle,
        rf_duration_s=pulse.duration, bwtp=pulse.bwtp, rf_window=pulse.window,
        rf_shape=pulse.kind, repetitions=n_repetitions, phase_increment_rad=phase_increment))


def ir_bssfp(tr, te, flip_angle, n_repetitions, pulse=PulseShape(), inversion=None) -> Sequence:
    """The thesis's inversion-prepared bSSFP (ideal inversion by default)."""
    return bssfp(tr, te, flip_angle, n_repetitions, pulse,
                 inversion=Inversion() if inversion is None else inversion)


def phase_cycled_bssfp(tr, te, flip_angle, n_repetitions, pulse=PulseShape(),
                       increments=(np.pi, 0.0, np.pi / 2, 3 * np.pi / 2),
                       recovery=10.0) -> Sequence:
    """bSSFP trains with several RF phase increments [rad], separated by ``recovery`` [s]."""
    _check_time_positive("recovery", recovery)
    blocks = []
    for number, increment in enumerate(increments):
        if number:
            blocks += _interval(recovery)
        blocks += list(bssfp(tr, te, flip_angle, n_repetitions, pulse, increment).blocks)
    return Sequence(tuple(blocks), "phase-cycled-bssfp", _meta(
        tr_s=tr, te_s=te, flip_angle_deg=_degrees(flip_angle), repetitions=n_repetitions,
        rf_duration_s=pulse.duration, increments_rad=tuple(increments), recovery_s=recovery))


def flash(tr, te, flip_angle, n_repetitions, pulse=PulseShape(), inversion=None,
          inversion_time=0.0) -> Sequence:
    """FLASH with ideal spoiling after every TR; optionally inversion-prepared (IR-FLASH).

    Timing: (ideal inversion at t = 0, the first TR starts at the inversion time TI [s]); every
    TR starts with its pulse (RF phase 0) on [0, Trf], the readout is at TE from the TR start,
    the transverse magnetisation is destroyed at the end of every TR.  ``flip_angle`` [rad] is
    one value or one per TR.
    """
    _check_count(n_repetitions)
    if not inversion_time >= 0:
        raise SequenceError(f"the inversion time must be >= 0 s, got {inversion_time!r}")
    if np.ndim(flip_angle) and np.shape(flip_angle) != (n_repetitions,):
        raise SequenceError(f"{np.size(flip_angle)} flip angles for {n_repetitions} TRs")
    flip_angles = np.broadcast_to(np.asarray(flip_angle, dtype=float), (n_repetitions,))
    blocks = []
    if inversion is not None:
        blocks += [inversion, Spoiler(), *_interval(inversion_time)]
    blocks += pulse_train(tr, te, flip_angles, 0.0, pulse, spoil=True)
    angle = _degrees(flip_angle if np.ndim(flip_angle) == 0 else flip_angles)
    return Sequence(tuple(blocks), "ir-flash" if inversion is not None else "flash", _meta(
        tr_s=tr, te_s=te, flip_angle_deg=angle, repetitions=n_repetitions,
        rf_duration_s=pulse.duration, inversion_time_s=inversion_time))


def ir_flash(tr, te, flip_angle, n_repetitions, pulse=PulseShape(), inversion_time=0.0):
    """Inversion-recovery FLASH (ideal inversion, spoiling, TI delay, spoiled train)."""
    return flash(tr, te, flip_angle, n_repetitions, pulse, Inversion(), inversion_time)


SEQUENCE_TYPES = ("IR-bSSFP", "bSSFP", "IR-FLASH", "FLASH")
"""The ``sequence_type`` values of raw-data protocols (ISMRMRD, native, ``--protocol``)."""
ENCODED_RATES = {"IR-bSSFP": (Param.R1, Param.R2), "bSSFP": (Param.R1, Param.R2),
                 "IR-FLASH": (Param.R1,), "FLASH": (Param.R1,)}
"""The relaxation rates each sequence type encodes (besides M0, and B1 where the flip angles
vary): a spoiled gradient echo (FLASH) destroys the transverse magnetisation every TR, so T2
enters its signal only as the constant factor exp(−TE/T2), which M0 absorbs."""


def encoded_rates(sequence: Sequence) -> tuple:
    """The relaxation rates the readouts of ``sequence`` encode (besides M0, and B1 where the
    flip angles vary): (R1,) when the sequence is spoiled with one readout delay, else (R1, R2).

    Spoiled with one readout delay: every readout follows exactly one RF pulse since the last
    spoiler (or the start; an inversion counts as a pulse only when a pulse came before it since
    that spoiler, i.e. when it could refocus transverse magnetisation), no pulse follows a
    readout before a spoiler, and the time from that pulse's start to the readout is the same
    for every readout.  Then the transverse magnetisation never outlives its TR, Mz is a
    function of R1 alone (up to relaxation during the pulses), and T2 scales every readout by
    the same factor exp(−TE/T2), which M0 absorbs.  IR-FLASH and FLASH are spoiled; IR-bSSFP,
    bSSFP, multi-echo spin echo and multi-echo spoiled trains are not (:data:`ENCODED_RATES`).
    """
    since_spoiler, pulse_start, readout_pending, delays, t = 0, 0.0, False, [], 0.0
    for block in sequence.blocks:
        if isinstance(block, RFPulse) or (isinstance(block, Inversion) and since_spoiler):
            if readout_pending:
                return (Param.R1, Param.R2)
            since_spoiler, pulse_start = since_spoiler + 1, t
        elif isinstance(block, Readout):
            if since_spoiler != 1:
                return (Param.R1, Param.R2)
            delays.append(t - pulse_start)
            readout_pending = True
        elif isinstance(block, Spoiler):
            since_spoiler, readout_pending = 0, False
        t += block.duration()
    if np.ptp(delays) > DELAY_TOLERANCE:
        return (Param.R1, Param.R2)
    return (Param.R1,)


DELAY_TOLERANCE = 1e-9
"""Readout delays [s] closer than this count as one (:func:`encoded_rates`)."""


def named_sequence(sequence_type: str, tr, te, flip_angle, n_repetitions, pulse: PulseShape,
                   inversion_time: float = 0.0) -> Sequence:
    """The sequence of a raw-data protocol's ``sequence_type`` (:data:`SEQUENCE_TYPES`).

    IR-bSSFP and bSSFP: :func:`ir_bssfp` / :func:`bssfp` (α/2 – TR/2 preparation); IR-FLASH:
    :func:`ir_flash` with ``inversion_time`` TI [s]; FLASH: :func:`flash` from equilibrium.
    """
    if sequence_type == "IR-bSSFP":
        return ir_bssfp(tr, te, flip_angle, n_repetitions, pulse)
    if sequence_type == "bSSFP":
        return bssfp(tr, te, flip_angle, n_repetitions, pulse)
    if sequence_type == "IR-FLASH":
        return ir_flash(tr, te, flip_angle, n_repetitions, pulse, inversion_time)
    if sequence_type == "FLASH":
        return flash(tr, te, flip_angle, n_repetitions, pulse)
    raise SequenceError(f"unknown sequence type {sequence_type!r}; choose one of "
                        f"{', '.join(SEQUENCE_TYPES)}")


def multi_echo_spin_echo(echo_spacing, n_echoes, excitation=PulseShape("hard", 0.0),
                         refocusing=None) -> Sequence:
    """CPMG multi-echo spin echo: 90°(phase 0), 180°(phase π/2) pulses centred at ESP/2 + k·ESP
    after the excitation centre, readouts at k·ESP (k = 1 … n_echoes)."""
    _check_count(n_echoes)
    refocusing = excitation if refocusing is None else refocusing
    half = echo_spacing / 2
    lead = half - excitation.duration / 2 - refocusing.duration / 2
    gap = half - refocusing.duration / 2
    if lead < 0 or gap < 0:
        raise SequenceError(f"echo spacing {echo_spacing} s is too short for the pulses")
    blocks = [RFPulse(np.pi / 2, 0.0, excitation), *_interval(lead)]
    for _ in range(n_echoes):
        blocks += [RFPulse(np.pi, np.pi / 2, refocusing), *_interval(gap), Readout(),
                   *_interval(gap)]
    blocks = blocks[:-1] if isinstance(blocks[-1], FreePrecession) else blocks
    return Sequence(tuple(blocks), "multi-echo-se", _meta(echo_spacing_s=echo_spacing,
                                                          echoes=n_echoes))


LONGEST_BSSFP_TR = 0.05
"""Longest balanced-SSFP TR [s] the commands take without a warning (valid, but TRs are a few
ms: a longer one is likely milliseconds given as seconds; reconstruct, simulate, crb)."""

MAX_COUNT = 10 ** 6
"""Most repetitions (or echoes) of one sequence: 75 min of 4.5-ms TRs; the blocks of a
sequence are Python objects, so far more would fill the memory before any check of it."""


def _check_count(n) -> None:
    if int(n) != n or n < 1:
        raise SequenceError(f"the number of repetitions/echoes must be a positive integer, got {n}")
    if n > MAX_COUNT:
        raise SequenceError(f"the number of repetitions/echoes must be at most {MAX_COUNT}, "
                            f"got {n}")


def _check_time_positive(name, value) -> None:
    if not np.isfinite(value) or value <= 0:
        raise SequenceError(f"{name} must be positive, got {value} s")


BUILDERS = {"ir-bssfp": ir_bssfp, "bssfp": bssfp, "flash": flash, "ir-flash": ir_flash,
            "phase-cycled-bssfp": phase_cycled_bssfp}


# --- sequence files (TOML/JSON; docs/physics.md, "Sequence files") --------------------------

PULSE_FIELDS = ("rf_duration", "bwtp", "rf_window", "shape")
"""The RF pulse of a named sequence: ``rf_duration`` [s] is required; ``bwtp`` [1] defaults to
3.5 (the thesis's pulse; the sequence files of the docs before December 2026 relied on it),
``rf_window`` [1] to 0.46 (Hamming), ``shape`` to "sinc"."""
NAMED_FIELDS = ("type", "tr", "te", "flip_angle_deg", "repetitions", *PULSE_FIELDS)
"""A named sequence (BUILDERS): tr, te [s], flip_angle_deg [deg], repetitions and the pulse."""
ECHO_TRAIN_FIELDS = ("type", "echo_spacing", "echoes", *PULSE_FIELDS)
"""``type = "multi-echo-se"``: echo_spacing [s], echoes and the pulse (all pulses alike)."""
EXPLICIT_FIELDS = ("blocks", "name")
"""Explicit blocks (a non-empty list) and an optional name (default "custom")."""
BLOCK_FIELDS = {"inversion": ("type",),
                "pulse": ("type", "flip_angle_deg", "phase_deg", "duration", "bwtp", "window",
                          "shape"),
                "free": ("type", "time"), "readout": ("type",), "spoiler": ("type",)}
"""Fields of each block type: a pulse needs flip_angle_deg [deg] and duration [s]; bwtp [1]
defaults to 3.5, phase_deg [deg] to 0, window [1] to 0.46, shape to "sinc"; free needs
time [s]."""
PULSE_FIELD_HINTS = {
    "sequence": {"duration": " (a named sequence's name is 'rf_duration')",
                 "window": " (a named sequence's name is 'rf_window')"},
    "pulse block": {"rf_duration": " (a pulse block's name is 'duration')",
                    "rf_window": " (a pulse block's name is 'window')"}}
"""Named sequences spell the pulse fields rf_duration/rf_window, pulse blocks duration/window."""
SEQUENCE_KINDS = (*BUILDERS, "multi-echo-se")
DEFAULT_SHAPE = "sinc"
_REQUIRED = object()


def from_dict(spec: dict) -> Sequence:
    """A sequence from a mapping (TOML/JSON): either a named protocol or explicit blocks.

    Named: ``{"type": "ir-bssfp", "tr": 0.0045, "te": 0.00225, "flip_angle_deg": 45,
    "repetitions": 500, "rf_duration": 0.0009, "bwtp": 3.5, "shape": "sinc"}``.
    Explicit: ``{"blocks": [{"type": "inversion"}, {"type": "pulse", "flip_angle_deg": 22.5,
    "phase_deg": 180, "duration": 0.0009, "bwtp": 3.5}, {"type": "free", "time": 0.00135},
    {"type": "readout"}, {"type": "spoiler"}]}``.  Fields and defaults: :data:`NAMED_FIELDS`,
    :data:`ECHO_TRAIN_FIELDS`, :data:`BLOCK_FIELDS`; an unknown field, a missing required one,
    a value of the wrong kind (a boolean for a number, 400.7 for a count) and blocks together
    with named-sequence fields are SequenceErrors.
    """
    if not isinstance(spec, dict):
        raise SequenceError(f"the sequence must be a table, got {type(spec).__name__}")
    if "blocks" in spec:
        return _explicit_sequence(spec)
    kind = _sequence_kind(spec)
    if kind == "multi-echo-se":
        _check_fields(spec, ECHO_TRAIN_FIELDS, "sequence")
        return multi_echo_spin_echo(_number(spec, "echo_spacing"), _count(spec, "echoes"),
                                    _pulse(spec, "sequence field", "rf_duration", "rf_window"))
    _check_fields(spec, NAMED_FIELDS, "sequence")
    angle = _number(spec, "flip_angle_deg")
    if not 0 < angle < 360:  # the α/2 preparation of -45 was named as -22.5
        raise SequenceError(f"sequence field 'flip_angle_deg' must lie in (0, 360) degrees, "
                            f"got {angle:g}")
    return BUILDERS[kind](_number(spec, "tr"), _number(spec, "te"),
                          np.radians(angle), _count(spec, "repetitions"),
                          _pulse(spec, "sequence field", "rf_duration", "rf_window"))


def _sequence_kind(spec: dict) -> str:
    """The ``type`` of a named sequence (any case: "IR-bSSFP" is "ir-bssfp")."""
    kind = spec.get("type")
    if kind is None:
        raise SequenceError(f"the sequence has neither 'type' ({', '.join(SEQUENCE_KINDS)}) "
                            "nor 'blocks'")
    found = kind.strip().casefold() if isinstance(kind, str) else kind
    if found not in SEQUENCE_KINDS:
        raise SequenceError(f"unknown sequence type {kind!r}; choose one of "
                            f"{sorted(SEQUENCE_KINDS)} or give 'blocks'")
    return found


def _explicit_sequence(spec: dict) -> Sequence:
    named = [key for key in spec if key in NAMED_FIELDS or key in ECHO_TRAIN_FIELDS]
    if named:
        raise SequenceError(f"the sequence has explicit blocks and the named-sequence field(s) "
                            f"{', '.join(named)}; give either blocks or a named sequence")
    _check_fields(spec, EXPLICIT_FIELDS, "sequence")
    blocks, name = spec["blocks"], spec.get("name", "custom")
    if not isinstance(blocks, list) or not blocks:
        raise SequenceError(f"blocks must be a non-empty list of tables such as "
                            f"{{type = \"readout\"}}, got {blocks!r}")
    if not isinstance(name, str) or not name or not name.isprintable():
        raise SequenceError(f"the sequence's name must be a non-empty line of printable text, "
                            f"got {name!r}")
    return Sequence(tuple(_block_from_dict(b, i) for i, b in enumerate(blocks)), name)


def _check_fields(spec: dict, known: tuple, what: str) -> None:
    """SequenceError naming every key of ``spec`` not in ``known`` (with a hint) and the known."""
    unknown = [key for key in spec if key not in known]
    if unknown:
        hints = PULSE_FIELD_HINTS.get(what, {})
        names = ", ".join(f"{key!r}{hints.get(key) or _did_you_mean(key, known)}"
                          for key in unknown)
        raise SequenceError(f"unknown field(s) {names} in the {what}; known: {', '.join(known)}")


def _did_you_mean(key, known: tuple) -> str:
    close = difflib.get_close_matches(str(key), known, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _value(spec: dict, key: str, where: str, default=_REQUIRED):
    if key in spec:
        return spec[key]
    if default is _REQUIRED:
        raise SequenceError(f"{where} {key!r} is missing")
    return default


def _number(spec: dict, key: str, where: str = "sequence field", default=_REQUIRED) -> float:
    """A finite number (no boolean, no string) [the unit of the field]."""
    value = _value(spec, key, where, default)
    if isinstance(value, bool):
        raise SequenceError(f"{where} {key!r} must be a number, not a boolean "
                            f"({str(value).lower()})")
    if not isinstance(value, (int, float)):
        raise SequenceError(f"{where} {key!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise SequenceError(f"{where} {key!r} must be finite, got {value!r}")
    return float(value)


def _count(spec: dict, key: str, where: str = "sequence field") -> int:
    """A whole number (400 or 4e2, not 400.7)."""
    value = _number(spec, key, where)
    if not value.is_integer():
        raise SequenceError(f"{where} {key!r} must be a whole number, got {spec[key]!r}")
    return int(value)


def _pulse(spec: dict, where: str, duration: str, window: str) -> PulseShape:
    """The pulse of a named sequence (rf_duration, rf_window) or of a block (duration, window)."""
    shape = _value(spec, "shape", where, DEFAULT_SHAPE)
    if shape not in SHAPES:
        raise SequenceError(f"{where} 'shape' must be one of {', '.join(SHAPES)}, got {shape!r}")
    length = _number(spec, duration, where)
    bwtp = _number(spec, "bwtp", where, DEFAULT_BWTP)  # documented: 3.5, the thesis's pulse
    try:
        return PulseShape(shape, length, bwtp, _number(spec, window, where, DEFAULT_WINDOW))
    except SequenceError:
        raise
    except ValueError as error:
        raise SequenceError(str(error)) from None


_SIMPLE_BLOCKS = {"inversion": Inversion, "readout": Readout, "spoiler": Spoiler}


def _block_from_dict(spec, position: int):
    """Block ``position`` of an explicit sequence; every error names the block."""
    try:
        if not isinstance(spec, dict):
            raise SequenceError(f"must be a table such as {{type = \"readout\"}}, got {spec!r}")
        return _make_block(spec)
    except ValueError as error:  # SequenceError and the blocks' own checks
        message = str(error)
        if message.startswith(f"block {position}"):
            raise
        raise SequenceError(f"block {position}: {message}") from None


def _make_block(spec: dict):
    kind = _value(spec, "type", "field")
    if not isinstance(kind, str) or kind not in BLOCK_FIELDS:
        raise SequenceError(f"unknown type {kind!r} ({', '.join(BLOCK_FIELDS)})")
    _check_fields(spec, BLOCK_FIELDS[kind], f"{kind} block")
    if kind == "pulse":
        angle = _number(spec, "flip_angle_deg", "field")
        if abs(angle) > 360:
            raise SequenceError(f"field 'flip_angle_deg' must lie in [-360, 360] degrees, "
                                f"got {angle:g}")
        return RFPulse(np.radians(angle),
                       np.radians(_number(spec, "phase_deg", "field", 0.0)),
                       _pulse(spec, "field", "duration", "window"))
    if kind == "free":
        return FreePrecession(_number(spec, "time", "field"))
    return _SIMPLE_BLOCKS[kind]()


def from_document(document: dict) -> Sequence:
    """A sequence from a parsed sequence file (TOML or JSON; blochmap.service.io reads it): its
    ``sequence`` table, which must then be the only top-level key, or the top level, see
    :func:`from_dict`. Every error is a SequenceError."""
    try:
        return from_dict(_sequence_table(document))
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise SequenceError(str(error)) from None


def _sequence_table(document) -> dict:
    if not isinstance(document, dict):
        raise SequenceError(f"a sequence file holds a table, not {type(document).__name__}")
    if "sequence" not in document:
        if not document:
            raise SequenceError("the file holds no sequence; give a [sequence] table "
                                "(docs/physics.md)")
        return document
    others = [key for key in document if key != "sequence"]
    if others:
        raise SequenceError(f"besides the [sequence] table the file holds {', '.join(others)}; "
                            "a sequence file holds only its sequence")
    return document["sequence"]
