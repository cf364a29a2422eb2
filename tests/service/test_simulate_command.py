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
