"""Builders for the sequences of the thesis (times [s], angles [rad]) and sequence files.

Timing convention of IR-bSSFP (thesis/BART): ideal inversion at t = 0; the α/2 preparation
pulse (phase π) occupies [0, Trf]; the first TR starts at TR/2; every TR starts with its pulse on
[0, Trf] with phases 0, π, 0, …; the readout is at TE counted from the TR start.
"""
from __future__ import annotations


import numpy as np

from blochmap.solver.parameters import Param
from blochmap.solver.pulses import PulseShape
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
    angle = (float(np.degrees(flip_angles[0])) if np.ndim(flip_angle) == 0
             else tuple(np.degrees(flip_angles).tolist()))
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
        tr_s=tr, te_s=te, flip_angle_deg=np.degrees(flip_angle), repetitions=n_repetitions,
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
    angle = (float(np.degrees(flip_angle)) if np.ndim(flip_angle) == 0
             else tuple(np.degrees(flip_angles).tolist()))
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


def _check_count(n) -> None:
    if int(n) != n or n < 1:
        raise SequenceError(f"the number of repetitions/echoes must be a positive integer, got {n}")


def _check_time_positive(name, value) -> None:
    if not np.isfinite(value) or value <= 0:
        raise SequenceError(f"{name} must be positive, got {value} s")


BUILDERS = {"ir-bssfp": ir_bssfp, "bssfp": bssfp, "flash": flash, "ir-flash": ir_flash,
            "phase-cycled-bssfp": phase_cycled_bssfp}


def from_dict(spec: dict) -> Sequence:
    """A sequence from a mapping (TOML/JSON): either a named protocol or explicit blocks.

    Named: ``{"type": "ir-bssfp", "tr": 0.0045, "te": 0.00225, "flip_angle_deg": 45,
    "repetitions": 500, "rf_duration": 0.0009, "bwtp": 3.5, "shape": "sinc"}``.
    Explicit: ``{"blocks": [{"type": "inversion"}, {"type": "pulse", "flip_angle_deg": 22.5,
    "phase_deg": 180, "duration": 0.0009}, {"type": "free", "time": 0.00135},
    {"type": "readout"}, {"type": "spoiler"}]}``.
    """
    if "blocks" in spec:
        return Sequence(tuple(_block_from_dict(b, i) for i, b in enumerate(spec["blocks"])),
                        str(spec.get("name", "custom")))
    kind = spec.get("type")
    if kind == "multi-echo-se":
        return multi_echo_spin_echo(float(spec["echo_spacing"]), int(spec["echoes"]),
                                    _pulse_from_dict(spec))
    if kind not in BUILDERS:
        raise SequenceError(f"unknown sequence type {kind!r}; choose one of "
                            f"{sorted([*BUILDERS, 'multi-echo-se'])} or give 'blocks'")
    try:
        tr, te = float(spec["tr"]), float(spec["te"])
        flip = np.radians(float(spec["flip_angle_deg"]))
        count = int(spec["repetitions"])
    except KeyError as missing:
        raise SequenceError(f"sequence field {missing} is missing") from None
    return BUILDERS[kind](tr, te, flip, count, _pulse_from_dict(spec))


def _pulse_from_dict(spec: dict) -> PulseShape:
    return PulseShape(str(spec.get("shape", "sinc")), float(spec.get("rf_duration", 1e-3)),
                      float(spec.get("bwtp", 3.5)), float(spec.get("rf_window", 0.46)))


def _block_from_dict(spec: dict, position: int):
    try:
        return _make_block(spec, position)
    except KeyError as missing:
        raise SequenceError(f"block {position}: field {missing} is missing") from None


def _make_block(spec: dict, position: int):
    kind = spec.get("type")
    if kind == "inversion":
        return Inversion()
    if kind == "pulse":
        shape = PulseShape(str(spec.get("shape", "sinc")), float(spec.get("duration", 1e-3)),
                           float(spec.get("bwtp", 3.5)), float(spec.get("window", 0.46)))
        return RFPulse(np.radians(float(spec["flip_angle_deg"])),
                       np.radians(float(spec.get("phase_deg", 0.0))), shape)
    if kind == "free":
        return FreePrecession(float(spec["time"]))
    if kind == "readout":
        return Readout()
    if kind == "spoiler":
        return Spoiler()
    raise SequenceError(f"block {position}: unknown type {kind!r} "
                        "(inversion, pulse, free, readout, spoiler)")


def from_document(document: dict) -> Sequence:
    """A sequence from a parsed sequence file (TOML or JSON; blochmap.service.io reads it): its
    ``sequence`` table or the top level, see :func:`from_dict`. Every error is a SequenceError."""
    spec = document.get("sequence", document)
    try:
        return from_dict(spec)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise SequenceError(str(error)) from None
