"""``blochmap simulate`` end to end (service/simulate_command.py): the file it streams tile by
tile equals the engine's in-memory result, and bad input is one line before any work."""
import numpy as np
import pytest

from blochmap.service import io, simulate_command
from blochmap.service.cli import main
from blochmap.solver.parameters import Tissue
from blochmap.solver.protocols import ir_bssfp
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

from helpers.sequence_files import ir_bssfp_toml

OPTIONS = ["--seq", "ir-bssfp", "--tr", "0.0045", "--te", "0.00225", "--fa", "45",
           "--rf-duration", "0.001", "--bwtp", "4", "--repetitions", "20"]


def test_tiles_streamed_to_the_file_equal_the_in_memory_simulation(tmp_path, monkeypatch):
    """A 9 × 9 grid in tiles of 64 voxels (the smallest tile): the second tile starts inside a
    T2 row.  The file holds what simulate() returns for the same tiles (CVODE's steps depend on
    the tile, so other tiles agree to the integration tolerance only)."""
    monkeypatch.setattr(simulate_command, "TILE_BYTES", 1)
    assert simulate_command._tile_size(20) == 64
    output = tmp_path / "sim.h5"
    assert main(["simulate", *OPTIONS, "--t1", "0.5:2:9", "--t2", "0.03:0.3:9",
                 "-o", str(output)]) == 0
    back = io.read_simulation(output)
    t1, t2 = np.meshgrid(np.linspace(0.5, 2, 9), np.linspace(0.03, 0.3, 9), indexing="ij")
    sequence = ir_bssfp(0.0045, 0.00225, np.radians(45), 20, PulseShape("sinc", 0.001, 4))
    expected = simulate(sequence, Tissue.from_times(t1.ravel(), t2.ravel()), tile_size=64)
    np.testing.assert_allclose(back["signal"], expected.signal.reshape(9, 9, 20), rtol=0,
                               atol=1e-12)
    for name, values in expected.sensitivities().items():
        np.testing.assert_allclose(back["sensitivity"][name], values.reshape(9, 9, 20), rtol=0,
                                   atol=1e-12 * np.abs(values).max())
    assert back["attrs"]["tr_s"] == 0.0045 and back["attrs"]["flip_angle_deg"] == 45


def test_an_unwritable_output_is_one_line_before_any_simulation(tmp_path, capsys, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("no simulation for an output that cannot be written")
    monkeypatch.setattr(simulate_command, "simulate_tiles", refuse)
    assert main(["simulate", *OPTIONS, "--t1", "1.0", "--t2", "0.1",
                 "-o", str(tmp_path / "missing" / "sim.h5")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith("blochmap: error:") and "missing" in errors[0]


@pytest.mark.parametrize("option, words", [(["--t1", "-1"], "--t1 must be positive"),
                                           (["--fa", "400"], "--fa must be a flip angle")])
def test_bad_values_are_one_line(tmp_path, capsys, option, words):
    arguments = ["simulate", *OPTIONS, "--t1", "1.0", "--t2", "0.1", "-o", str(tmp_path / "s.h5")]
    name = option[0]
    arguments[arguments.index(name) + 1] = option[1]
    assert main(arguments) == 2
    assert words in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# --- what a campaign found (December 2026): outputs, sizes, values, sequence files, help -----

SEQUENCE_TOML = ir_bssfp_toml(10)


def _one_line(capsys) -> str:
    """The one stderr line of a refused command (no traceback)."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error: "), err
    return lines[0]


@pytest.fixture
def no_simulation(monkeypatch):
    """Any simulation is a test failure: the refusals must come before the work."""
    def refuse(*args, **kwargs):
        raise AssertionError("simulated although the input is refused")
    monkeypatch.setattr(simulate_command, "simulate_tiles", refuse)


def test_an_output_naming_the_sequence_file_or_a_directory_is_refused(tmp_path, capsys,
                                                                      no_simulation):
    """``-o`` equal to ``--seq-file`` replaced the sequence file (exit 0); ``-o DIRECTORY``
    failed only after the simulation."""
    sequence = tmp_path / "v1.toml"
    sequence.write_text(SEQUENCE_TOML)
    assert main(["simulate", "--seq-file", str(sequence), "-o", str(sequence)]) == 2
    assert "-o is the input" in _one_line(capsys)
    assert main(["simulate", "--seq-file", str(sequence), "-o", f"{tmp_path}/./v1.toml"]) == 2
    assert "replace the input" in _one_line(capsys)
    assert main(["simulate", *OPTIONS, "-o", str(tmp_path)]) == 2
    assert "-o names a directory" in _one_line(capsys)
    assert sequence.read_text() == SEQUENCE_TOML and sorted(tmp_path.iterdir()) == [sequence]


@pytest.mark.parametrize("arguments, words", [
    (["--repetitions", "1000000000"], ["1×1 tissues × 1000000000 TRs", "of memory but"]),
    (["--t1", "0.5:2:100000", "--t2", "0.01:1:100000"], ["100000×100000 tissues",
                                                          "of memory but"]),
    (["--t1", "0.5:2:1000000000000"], ["1000000000000×1 tissues"]),
    (["--spins", "100000000"], ["needs about", "--spins"]),
], ids=["repetitions", "grid", "huge-range", "spins"])
def test_sizes_beyond_the_memory_are_refused_before_allocating(arguments, words, tmp_path,
                                                               capsys, no_simulation):
    """--repetitions 1000000000 grew to 23 GB and a 100000² grid was a 74.5 GiB traceback."""
    assert main(["simulate", *arguments, "-o", str(tmp_path / "s.h5")]) == 2
    line = _one_line(capsys)
    assert "needs about" in line and "are available" in line
    for word in words:
        assert word in line, line
    assert not list(tmp_path.iterdir())


def test_the_estimate_is_compared_with_the_available_memory_and_disk(tmp_path, capsys,
                                                                     monkeypatch, no_simulation):
    output = str(tmp_path / "s.h5")
    monkeypatch.setattr(simulate_command, "available_memory", lambda: 2 ** 20)
    assert main(["simulate", *OPTIONS, "--t1", "0.5:2:100", "--t2", "0.01:1:100",
                 "-o", output]) == 2
    assert "but 1 MiB are available" in _one_line(capsys)
    monkeypatch.undo()
    disk = type("Usage", (), {"free": 10 ** 6})
    monkeypatch.setattr(simulate_command.shutil, "disk_usage", lambda path: disk)
    monkeypatch.setattr(simulate_command, "simulate_tiles", None)
    assert main(["simulate", *OPTIONS, "--t1", "0.5:2:100", "--t2", "0.01:1:100",
                 "-o", output]) == 2
    line = _one_line(capsys)
    assert "100×100 tissues × 20 readouts writes about 15.3 MiB" in line  # 5 complex arrays
    assert f"{tmp_path} has 0.954 MiB free" in line
    assert not list(tmp_path.iterdir())


def test_running_out_of_memory_during_the_work_is_one_line(tmp_path, capsys, monkeypatch):
    def exhausted(*args, **kwargs):
        yield from ()
        raise MemoryError()
    monkeypatch.setattr(simulate_command, "simulate_tiles", exhausted)
    assert main(["simulate", *OPTIONS, "-o", str(tmp_path / "s.h5")]) == 2
    assert "simulating 1×1 tissues × 20 readouts: out of memory" in _one_line(capsys)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("option, value, words", [
    ("--off-resonance", "nan", "--off-resonance must be a finite number of rad/s, got nan"),
    ("--off-resonance", "inf", "--off-resonance must be a finite"),
    ("--t1", "nan", "--t1 must be positive seconds, got nan"),
    ("--t2", "0.01:inf:3", "--t2 must be positive seconds, got inf"),
    ("--b1", "nan", "--b1 must be positive"),
    ("--tr", "nan", "--tr must be positive seconds"),
    ("--te", "-0.001", "--te must be seconds >= 0"),
    ("--rf-duration", "inf", "--rf-duration must be seconds >= 0"),
    ("--bwtp", "0", "--bwtp must be a positive number"),
    ("--rf-window", "nan", "--rf-window must lie in [0, 1)"),
    ("--spins", "0", "--spins must be a whole number >= 1"),
    ("--slice-thickness", "nan", "--slice-thickness must be positive metres"),
    ("--kss", "-1", "--kss must be a positive factor"),
])
def test_every_numeric_option_is_checked_in_one_line(option, value, words, tmp_path, capsys,
                                                     no_simulation):
    """--off-resonance nan was a ValueError traceback from the tissue parameters."""
    assert main(["simulate", *_with(option, value), "-o", str(tmp_path / "s.h5")]) == 2
    assert words in _one_line(capsys)


def _with(option: str, value: str) -> list:
    """OPTIONS with ``option`` set to ``value`` (an option may be given only once)."""
    options = list(OPTIONS)
    if option in options:
        options[options.index(option) + 1] = value
        return options
    return [*options, option, value]


def test_options_the_sequence_file_defines_are_refused_with_it(tmp_path, capsys, no_simulation):
    """--tr 0.01 --fa 10 --repetitions 5 with --seq-file were ignored without a word."""
    sequence = tmp_path / "ok.toml"
    sequence.write_text(SEQUENCE_TOML)
    assert main(["simulate", "--seq-file", str(sequence), "--tr", "0.01", "--fa", "10",
                 "--repetitions", "5", "-o", str(tmp_path / "s.h5")]) == 2
    assert (f"{sequence}: the sequence file defines the sequence; --tr, --fa, --repetitions "
            "apply to a built-in --seq only, remove them") in _one_line(capsys)
    assert main(["simulate", "--seq-file", str(sequence), "--seq", "ir-bssfp",
                 "-o", str(tmp_path / "s.h5")]) == 2
    assert "--seq applies to a built-in --seq only, remove it" in _one_line(capsys)


def test_a_sequence_file_takes_hard_pulses_and_the_tissue_options(tmp_path):
    sequence = tmp_path / "ok.toml"
    sequence.write_text(SEQUENCE_TOML)
    output = tmp_path / "s.h5"
    assert main(["simulate", "--seq-file", str(sequence), "--hard-pulses", "--t1", "0.8",
                 "--off-resonance", "20", "-o", str(output)]) == 0
    back = io.read_simulation(output)
    assert back["signal"].shape == (1, 1, 10) and back["attrs"]["hard_pulses"]


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for default in ("sequence type (default ir-bssfp)", "[s] (default 0.0045)",
                    "(default 0.00225)", "flip angle [deg] (default 45)",
                    "(default 0.0009)", "(default 3.5)", "(default 0.46)",
                    "number of TRs (default 500)", "T1 [s] (default 1.0)",
                    "T2 [s] (default 0.1)", "(default reuse)", "(default 0.005)"):
        assert default in text, default


def test_the_flip_angle_attribute_is_the_value_given(tmp_path):
    """--fa 6 was stored as 6.000000000000001 (through radians)."""
    output = tmp_path / "s.h5"
    arguments = [*OPTIONS, "-o", str(output)]
    arguments[arguments.index("--fa") + 1] = "6"
    assert main(["simulate", *arguments]) == 0
    assert io.read_simulation(output)["attrs"]["flip_angle_deg"] == 6.0


def test_a_balanced_ssfp_tr_of_seconds_warns(capsys):
    """--tr 4.5 (milliseconds meant) simulated a 37-minute train without a word."""
    import argparse

    from blochmap.service.simulate_command import SEQUENCE_DEFAULTS, check_sequence_args

    args = argparse.Namespace(**{**SEQUENCE_DEFAULTS, "tr": 4.5, "te": 2.25})
    check_sequence_args(args)
    assert "--tr 4.5 s is long for ir-bssfp" in capsys.readouterr().err
    check_sequence_args(argparse.Namespace(**SEQUENCE_DEFAULTS))
    assert capsys.readouterr().err == ""
