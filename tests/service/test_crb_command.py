"""``blochmap crb`` end to end: a sequence file or the built-in --seq options → table and CSV of
Cramér–Rao bounds; bad input is one line and exit status 2."""
import csv

import h5py
import numpy as np
import pytest

from blochmap.service import crb_command, simulate_command
from blochmap.service.cli import main
from blochmap.solver import crb, protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

from helpers.sequence_files import ir_bssfp_toml

SEQUENCE_TOML = ir_bssfp_toml(200)
TUBES = ["--t1", "0.8,1.4", "--t2", "0.05,0.2"]
BUILT_IN = ["--seq", "ir-bssfp", "--hard-pulses", "--repetitions", "300", "--fa", "45"]


@pytest.fixture
def sequence_file(tmp_path):
    path = tmp_path / "ir-bssfp.toml"
    path.write_text(SEQUENCE_TOML)
    return path


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_sequence_file_table_and_csv_hold_the_bounds_of_the_solver(sequence_file, tmp_path,
                                                                   capsys):
    """The CSV is the solver's bound for σ = 0.02 per real/imaginary part of each readout."""
    out = tmp_path / "crb.csv"
    assert main(["crb", str(sequence_file), *TUBES, "--noise", "0.02", "--m0", "2",
                 "--csv", str(out)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert "B1 = 1 known" in table[0] and "200 readouts" in table[0]
    assert "CRB T1 [s]" in table[2] and "CRB B1" not in table[2]
    assert len(table) == 5 and table[3].split()[:2] == ["0.8", "0.05"]
    rows = _rows(out)
    assert [float(row["t1_s"]) for row in rows] == [0.8, 1.4]
    sequence = protocols.ir_bssfp(0.0045, 0.00225, np.radians(45), 200,
                                  PulseShape("sinc", 0.0009, 3.5))
    tissue = Tissue.from_times([0.8, 1.4], [0.05, 0.2], 2.0)
    parameters = crb.parameters_for(False)
    jacobian = crb.time_jacobian(simulate(sequence, tissue).sensitivity, tissue, parameters)
    expected = crb.cramer_rao(jacobian, crb.parameter_values(tissue, parameters), 0.02,
                              parameters)
    for column, name in enumerate(["crb_t1_s", "crb_t2_s", "crb_m0"]):
        np.testing.assert_allclose([float(row[name]) for row in rows],
                                   expected.bounds[:, column], rtol=1e-12)
    np.testing.assert_allclose([float(row["relative_crb_t2"]) for row in rows],
                               expected.bounds[:, 1] / [0.05, 0.2], rtol=1e-12)
    assert all(float(row["smallest_singular_value"]) > 0.1 for row in rows)  # B1 fixed
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_constant_flip_angle_with_b1_names_the_null_direction(tmp_path, capsys):
    out = tmp_path / "crb.csv"
    assert main(["crb", *BUILT_IN, *TUBES, "--b1", "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert "B1 = 1 estimated" in text and "CRB B1" in text
    notes = [line for line in text.splitlines() if line.startswith("voxel")]
    assert len(notes) == 2 and all("+1 % T2" in line and "B1" in line for line in notes)
    rows = _rows(out)
    assert all(float(row["smallest_singular_value"]) < 1e-3 for row in rows)
    assert all(float(row["relative_crb_b1"]) > 1 for row in rows)  # B1 unknown to > 100 %


def test_sine_train_encodes_b1_and_frames_reproduce_the_documented_null(tmp_path, capsys):
    sine, frames = tmp_path / "sine.csv", tmp_path / "frames.csv"
    assert main(["crb", *BUILT_IN, "--fa-sine", "25,300,1", *TUBES, "--b1",
                 "--csv", str(sine)]) == 0
    assert main(["crb", *BUILT_IN, *TUBES, "--b1", "--frame", "20", "--csv", str(frames)]) == 0
    assert "15 frames of 20 readouts" in capsys.readouterr().out
    assert all(float(row["smallest_singular_value"]) > 1e-2 for row in _rows(sine))
    assert all(float(row["smallest_singular_value"]) < 3e-5 for row in _rows(frames))


def test_grid_gives_every_combination(tmp_path, capsys):
    out = tmp_path / "grid.csv"
    assert main(["crb", *BUILT_IN[:4], "50", *BUILT_IN[5:], "--t1", "0.8,1.4", "--t2",
                 "0.05,0.1,0.2", "--grid", "--csv", str(out)]) == 0
    pairs = [(float(row["t1_s"]), float(row["t2_s"])) for row in _rows(out)]
    assert pairs == [(t1, t2) for t1 in (0.8, 1.4) for t2 in (0.05, 0.1, 0.2)]


def test_simulate_shares_the_fa_sine_option(tmp_path):
    """``blochmap simulate --fa-sine`` builds the same per-TR train (one sequence-option code)."""
    out = tmp_path / "sim.h5"
    assert main(["simulate", *BUILT_IN[:4], "40", *BUILT_IN[5:], "--fa-sine", "20,40,1",
                 "--t1", "1.0", "--t2", "0.1", "-o", str(out)]) == 0
    angles = np.radians(45 + 20 * np.sin(2 * np.pi * np.arange(40) / 40))
    expected = simulate(protocols.ir_bssfp(0.0045, 0.00225, angles, 40, PulseShape("hard", 0.0)),
                        Tissue.from_times([1.0], [0.1])).signal
    with h5py.File(out) as file:
        np.testing.assert_allclose(file["signal"][0, 0], expected[0], atol=1e-12)


BAD_INPUT = [
    (["MISSING", *TUBES], "missing.toml"),
    ([*TUBES[:1], "0.8,0", *TUBES[2:]], "--t1 must be positive"),
    (["--t1", "-1", "--t2", "0.05"], "--t1 must be positive"),
    (["--t1", "0.8,abc", "--t2", "0.05"], "--t1 takes comma-separated seconds"),
    (["--t1", "0.8,1.1,1.4", "--t2", "0.05,0.2"], "3 values and --t2 2"),
    ([*TUBES, "--noise", "0"], "--noise must be a positive number"),
    ([*TUBES, "--noise", "-0.01"], "--noise must be a positive number"),
    ([*TUBES, "--m0", "0"], "--m0 must be a positive number"),
    ([*TUBES, "--frame", "0"], "--frame must be"),
    ([*TUBES, "--frame", "1000"], "--frame 1000 is more than"),
    (["SEQUENCE", *TUBES, "--fa-sine", "25,300"], "--fa-sine applies to a built-in --seq"),
    (["SEQUENCE", *TUBES, "--tr", "0.01", "--repetitions", "5"],
     "defines the sequence; --tr, --repetitions apply to a built-in --seq only, remove them"),
    ([*TUBES, "--b1-value", "nan"], "--b1-value must be a positive number"),
    ([*TUBES, "--tr", "nan"], "--tr must be positive seconds"),
    ([*TUBES, "--spins", "0"], "--spins must be a whole number >= 1"),
    ([*TUBES, "--kss", "inf"], "--kss must be a positive factor"),
    ([*TUBES, "--seq", "flash", "--fa-sine", "25,300"], "--fa-sine needs --seq ir-bssfp"),
    ([*TUBES, "--fa", "400"], "--fa must be a flip angle"),
    ([*TUBES, "--csv", "NO-DIRECTORY/crb.csv"], "the directory of --csv"),
]


@pytest.mark.parametrize("arguments, words", BAD_INPUT)
def test_bad_input_is_one_line_and_exit_2(arguments, words, sequence_file, tmp_path, capsys):
    replace = {"MISSING": str(tmp_path / "missing.toml"), "SEQUENCE": str(sequence_file)}
    arguments = [replace.get(a, a).replace("NO-DIRECTORY", str(tmp_path / "none"))
                 for a in arguments]
    if not any(a.endswith(".toml") for a in arguments):  # built-in, 20 TRs (its own --seq)
        arguments = [*BUILT_IN[2 if "--seq" in arguments else 0:4], "20", *arguments]
    assert main(["crb", *arguments]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error: "), captured.err
    assert words in lines[0] and "Traceback" not in captured.err
    assert not (tmp_path / "none").exists()


def test_the_csv_may_not_name_the_sequence_file_or_a_directory(sequence_file, tmp_path, capsys,
                                                               monkeypatch):
    """``crb SEQ.json --csv SEQ.json`` replaced the sequence file with the CSV (exit 0)."""
    monkeypatch.setattr(crb_command, "simulate", None)  # refused before any simulation
    for csv_path, words in ((sequence_file, "--csv is the input"),
                            (tmp_path, "--csv names a directory")):
        assert main(["crb", str(sequence_file), *TUBES, "--csv", str(csv_path)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], lines
    assert sequence_file.read_text() == SEQUENCE_TOML
    assert sorted(tmp_path.iterdir()) == [sequence_file]


@pytest.mark.parametrize("arguments, words", [
    ([*BUILT_IN[:2], "--repetitions", "1000000000", *TUBES],
     "the bounds of 2 voxels × 1000000000 TRs needs about"),
    ([*BUILT_IN[:2], "--repetitions", "100000", "--frame", "2", *TUBES],
     "the bounds of 2 voxels × 100000 TRs needs about"),
    (["--t1", ",".join(["1"] * 100000), "--t2", ",".join(["0.1"] * 1000), "--grid"],
     "the bounds of 100000000 voxels"),
], ids=["repetitions", "frame-binning", "grid"])
def test_sizes_beyond_the_memory_are_refused_before_allocating(arguments, words, capsys,
                                                               monkeypatch):
    """crb --repetitions 1000000000 grew without bound; the frame binning is (F, n) complex."""
    monkeypatch.setattr(crb_command, "simulate", None)
    monkeypatch.setattr(simulate_command, "available_memory", lambda: 4 * 2 ** 30)
    assert main(["crb", *arguments]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "but 4 GiB are available" in lines[0], lines


def test_a_sequence_file_is_sized_after_reading_and_memory_errors_are_one_line(
        sequence_file, capsys, monkeypatch):
    monkeypatch.setattr(simulate_command, "available_memory", lambda: 1000)
    assert main(["crb", str(sequence_file), *TUBES]) == 2
    assert "the bounds of 2 voxels × 200 readouts needs about" in capsys.readouterr().err
    monkeypatch.undo()

    def exhausted(*args, **kwargs):
        raise MemoryError()
    monkeypatch.setattr(crb_command, "simulate", exhausted)
    assert main(["crb", str(sequence_file), *TUBES]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [lines[0]] and "the bounds of 2 voxels: out of memory" in lines[0]


def test_crb_takes_its_options_as_simulate_and_reconstruct_spell_them(sequence_file, tmp_path,
                                                                      capsys):
    """A new user's walkthrough: crb --seq-file was unknown, --estimate-b1 (reconstruct's) too,
    and --t1 refused simulate's min:max:N."""
    plain, spelled = tmp_path / "plain.csv", tmp_path / "spelled.csv"
    assert main(["crb", str(sequence_file), "--t1", "0.5,1.0,1.5", "--t2", "0.1", "--b1",
                 "--csv", str(plain)]) == 0
    assert main(["crb", "--seq-file", str(sequence_file), "--t1", "0.5:1.5:3", "--t2", "0.1",
                 "--estimate-b1", "--csv", str(spelled)]) == 0
    assert _rows(plain) == _rows(spelled)
    capsys.readouterr()
    assert main(["crb", str(sequence_file), "--seq-file", str(tmp_path / "other.toml"),
                 *TUBES]) == 2
    assert "two sequence files" in capsys.readouterr().err
    same = ["--t1", "1.0", "--t2", "0.1"]  # one file, spelt two ways
    assert main(["crb", str(sequence_file), "--seq-file",
                 str(sequence_file.parent / "." / sequence_file.name), *same]) == 0
    assert main(["crb", *BUILT_IN[:4], "20", "--t1", "0.5:1.5:0", "--t2", "0.1"]) == 2
    assert "N (the number of values) must be at least 1" in capsys.readouterr().err


def test_t2_longer_than_t1_is_computed_with_a_note(sequence_file, capsys):
    assert main(["crb", str(sequence_file), "--t1", "1.0", "--t2", "0.1,2.0"]) == 0
    assert "note: T2 > T1 in 1 of the 2 voxels" in capsys.readouterr().err
    assert main(["crb", str(sequence_file), *TUBES]) == 0
    assert "T2 > T1" not in capsys.readouterr().err


def test_a_spoiled_sequence_holds_t2_fixed_as_reconstruct_does(tmp_path, capsys):
    """IR-FLASH does not encode T2: with T2 free the M0 bound read 23–78 % (BART-made data's
    protocol, TR 3 ms, 8°); with T2 fixed, as reconstruct fits it, 0.5–0.8 %."""
    out = tmp_path / "crb.csv"
    assert main(["crb", "--seq", "ir-flash", "--tr", "0.003", "--te", "0.0015", "--fa", "8",
                 "--rf-duration", "0.0006", "--bwtp", "2", "--repetitions", "600", "--frame",
                 "20", "--t1", "0.2,1.2", "--t2", "0.05,0.1", "--csv", str(out)]) == 0
    captured = capsys.readouterr()
    assert "does not encode T2" in captured.err and "CRB T2" not in captured.out
    rows = _rows(out)
    assert [float(row["t2_s"]) for row in rows] == [0.05, 0.1]
    assert all(float(row["relative_crb_m0"]) < 0.02 for row in rows)
    assert "relative_crb_t2" not in rows[0]
    assert main(["crb", "--seq", "flash", "--tr", "0.003", "--te", "0.0015", "--fa", "8",
                 "--repetitions", "50", "--t1", "0.2", "--t2", "2.0"]) == 0
    assert "T2 > T1" not in capsys.readouterr().err  # T2 held fixed: no study of it to check


def test_a_known_off_resonance_changes_the_bounds_near_a_band(tmp_path, capsys):
    """--off-resonance-hz [Hz] simulates the voxels at Δω = 2π·Δf (known, as reconstruct
    --b0-map): IR-bSSFP's T1 bound grows near the band at 1/(2·TR) = 111 Hz (3× at 100 Hz)."""
    sinc = ["--seq", "ir-bssfp", "--tr", "0.0045", "--te", "0.00225", "--fa", "45",
            "--rf-duration", "0.0009", "--bwtp", "3.5", "--repetitions", "400", "--frame", "20",
            "--t1", "1.0", "--t2", "0.1", "--noise", "0.01"]
    rows = {}
    for hz in ("0", "100"):
        out = tmp_path / f"crb{hz}.csv"
        assert main(["crb", *sinc, "--off-resonance-hz", hz, "--csv", str(out)]) == 0
        rows[hz] = _rows(out)[0]
    assert float(rows["100"]["off_resonance_hz"]) == 100.0
    assert float(rows["100"]["relative_crb_t1"]) > 2 * float(rows["0"]["relative_crb_t1"])
    assert "Δf = 100 Hz known" in capsys.readouterr().out
    assert main(["crb", *sinc, "--off-resonance-hz", "nan"]) == 2
    assert "--off-resonance-hz must be a finite frequency in Hz" in capsys.readouterr().err
