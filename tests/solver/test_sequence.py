"""Sequence blocks, builders and sequence files: timing, validation and readable errors."""
import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.solver import protocols
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import (FreePrecession, Inversion, Readout, RFPulse, Sequence,
                                      SequenceError)

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3, 3.5, 0.46)


# --- timing ---------------------------------------------------------------------------------

def test_ir_bssfp_timing():
    """Inversion at 0, α/2 (phase π) on [0, Trf], first TR at TR/2, readouts at TR/2 + n·TR + TE."""
    sequence = protocols.ir_bssfp(TR, TE, FLIP, 4, SINC)
    blocks = sequence.blocks
    assert isinstance(blocks[0], Inversion)
    assert blocks[1] == RFPulse(FLIP / 2, np.pi, SINC)
    assert blocks[2] == FreePrecession(TR / 2 - SINC.duration)
    assert np.allclose(sequence.readout_times(), TR / 2 + np.arange(4) * TR + TE, rtol=0,
                       atol=1e-15)
    pulses = [block for block in blocks[3:] if isinstance(block, RFPulse)]
    assert np.allclose([pulse.phase for pulse in pulses], [0.0, np.pi, 0.0, np.pi], atol=1e-11)
    assert sequence.duration == pytest.approx(TR / 2 + 4 * TR, abs=1e-15)


def test_the_first_readouts_of_a_sequence_are_the_shorter_scan():
    """A slice that stopped after n TRs: its sequence is the first n readouts' blocks, which is
    the same sequence built for n TRs."""
    long, short = protocols.ir_bssfp(TR, TE, FLIP, 7, SINC), protocols.ir_bssfp(TR, TE, FLIP, 4, SINC)
    cut = long.first_readouts(4)
    assert cut.n_readouts == 4 and cut.blocks == short.blocks[:len(cut.blocks)]
    np.testing.assert_array_equal(cut.readout_times(), short.readout_times())
    assert cut.meta() == short.meta()
    train = protocols.ir_bssfp(TR, TE, np.radians([30.0, 40, 50, 60, 70]), 5, SINC)
    assert train.first_readouts(3).meta() == protocols.ir_bssfp(
        TR, TE, np.radians([30.0, 40, 50]), 3, SINC).meta()
    whole = long.first_readouts(7)  # without the last TR's free precession after its readout
    assert whole.blocks == long.blocks[:len(whole.blocks)] and whole.n_readouts == 7
    for count in (0, 8):
        with pytest.raises(SequenceError, match="has 7 readouts"):
            long.first_readouts(count)


@pytest.mark.parametrize("sequence", [
    protocols.ir_bssfp(TR, TE, FLIP, 5, SINC),
    protocols.ir_flash(5e-3, 3e-3, 0.2, 4, PulseShape("sinc", 2e-3), inversion_time=0.01),
    Sequence((RFPulse(0.3, 0.0, SINC), Readout(), RFPulse(0.3, 0.0, SINC), Readout(),
              RFPulse(0.5, 0.0, SINC))),
], ids=["ir-bssfp", "ir-flash", "trailing-pulse"])
def test_hard_pulses_keep_the_timing(sequence):
    hard = sequence.with_hard_pulses()
    assert np.allclose(hard.readout_times(), sequence.readout_times(), rtol=0, atol=1e-15)
    assert hard.duration == pytest.approx(sequence.duration, abs=1e-15)
    original = [block for block in sequence.blocks if isinstance(block, RFPulse)]
    pulses = [block for block in hard.blocks if isinstance(block, RFPulse)]
    assert all(pulse.shape.instantaneous for pulse in pulses)
    assert [(p.flip_angle, p.phase) for p in pulses] == [(p.flip_angle, p.phase) for p in original]


# --- validation -----------------------------------------------------------------------------

@pytest.mark.parametrize("build, words", [
    (lambda: protocols.ir_bssfp(TR, 5e-3, FLIP, 5, SINC), ["TE", "longer than TR"]),
    (lambda: protocols.flash(2e-3, 2e-3, FLIP, 5, PulseShape("sinc", 3e-3)),
     ["RF pulse", "longer than TR"]),
    (lambda: protocols.ir_bssfp(TR, 3.5e-3, FLIP, 5, PulseShape("sinc", 3e-3)),
     ["TR/2", "preparation"]),
    (lambda: protocols.flash(5e-3, 0.5e-3, FLIP, 5, PulseShape("sinc", 1e-3)),
     ["TE", "inside the RF pulse"]),
    (lambda: protocols.flash(-TR, TE, FLIP, 5, SINC), ["TR", "positive"]),
    pytest.param(lambda: protocols.ir_bssfp(-TR, TE, FLIP, 5, SINC), ["TR", "positive"],
                 id="negative-tr-ir-bssfp-message"),
    (lambda: protocols.flash(TR, -1e-3, FLIP, 5, PulseShape("hard", 0.0)), ["TE", ">= 0"]),
    (lambda: FreePrecession(-1e-3), ["time", ">= 0"]),
    (lambda: FreePrecession(float("nan")), ["time"]),
    (lambda: protocols.phase_cycled_bssfp(TR, TE, FLIP, 5, SINC, recovery=-1.0), ["recovery"]),
    (lambda: RFPulse(0.0), ["flip angle", "positive"]),
    (lambda: protocols.bssfp(TR, TE, 0.0, 5, SINC), ["flip angle"]),
    (lambda: protocols.ir_bssfp(TR, TE, FLIP, 0, SINC), ["positive integer"]),
    (lambda: protocols.multi_echo_spin_echo(1e-3, 4, PulseShape("sinc", 1e-3)), ["too short"]),
    (lambda: Sequence((FreePrecession(1e-3),)), ["no readout"]),
    (lambda: Sequence(("pulse", Readout())), ["block 0"]),
])
def test_impossible_sequences_raise_readable_errors(build, words):
    with pytest.raises(SequenceError) as error:
        build()
    assert_readable(error, *words)


def test_negative_tr_in_ir_bssfp_is_rejected():
    with pytest.raises(SequenceError):
        protocols.ir_bssfp(-TR, TE, FLIP, 5, SINC)


# --- sequence documents (files are read by blochmap.service.io: tests/service/test_sequence_files.py)


@pytest.mark.parametrize("spec, expected", [
    ({"type": "flash", "tr": 5e-3, "te": 2e-3, "flip_angle_deg": 8, "repetitions": 3,
      "shape": "hard", "rf_duration": 0.0},
     protocols.flash(5e-3, 2e-3, np.radians(8.0), 3, PulseShape("hard", 0.0))),
    ({"type": "multi-echo-se", "echo_spacing": 0.01, "echoes": 4, "shape": "hard",
      "rf_duration": 0.0}, protocols.multi_echo_spin_echo(0.01, 4)),
])
def test_from_dict_builds_named_protocols(spec, expected):
    assert protocols.from_dict(spec) == expected


def test_from_document_takes_the_sequence_table_or_the_top_level():
    spec = {"type": "ir-bssfp", "tr": TR, "te": TE, "flip_angle_deg": 45, "repetitions": 12,
            "rf_duration": 0.0009, "bwtp": 3.5, "shape": "sinc"}
    expected = protocols.ir_bssfp(TR, TE, FLIP, 12, SINC)
    assert protocols.from_document({"sequence": spec}) == expected
    assert protocols.from_document(spec) == expected


@pytest.mark.parametrize("spec, words", [
    ({"type": "ir-bssfp", "te": 0.002, "flip_angle_deg": 45, "repetitions": 5}, ["'tr'"]),
    ({"type": "spiral", "tr": 0.005}, ["unknown sequence type", "spiral"]),
    ({"blocks": [{"type": "pulse", "duration": 0.001}, {"type": "readout"}]},
     ["flip_angle_deg", "missing"]),
])
def test_from_document_errors_are_sequence_errors(spec, words):
    with pytest.raises(SequenceError) as error:
        protocols.from_document({"sequence": spec})
    assert_readable(error, *words)
