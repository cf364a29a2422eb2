"""Sequence files (TOML/JSON, ``blochmap simulate --seq-file``) read by blochmap.service.io:
the sequences they describe and one readable error line for every bad file."""
import json

import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import Spoiler
from blochmap.solver.simulate import simulate

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3, 3.5, 0.46)


# --- sequence files (blochmap simulate --seq-file) -------------------------------------------------------------------------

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
  { type = "pulse", flip_angle_deg = 22.5, phase_deg = 180, duration = 0.0009, bwtp = 3.5 },
  { type = "free", time = 0.00135 },
  { type = "pulse", flip_angle_deg = 45, duration = 0.0009, bwtp = 3.5 },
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
    assert io.read_sequence_file(toml_file) == expected
    assert io.read_sequence_file(json_file) == expected


def test_load_explicit_blocks_from_toml_and_json(tmp_path):
    """Explicit blocks of two IR-bSSFP TRs simulate like the builder's sequence."""
    toml_file = tmp_path / "blocks.toml"
    toml_file.write_text(EXPLICIT_TOML)
    import tomllib

    json_file = tmp_path / "blocks.json"
    json_file.write_text(json.dumps(tomllib.loads(EXPLICIT_TOML)))
    from_toml, from_json = io.read_sequence_file(toml_file), io.read_sequence_file(json_file)
    assert from_toml == from_json
    assert from_toml.name == "two-tr-ir-bssfp" and from_toml.n_readouts == 2
    assert isinstance(from_toml.blocks[-1], Spoiler)
    tissue = Tissue.from_times([1.0, 0.5], [0.1, 0.04], off_resonance=[0.0, 60.0])
    built = simulate(protocols.ir_bssfp(TR, TE, FLIP, 2, SINC), tissue)
    loaded = simulate(from_toml, tissue)
    assert np.max(np.abs(loaded.signal - built.signal)) < 1e-10
    assert np.max(np.abs(loaded.sensitivity - built.sensitivity)) < 1e-9


@pytest.mark.parametrize("text, suffix, words", [
    ('[sequence]\ntype = "ir-bssfp"\nte = 0.002\nflip_angle_deg = 45\nrepetitions = 5\n',
     ".toml", ["'tr'", "missing"]),
    ('{"type": "spiral", "tr": 0.005}', ".json", ["unknown sequence type", "spiral"]),
    ('{"blocks": [{"type": "gradient"}, {"type": "readout"}]}', ".json",
     ["block 0", "gradient"]),
    ('[sequence\ntype = ', ".toml", ["not valid TOML"]),
    ('{"type": ', ".json", ["not valid JSON"]),
    ('[1, 2]', ".json", ["holds a table", "list"]),
    ('{"type": "ir-bssfp", "tr": 0.003, "te": 0.004, "flip_angle_deg": 45, "repetitions": 5, '
     '"rf_duration": 0.0009, "bwtp": 3.5}', ".json", ["TE", "longer than TR"]),
])
def test_bad_sequence_files_raise_readable_errors(tmp_path, text, suffix, words):
    path = tmp_path / f"sequence{suffix}"
    path.write_text(text)
    with pytest.raises(InputError) as error:
        io.read_sequence_file(path)
    assert_readable(error, *words, path=path)


def test_missing_sequence_file_is_one_line(tmp_path):
    with pytest.raises(InputError) as error:
        io.read_sequence_file(tmp_path / "absent.toml")
    assert_readable(error, "no such sequence file", path=tmp_path / "absent.toml")


def test_explicit_block_without_flip_angle_is_named(tmp_path):
    path = tmp_path / "blocks.json"
    path.write_text('{"blocks": [{"type": "pulse", "duration": 0.001}, {"type": "readout"}]}')
    with pytest.raises(InputError) as error:
        io.read_sequence_file(path)
    assert_readable(error, "flip_angle_deg", "missing", path=path)


# --- what a campaign found accepted silently (December 2026) --------------------------------


@pytest.mark.parametrize("edit, words", [
    (lambda text: text.replace("rf_duration", "rf_duraton"),
     ["unknown field(s) 'rf_duraton'", "did you mean 'rf_duration'?", "known: type"]),
    (lambda text: text.replace("rf_duration = 0.0009\n", ""), ["'rf_duration' is missing"]),
    (lambda text: text.replace("flip_angle_deg = 45", "flip_angle_deg = true"),
     ["'flip_angle_deg'", "not a boolean (true)"]),
    (lambda text: text.replace("repetitions = 12", "repetitions = 400.7"),
     ["'repetitions'", "whole number", "400.7"]),
    (lambda text: text + '\n[[sequence.blocks]]\ntype = "readout"\n',
     ["explicit blocks and the named-sequence field(s)", "either blocks or a named sequence"]),
    (lambda text: text + "\n[reconstruct]\nsteps = 3\n", ["besides the [sequence] table"]),
    (lambda text: text + "tr = 0.005\n", ["not valid TOML"]),
], ids=["misspelled", "missing-rf-duration", "boolean", "fractional-count", "named-and-blocks",
        "other-table", "key-twice"])
def test_toml_sequence_files_refuse_what_was_ignored_or_defaulted(tmp_path, edit, words):
    """A misspelled field made the pulse 1 ms without a word, a missing bwtp became 3.5, true
    became 1°, 400.7 repetitions 400, and [[sequence.blocks]] after a named sequence replaced
    it: now each is one line naming the file and the field."""
    path = tmp_path / "sequence.toml"
    path.write_text(edit(NAMED_TOML))
    with pytest.raises(InputError) as error:
        io.read_sequence_file(path)
    assert_readable(error, *words, path=path)


def test_a_byte_order_mark_and_upper_case_suffixes_are_read(tmp_path):
    """A UTF-8 BOM was "Invalid statement" in TOML (and accepted in JSON); .JSON was parsed
    as TOML."""
    expected = protocols.ir_bssfp(TR, TE, FLIP, 12, SINC)
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + NAMED_TOML.encode())
    upper = tmp_path / "named.TOML"
    upper.write_text(NAMED_TOML)
    import tomllib

    upper_json = tmp_path / "named.JSON"
    upper_json.write_bytes(b"\xef\xbb\xbf" + json.dumps(tomllib.loads(NAMED_TOML)).encode())
    assert [io.read_sequence_file(p) for p in (bom, upper, upper_json)] == [expected] * 3


@pytest.mark.parametrize("name, content, words", [
    ("sequence.txt", NAMED_TOML.encode(), ["TOML (.toml) or JSON (.json), not .txt"]),
    ("sequence", NAMED_TOML.encode(), ["not a name without suffix"]),
    ("sequence.json", b'{"type": "flash", "type": "bssfp"}', ["not valid JSON",
                                                               "'type' given twice"]),
    ("sequence.toml", NAMED_TOML.replace("# ", "").encode() + "# für\n".encode("latin-1"),
     ["not UTF-8 text", "0xfc"]),
])
def test_unknown_suffixes_and_content_are_one_line(tmp_path, name, content, words):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError) as error:
        io.read_sequence_file(path)
    assert_readable(error, *words, path=path)
