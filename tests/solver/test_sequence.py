"""Sequence blocks, builders and sequence files: timing, validation and readable errors."""
import json

import numpy as np
import pytest

from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import (FreePrecession, Inversion, Readout, RFPulse, Sequence,
                             SequenceError, Spoiler)
from blochmap.solver.simulate import simulate

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3, 3.5, 0.46)


def assert_readable(error: pytest.ExceptionInfo, *words, path=None) -> None:
    """One line of text naming what is wrong (and the file, if ``path``; words are looked for
    outside the file's path, which contains the test's name)."""
    message = str(error.value)
    assert message and "\n" not in message and "Traceback" not in message
    if path is not None:
        assert str(path) in message, message
        message = message.replace(str(path), "")
    for word in words:
        assert word in message, message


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


# --- sequence files -------------------------------------------------------------------------

NAMED_TOML = """
[sequence]
type = "ir-bssfp"
tr = 0.0045
te = 0.00225
flip_angle_deg = 45
repetitions = 12
rf_duration = 0.0009
bwtp = 3.5
shape = "sinc"
"""

EXPLICIT_TOML = """
[sequence]
name = "two-tr-ir-bssfp"
blocks = [
  { type = "inversion" },
  { type = "pulse", flip_angle_deg = 22.5, phase_deg = 180, duration = 0.0009 },
  { type = "free", time = 0.00135 },
  { type = "pulse", flip_angle_deg = 45, duration = 0.0009 },
  { type = "free", time = 0.00135 },
  { type = "readout" },
  { type = "free", time = 0.00225 },
  { type = "pulse", flip_angle_deg = 45, phase_deg = 180, duration = 0.0009, bwtp = 3.5 },
  { type = "free", time = 0.00135 },
  { type = "readout" },
  { type = "spoiler" },
]
"""


def test_load_named_protocol_from_toml_and_json(tmp_path):
    expected = protocols.ir_bssfp(TR, TE, FLIP, 12, SINC)
    toml_file = tmp_path / "ir-bssfp.toml"
    toml_file.write_text(NAMED_TOML)
    json_file = tmp_path / "ir-bssfp.json"
    json_file.write_text(json.dumps({"type": "ir-bssfp", "tr": TR, "te": TE,
                                     "flip_angle_deg": 45, "repetitions": 12,
                                     "rf_duration": 0.0009, "bwtp": 3.5, "shape": "sinc"}))
    assert protocols.load(toml_file) == expected
    assert protocols.load(json_file) == expected


def test_load_explicit_blocks_from_toml_and_json(tmp_path):
    """Explicit blocks of two IR-bSSFP TRs simulate like the builder's sequence."""
    toml_file = tmp_path / "blocks.toml"
    toml_file.write_text(EXPLICIT_TOML)
    import tomllib

    json_file = tmp_path / "blocks.json"
    json_file.write_text(json.dumps(tomllib.loads(EXPLICIT_TOML)))
    from_toml, from_json = protocols.load(toml_file), protocols.load(json_file)
    assert from_toml == from_json
    assert from_toml.name == "two-tr-ir-bssfp" and from_toml.n_readouts == 2
    assert isinstance(from_toml.blocks[-1], Spoiler)
    tissue = Tissue.from_times([1.0, 0.5], [0.1, 0.04], off_resonance=[0.0, 60.0])
    built = simulate(protocols.ir_bssfp(TR, TE, FLIP, 2, SINC), tissue)
    loaded = simulate(from_toml, tissue)
    assert np.max(np.abs(loaded.signal - built.signal)) < 1e-10
    assert np.max(np.abs(loaded.sensitivity - built.sensitivity)) < 1e-9


@pytest.mark.parametrize("spec, expected", [
    ({"type": "flash", "tr": 5e-3, "te": 2e-3, "flip_angle_deg": 8, "repetitions": 3,
      "shape": "hard", "rf_duration": 0.0},
     protocols.flash(5e-3, 2e-3, np.radians(8.0), 3, PulseShape("hard", 0.0))),
    ({"type": "multi-echo-se", "echo_spacing": 0.01, "echoes": 4, "shape": "hard",
      "rf_duration": 0.0}, protocols.multi_echo_spin_echo(0.01, 4)),
])
def test_from_dict_builds_named_protocols(spec, expected):
    assert protocols.from_dict(spec) == expected


@pytest.mark.parametrize("text, suffix, words", [
    ('[sequence]\ntype = "ir-bssfp"\nte = 0.002\nflip_angle_deg = 45\nrepetitions = 5\n',
     ".toml", ["'tr'", "missing"]),
    ('{"type": "spiral", "tr": 0.005}', ".json", ["unknown sequence type", "spiral"]),
    ('{"blocks": [{"type": "gradient"}, {"type": "readout"}]}', ".json",
     ["block 0", "gradient"]),
    ('[sequence\ntype = ', ".toml", ["cannot read"]),
    ('{"type": "ir-bssfp", "tr": 0.003, "te": 0.004, "flip_angle_deg": 45, "repetitions": 5}',
     ".json", ["TE", "longer than TR"]),
])
def test_bad_sequence_files_raise_readable_errors(tmp_path, text, suffix, words):
    path = tmp_path / f"sequence{suffix}"
    path.write_text(text)
    with pytest.raises(SequenceError) as error:
        protocols.load(path)
    assert_readable(error, *words, path=path)


def test_missing_sequence_file_raises_sequence_error(tmp_path):
    with pytest.raises(SequenceError) as error:
        protocols.load(tmp_path / "absent.toml")
    assert_readable(error, "cannot read", path=tmp_path / "absent.toml")


def test_explicit_block_without_flip_angle_is_named(tmp_path):
    path = tmp_path / "blocks.json"
    path.write_text('{"blocks": [{"type": "pulse", "duration": 0.001}, {"type": "readout"}]}')
    with pytest.raises(SequenceError) as error:
        protocols.load(path)
    assert_readable(error, "flip_angle_deg", "missing", path=path)
