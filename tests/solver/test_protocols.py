"""The named sequence builders of solver/protocols.py and sequences from mappings/documents.

Complements tests/solver/test_sequence.py (IR-bSSFP readout times and pulse phases, hard-pulse
timing, the common validation errors, from_dict of FLASH and multi-echo SE, from_document's
table lookup and three of its errors): here the block-by-block timing of every builder per the
documented conventions, receiver phases, variable flip angles, metadata, the boundaries of the
TR/TE checks, and from_dict/from_document for the remaining protocols and explicit blocks.
"""
import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.solver import protocols
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import (FreePrecession, Inversion, Readout, RFPulse, Sequence,
                                      SequenceError, Spoiler)

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3, 3.5, 0.46)
HARD = PulseShape("hard", 0.0)


def start_times(sequence, kind):
    """Start times [s] of the blocks of type ``kind``, with the blocks."""
    t, found = 0.0, []
    for block in sequence.blocks:
        if isinstance(block, kind):
            found.append((t, block))
        t += block.duration()
    return found


def repetitions_of(sequence, first):
    """The blocks from position ``first`` on, split into TRs (each starting with a pulse)."""
    trs, current = [], []
    for block in sequence.blocks[first:]:
        if isinstance(block, RFPulse) and current:
            trs.append(current)
            current = []
        current.append(block)
    return trs + [current]


# --- bSSFP --------------------------------------------------------------------------------

def test_ir_bssfp_repetitions_are_pulse_free_precession_readout_free_precession():
    """Every TR: its pulse on [0, Trf], free precession to TE, the readout at TE from the TR
    start, free precession to TR; the TRs start at TR/2 + n·TR after the inversion at 0."""
    n = 6
    sequence = protocols.ir_bssfp(TR, TE, FLIP, n, SINC)
    phases = [0.0, np.pi] * 3
    for number, blocks in enumerate(repetitions_of(sequence, 3)):
        pulse, *rest = blocks
        assert (pulse.flip_angle, pulse.shape) == (FLIP, SINC)
        assert pulse.phase == pytest.approx(phases[number], abs=1e-11)  # snapped to 1e-12 rad
        assert rest == [FreePrecession(TE - SINC.duration), Readout(), FreePrecession(TR - TE)]
    pulses = start_times(sequence, RFPulse)
    assert start_times(sequence, Inversion) == [(0.0, Inversion())]
    assert pulses[0] == (0.0, RFPulse(FLIP / 2, np.pi, SINC))  # α/2, phase π, on [0, Trf]
    np.testing.assert_allclose([t for t, _ in pulses[1:]], TR / 2 + np.arange(n) * TR,
                               rtol=0, atol=1e-15)
    readouts = np.array([t for t, _ in start_times(sequence, Readout)])
    np.testing.assert_allclose(readouts - [t for t, _ in pulses[1:]], TE, rtol=0, atol=1e-15)


def test_bssfp_receiver_phases_follow_the_rf_phase_cycle():
    sequence = protocols.ir_bssfp(TR, TE, FLIP, 5, SINC)
    np.testing.assert_allclose(sequence.receiver_phases(), [0, np.pi, 0, np.pi, 0], atol=1e-11)
    quarter = protocols.bssfp(TR, TE, FLIP, 6, SINC, phase_increment=np.pi / 2)
    np.testing.assert_allclose(quarter.receiver_phases(),
                               np.mod(np.arange(6) * np.pi / 2, 2 * np.pi), atol=1e-11)


def test_repeated_rf_phases_are_bit_identical_and_in_zero_to_two_pi():
    """Phases n·Δφ mod 2π are snapped to a grid, so a phase that recurs is the same float (and
    the pulses hash equal); 2π itself becomes 0."""
    sequence = protocols.bssfp(TR, TE, FLIP, 12, HARD, phase_increment=2 * np.pi / 3)
    phases = sequence.receiver_phases()
    assert np.array_equal(phases[3:], phases[:-3])
    assert phases[0] == phases[3] == 0.0
    assert np.all((phases >= 0) & (phases < 2 * np.pi))
    pulses = [block for block in sequence.blocks[2:] if isinstance(block, RFPulse)]
    assert len({pulse for pulse in pulses}) == 3


def test_bssfp_without_inversion_or_preparation():
    prepared = protocols.bssfp(TR, TE, FLIP, 4, SINC)
    assert prepared.name == "bssfp" and not any(isinstance(b, Inversion) for b in prepared.blocks)
    assert prepared.blocks[0] == RFPulse(FLIP / 2, np.pi, SINC)
    np.testing.assert_allclose(prepared.readout_times(), TR / 2 + np.arange(4) * TR + TE,
                               rtol=0, atol=1e-15)
    bare = protocols.bssfp(TR, TE, FLIP, 4, SINC, preparation=False)
    assert bare.blocks[0] == RFPulse(FLIP, 0.0, SINC)
    np.testing.assert_allclose(bare.readout_times(), np.arange(4) * TR + TE, rtol=0, atol=1e-15)
    assert bare.duration == pytest.approx(4 * TR, abs=1e-15)


def test_variable_flip_angle_train():
    """One flip angle per TR; the α/2 preparation uses the first; metadata in degrees."""
    flips = np.radians([30.0, 40.0, 50.0, 60.0])
    sequence = protocols.ir_bssfp(TR, TE, flips, 4, SINC)
    pulses = [block for block in sequence.blocks if isinstance(block, RFPulse)]
    np.testing.assert_allclose([p.flip_angle for p in pulses], [flips[0] / 2, *flips],
                               rtol=1e-15)
    np.testing.assert_allclose(sequence.meta()["flip_angle_deg"], [30, 40, 50, 60], rtol=1e-12)
    with pytest.raises(SequenceError) as error:
        protocols.bssfp(TR, TE, flips[:1], 5, SINC)
    assert_readable(error, "1 flip angles", "5 TRs")


def test_a_flip_angle_train_of_the_wrong_length_is_a_sequence_error():
    with pytest.raises(SequenceError) as error:
        protocols.bssfp(TR, TE, np.radians([30.0, 40.0, 50.0]), 5, SINC)
    assert_readable(error, "3 flip angles", "5 TRs")


def test_ir_bssfp_metadata_in_si_units():
    meta = protocols.ir_bssfp(TR, TE, FLIP, 7, SINC).meta()
    assert meta["tr_s"] == TR and meta["te_s"] == TE and meta["repetitions"] == 7
    assert meta["flip_angle_deg"] == pytest.approx(45.0)
    assert meta["rf_duration_s"] == SINC.duration and meta["rf_shape"] == "sinc"
    assert meta["phase_increment_rad"] == np.pi


def test_phase_cycled_bssfp_is_prepared_trains_separated_by_recovery():
    """One prepared bSSFP train per increment, ``recovery`` seconds of free precession between
    them; each train's phases are n·Δφ_k."""
    n, recovery, increments = 3, 2.0, (np.pi, 0.0, np.pi / 2)
    sequence = protocols.phase_cycled_bssfp(TR, TE, FLIP, n, SINC, increments, recovery)
    assert sequence.name == "phase-cycled-bssfp" and sequence.n_readouts == 3 * n
    train = TR / 2 + n * TR
    starts = np.arange(3) * (train + recovery)
    expected = (starts[:, None] + TR / 2 + np.arange(n) * TR + TE).ravel()
    np.testing.assert_allclose(sequence.readout_times(), expected, rtol=0, atol=1e-12)
    phases = sequence.receiver_phases().reshape(3, n)
    for increment, row in zip(increments, phases):
        np.testing.assert_allclose(row, np.mod(np.arange(n) * increment, 2 * np.pi), atol=1e-11)
    recoveries = [b for b in sequence.blocks if b == FreePrecession(recovery)]
    assert len(recoveries) == 2
    assert sequence.duration == pytest.approx(3 * train + 2 * recovery, abs=1e-12)


# --- FLASH -----------------------------------------------------------------------------------

def test_flash_is_spoiled_with_phase_zero():
    tr, te, pulse = 5e-3, 3e-3, PulseShape("sinc", 2e-3)
    sequence = protocols.flash(tr, te, 0.2, 4, pulse)
    assert sequence.name == "flash"
    for blocks in repetitions_of(sequence, 0):
        assert blocks == [RFPulse(0.2, 0.0, pulse), FreePrecession(te - pulse.duration),
                          Readout(), FreePrecession(tr - te), Spoiler()]
    np.testing.assert_allclose(sequence.readout_times(), np.arange(4) * tr + te, rtol=0,
                               atol=1e-15)
    assert np.array_equal(sequence.receiver_phases(), np.zeros(4))


@pytest.mark.parametrize("inversion_time", [0.0, 0.25])
def test_ir_flash_inverts_spoils_waits_ti_then_runs_the_train(inversion_time):
    tr, te = 5e-3, 3e-3
    sequence = protocols.ir_flash(tr, te, 0.2, 3, HARD, inversion_time=inversion_time)
    assert sequence.name == "ir-flash"
    delay = [FreePrecession(inversion_time)] if inversion_time else []
    assert list(sequence.blocks[:2 + len(delay)]) == [Inversion(), Spoiler(), *delay]
    np.testing.assert_allclose(sequence.readout_times(), inversion_time + np.arange(3) * tr + te,
                               rtol=0, atol=1e-15)
    assert sequence.meta()["inversion_time_s"] == inversion_time
    assert sequence == protocols.flash(tr, te, 0.2, 3, HARD, Inversion(), inversion_time)


# --- multi-echo spin echo ----------------------------------------------------------------------

def test_multi_echo_spin_echo_pulse_centres_and_echo_times():
    """90° (phase 0), 180° (phase π/2) centred at ESP/2 + k·ESP after the excitation centre,
    readouts at k·ESP, for pulses of different durations; the sequence ends on the last echo."""
    spacing, echoes = 0.01, 4
    excitation, refocusing = PulseShape("sinc", 2e-3), PulseShape("sinc", 3e-3)
    sequence = protocols.multi_echo_spin_echo(spacing, echoes, excitation, refocusing)
    assert sequence.name == "multi-echo-se" and isinstance(sequence.blocks[-1], Readout)
    pulses = start_times(sequence, RFPulse)
    centre = excitation.duration / 2
    assert pulses[0] == (0.0, RFPulse(np.pi / 2, 0.0, excitation))
    refocusing_centres = [t + p.shape.duration / 2 - centre for t, p in pulses[1:]]
    np.testing.assert_allclose(refocusing_centres, spacing / 2 + np.arange(echoes) * spacing,
                               rtol=0, atol=1e-15)
    assert all(p == RFPulse(np.pi, np.pi / 2, refocusing) for _, p in pulses[1:])
    np.testing.assert_allclose(sequence.readout_times() - centre,
                               spacing * np.arange(1, echoes + 1), rtol=0, atol=1e-15)


# --- validation boundaries ---------------------------------------------------------------------

def test_te_equal_to_tr_or_to_the_pulse_end_is_allowed():
    """TE ≤ TR and TE ≥ Trf are the limits: at equality there is no free precession block."""
    at_tr = protocols.flash(5e-3, 5e-3, 0.2, 2, PulseShape("sinc", 1e-3))
    np.testing.assert_allclose(at_tr.readout_times(), [5e-3, 10e-3], rtol=0, atol=1e-15)
    after_pulse = protocols.flash(5e-3, 1e-3, 0.2, 2, PulseShape("sinc", 1e-3))
    assert list(after_pulse.blocks[:2]) == [RFPulse(0.2, 0.0, PulseShape("sinc", 1e-3)),
                                            Readout()]
    assert all(b.time > 0 for b in at_tr.blocks + after_pulse.blocks
               if isinstance(b, FreePrecession))


@pytest.mark.parametrize("build, words", [
    (lambda: protocols.flash(TR, 5e-3, FLIP, 5, SINC), ["TE", "longer than TR"]),
    (lambda: protocols.bssfp(float("inf"), TE, FLIP, 5, SINC), ["TR", "positive"]),
    (lambda: protocols.bssfp(TR, float("nan"), FLIP, 5, SINC), ["TE", ">= 0"]),
    (lambda: protocols.ir_bssfp(TR, TE, FLIP, 2.5, SINC), ["positive integer", "2.5"]),
    (lambda: protocols.flash(TR, TE, FLIP, 0, SINC), ["positive integer"]),
    (lambda: protocols.multi_echo_spin_echo(0.01, 0), ["positive integer"]),
    (lambda: protocols.phase_cycled_bssfp(TR, TE, FLIP, 5, SINC, recovery=0.0),
     ["recovery", "positive"]),
    (lambda: protocols.multi_echo_spin_echo(2e-3, 3, PulseShape("sinc", 1e-3),
                                            PulseShape("sinc", 2.5e-3)), ["too short"]),
], ids=["flash-te-over-tr", "infinite-tr", "nan-te", "fractional-count", "zero-trs",
        "zero-echoes", "zero-recovery", "refocusing-too-long"])
def test_impossible_protocols_are_sequence_errors_in_one_line(build, words):
    with pytest.raises(SequenceError) as error:
        build()
    assert_readable(error, *words)


def test_a_negative_inversion_time_is_a_sequence_error():
    with pytest.raises(SequenceError) as error:
        protocols.ir_flash(5e-3, 3e-3, 0.2, 3, HARD, inversion_time=-0.1)
    assert_readable(error, "inversion", "-0.1")


# --- from_dict / from_document -----------------------------------------------------------------

NAMED = {"tr": TR, "te": TE, "flip_angle_deg": 45, "repetitions": 6, "rf_duration": 0.0009,
         "bwtp": 3.5, "shape": "sinc"}


@pytest.mark.parametrize("kind, builder", [
    ("ir-bssfp", protocols.ir_bssfp), ("bssfp", protocols.bssfp), ("flash", protocols.flash),
    ("ir-flash", protocols.ir_flash), ("phase-cycled-bssfp", protocols.phase_cycled_bssfp),
])
def test_from_dict_builds_every_named_protocol(kind, builder):
    """Degrees become radians, the pulse fields a PulseShape; defaults of the builder apply."""
    sequence = protocols.from_dict({"type": kind, **NAMED})
    assert sequence == builder(TR, TE, FLIP, 6, SINC)


def test_from_dict_pulse_defaults_are_only_the_documented_ones():
    """docs/physics.md: shape defaults to sinc, bwtp to 3.5 and rf_window to 0.46 (Hamming);
    rf_duration is required (it was 1 ms silently); a hard pulse needs no bwtp."""
    spec = {"type": "flash", "tr": 5e-3, "te": 2e-3, "flip_angle_deg": 8, "repetitions": 2,
            "rf_duration": 6e-4, "bwtp": 2.0}
    assert protocols.from_dict(spec) == protocols.flash(5e-3, 2e-3, np.radians(8.0), 2,
                                                        PulseShape("sinc", 6e-4, 2.0, 0.46))
    default = {key: value for key, value in spec.items() if key != "bwtp"}
    assert protocols.from_dict(default) == protocols.flash(5e-3, 2e-3, np.radians(8.0), 2,
                                                           PulseShape("sinc", 6e-4, 3.5, 0.46))
    with pytest.raises(SequenceError) as error:
        protocols.from_dict({key: value for key, value in spec.items() if key != "rf_duration"})
    assert_readable(error, "'rf_duration'", "missing")
    hard = {**spec, "shape": "hard", "rf_duration": 0.0}
    del hard["bwtp"]
    assert protocols.from_dict(hard) == protocols.flash(5e-3, 2e-3, np.radians(8.0), 2, HARD)


def test_metadata_keeps_the_flip_angle_in_degrees_as_given():
    """6° through radians is 6.000000000000001°; the metadata (simulation attribute
    flip_angle_deg) records 6.0, also for a train and from a sequence file."""
    assert protocols.flash(5e-3, 2e-3, np.radians(6.0), 2, HARD).meta()["flip_angle_deg"] == 6.0
    train = protocols.bssfp(TR, TE, np.radians([6.0, 7.1, 8.3]), 3, SINC).meta()
    assert train["flip_angle_deg"] == (6.0, 7.1, 8.3)
    spec = {"type": "ir-bssfp", **NAMED, "flip_angle_deg": 6}
    assert protocols.from_dict(spec).meta()["flip_angle_deg"] == 6.0


def test_from_dict_explicit_blocks_as_documented():
    spec = {"name": "mine", "blocks": [
        {"type": "inversion"},
        {"type": "pulse", "flip_angle_deg": 22.5, "phase_deg": 180, "duration": 0.0009,
         "bwtp": 3.5},
        {"type": "free", "time": 0.00135}, {"type": "readout"}, {"type": "spoiler"}]}
    sequence = protocols.from_dict(spec)
    assert sequence == Sequence((Inversion(), RFPulse(np.radians(22.5), np.pi,
                                                      PulseShape("sinc", 0.0009, 3.5, 0.46)),
                                 FreePrecession(0.00135), Readout(), Spoiler()), "mine")
    del spec["name"]
    assert protocols.from_dict(spec).name == "custom"
    hard = protocols.from_dict({"blocks": [{"type": "pulse", "flip_angle_deg": 90,
                                            "shape": "hard", "duration": 0.0},
                                           {"type": "readout"}]})
    assert hard.blocks[0] == RFPulse(np.pi / 2, 0.0, HARD)


@pytest.mark.parametrize("spec, words", [
    ({"blocks": [{"type": "readout"}, {"type": "gradient"}]}, ["block 1", "gradient"]),
    ({"blocks": [{"type": "readout"}, {"type": "readout"}, {"type": "free"}]},
     ["block 2", "'time'", "missing"]),
    ({"type": "flash", "tr": 5e-3, "te": 2e-3, "flip_angle_deg": 8}, ["'repetitions'",
                                                                      "missing"]),
])
def test_from_dict_errors_name_the_block_or_field(spec, words):
    with pytest.raises(SequenceError) as error:
        protocols.from_dict(spec)
    assert_readable(error, *words)


@pytest.mark.parametrize("document", [
    {"sequence": {"type": "flash", "tr": "fast", "te": 2e-3, "flip_angle_deg": 8,
                  "repetitions": 2}},
    {"sequence": {"type": "flash", "tr": None, "te": 2e-3, "flip_angle_deg": 8,
                  "repetitions": 2}},
    {"sequence": {"blocks": ["readout"]}},
    {"type": "ir-bssfp", **NAMED, "shape": "gauss"},
], ids=["text-tr", "null-tr", "block-not-a-table", "unknown-pulse-shape"])
def test_from_document_turns_every_malformed_field_into_a_sequence_error(document):
    with pytest.raises(SequenceError) as error:
        protocols.from_document(document)
    assert_readable(error)


PULSE = {"type": "pulse", "flip_angle_deg": 30, "duration": 1e-3, "bwtp": 4}


@pytest.mark.parametrize("document, words", [
    ({"sequence": {"type": "ir-bssfp", **NAMED, "rf_duraton": 0.0009}},
     ["unknown field(s) 'rf_duraton'", "did you mean 'rf_duration'?", "known: type, tr"]),
    ({"type": "flash", **NAMED, "colour": "blue"}, ["'colour'", "known:"]),
    ({"type": "flash", **NAMED, "window": 0.5},
     ["'window'", "named sequence's name is 'rf_window'"]),
    ({"type": "flash", **NAMED, "flip_angle_deg": True}, ["'flip_angle_deg'", "not a boolean"]),
    ({"type": "flash", **NAMED, "bwtp": False}, ["'bwtp'", "not a boolean"]),
    ({"type": "flash", **NAMED, "repetitions": 400.7}, ["'repetitions'", "whole number", "400.7"]),
    ({"type": "flash", **NAMED, "repetitions": True}, ["'repetitions'", "not a boolean"]),
    ({"type": "flash", **NAMED, "tr": float("nan")}, ["'tr'", "finite"]),
    ({"type": "flash", **NAMED, "shape": "Sinc"}, ["'shape'", "hard, sinc", "'Sinc'"]),
    ({"type": "multi-echo-se", "echo_spacing": 0.01, "echoes": 4.5, "rf_duration": 0.001,
      "bwtp": 3.5}, ["'echoes'", "whole number"]),
    ({"sequence": {"type": "ir-bssfp", **NAMED, "blocks": [{"type": "readout"}]}},
     ["explicit blocks and the named-sequence field(s) type, tr", "either blocks or"]),
    ({"sequence": {"blocks": [PULSE, {"type": "readout"}]}, "reconstruct": {"steps": 3}},
     ["besides the [sequence] table", "reconstruct"]),
    ({"blocks": [{**PULSE, "rf_window": 0.5}, {"type": "readout"}]},
     ["block 0", "'rf_window'", "pulse block's name is 'window'"]),
    ({"blocks": [{**PULSE, "rf_duration": 1e-3}, {"type": "readout"}]},
     ["block 0", "'rf_duration'", "pulse block's name is 'duration'"]),
    ({"blocks": [{k: v for k, v in PULSE.items() if k != "duration"}, {"type": "readout"}]},
     ["block 0", "'duration' is missing"]),
    ({"blocks": [PULSE, {"type": "readout", "time": 0.001}]}, ["block 1", "'time'", "readout"]),
    ({"blocks": [PULSE, {"type": "free", "time": -1e-3}, {"type": "readout"}]},
     ["block 1", "-0.001"]),
    ({"blocks": [{**PULSE, "flip_angle_deg": "30"}, {"type": "readout"}]},
     ["block 0", "'flip_angle_deg' must be a number"]),
    ({"blocks": []}, ["non-empty list"]),
    ({"blocks": [PULSE, {"type": "readout"}], "name": 3}, ["name", "printable text"]),
    ({}, ["no sequence"]),
    ({"blocks": [PULSE, {"type": "readout"}], "name": "a\x00b"}, ["name", "printable text"]),
    ({"blocks": [{**PULSE, "flip_angle_deg": 1e10}, {"type": "readout"}]},
     ["block 0", "'flip_angle_deg' must lie in [-360, 360]"]),
    ({"blocks": [{**PULSE, "bwtp": 1e6}, {"type": "readout"}]}, ["block 0", "bwtp", "at most 100"]),
    ({"type": "ir-bssfp", "tr": 4.5e-3, "te": 2.25e-3, "flip_angle_deg": -45, "repetitions": 4,
      "rf_duration": 9e-4}, ["'flip_angle_deg' must lie in (0, 360)", "-45"]),
], ids=["misspelled", "unknown", "block-spelling-of-window", "boolean-angle", "boolean-bwtp",
        "fractional-count", "boolean-count", "nan", "shape-case", "fractional-echoes",
        "blocks-and-named", "other-table", "rf_window-in-block", "rf_duration-in-block",
        "block-without-duration", "field-of-another-block",
        "negative-time", "text-angle", "no-blocks", "numeric-name", "empty", "nul-in-name",
        "huge-block-angle", "huge-bwtp", "negative-named-angle"])
def test_sequence_documents_with_unknown_missing_or_mistyped_fields_are_refused(document,
                                                                                words):
    """Every field is checked (docs/physics.md, "Sequence files"): nothing is ignored or
    replaced by a default, and the message names the field (and the block)."""
    with pytest.raises(SequenceError) as error:
        protocols.from_document(document)
    assert_readable(error, *words)


def test_sequence_documents_accept_whole_floats_any_case_type_and_the_defaults():
    """4e2 repetitions (a TOML float) are 400; 'IR-bSSFP' is 'ir-bssfp'; a pulse block's phase
    defaults to 0, its window to 0.46 and its shape to sinc."""
    spec = {"type": "IR-bSSFP", **NAMED, "repetitions": 6.0}
    assert protocols.from_document(spec) == protocols.ir_bssfp(TR, TE, FLIP, 6, SINC)
    blocks = protocols.from_document({"sequence": {"blocks": [PULSE, {"type": "readout"}]}})
    assert blocks.blocks[0] == RFPulse(np.radians(30), 0.0, PulseShape("sinc", 1e-3, 4, 0.46))


def test_from_document_keeps_the_builders_message():
    document = {"sequence": {"type": "ir-bssfp", **NAMED, "te": 0.01}}
    with pytest.raises(SequenceError) as error:
        protocols.from_document(document)
    assert_readable(error, "TE", "longer than TR")


def test_a_block_type_that_is_not_a_name_is_a_sequence_error():
    """{type = ["pulse"]} ended in "unhashable type: 'list'", naming neither block nor field."""
    with pytest.raises(SequenceError) as error:
        protocols.from_document({"blocks": [{"type": ["pulse"]}, {"type": "readout"}]})
    assert_readable(error, "block 0", "unknown type ['pulse']")
