"""A measured off-resonance (B0) map (``reconstruct --b0-map``, config ``b0_file``).

The data are not blochmap's own simulation: the tube signals come from exact matrix exponentials
with each tube's off-resonance (tests/helpers/exact, the sinc pulse in 200 pieces), their
k-space from the phantom's analytic disc transforms.  Without the map the bSSFP signal's
dependence on Δf biases T2 (−10.5 % at ±25 Hz on 32², docs/reconstruction.md, "Off-resonance");
with it every tube is back within 1 % T1 and 2 % T2.
"""
import dataclasses

import h5py
import numpy as np
import pytest
from helpers import exact

from blochmap.service import io
from blochmap.service.cli import main
from blochmap.service.errors import InputError
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.reconstruct import measured_b0

SPREAD = 25.0  #: the tubes' off-resonance runs from −SPREAD to +SPREAD [Hz]


def off_resonant_phantom(size: int, spread: float):
    """(raw, truth, B0 map [Hz]) of the default tubes, tube k at its own Δf."""
    sequence = SequenceSpec()
    spec = PhantomSpec(image_size=size, sequence=sequence, noise=0.01)
    offsets = np.linspace(-spread, spread, len(spec.t1))
    envelope = exact.sinc_envelope(sequence.rf_duration, sequence.bwtp, sequence.rf_window)

    def signals(t1, t2, b1):
        return np.stack([exact.ir_bssfp(exact.Isochromat(1 / a, 1 / b, 2 * np.pi * offset, c),
                                        sequence.tr, sequence.te, sequence.flip_angle,
                                        sequence.repetitions, envelope, sequence.rf_duration,
                                        steps=200)
                         for a, b, c, offset in zip(t1, t2, b1, offsets)])
    raw, truth = make_phantom(spec, signal_fn=signals)
    b0 = np.zeros(raw.image_shape)
    for tube, offset in enumerate(offsets, start=1):
        b0[truth["label"] == tube] = offset
    return raw, truth, b0


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    folder = tmp_path_factory.mktemp("b0")
    raw, truth, b0 = off_resonant_phantom(32, SPREAD)
    io.write_native(folder / "scan.h5", raw)
    with h5py.File(folder / "b0.h5", "w") as file:
        file["B0"] = np.where(truth["label"] > 0, b0, np.nan)  # masked outside the tubes
    return folder, truth


def tube_errors(maps, truth):
    """Per-tube median relative errors (T1, T2) on the interior pixels, in tube order."""
    rows = []
    for tube in np.unique(truth["interior"][truth["interior"] > 0]):
        inside = truth["interior"] == tube
        rows.append([np.median(maps[name][inside]) / np.median(truth[name][inside]) - 1
                     for name in ("T1", "T2")])
    return np.array(rows)


@pytest.mark.slow
def test_a_measured_b0_map_removes_the_off_resonance_bias(scan, capsys):
    folder, truth = scan
    assert main(["reconstruct", str(folder / "scan.h5"), "-o", str(folder / "plain.h5")]) == 0
    assert main(["reconstruct", str(folder / "scan.h5"), "--b0-map", str(folder / "b0.h5"),
                 "-o", str(folder / "b0maps.h5"), "--nifti", str(folder / "nii")]) == 0
    log = capsys.readouterr().err
    assert "off-resonance fixed to the measured B0 map" in log and "-25 … +25 Hz" in log
    assert "no value (NaN) in" in log  # the support reaches beyond the tubes' masked map
    plain = tube_errors(io.read_maps(folder / "plain.h5"), truth)
    fixed = tube_errors(io.read_maps(folder / "b0maps.h5"), truth)
    assert plain[[0, -1], 1].max() < -0.05  # ±25 Hz: T2 biased low without the map
    assert np.abs(fixed[:, 0]).max() < 0.01 and np.abs(fixed[:, 1]).max() < 0.02
    config = io.read_maps_attributes(folder / "b0maps.h5")["config"]
    assert config["b0_file"] == str((folder / "b0.h5").resolve())
    used = io.read_maps(folder / "b0maps.h5")  # the Δf the model used, stored beside the maps
    assert used["attrs"]["units"]["B0"] == "Hz" and "B0" not in io.read_maps(folder / "plain.h5")
    tubes = truth["label"] > 0
    np.testing.assert_allclose(used["B0"][tubes], io.read_b0_map(folder / "b0.h5", (32, 32))[tubes],
                               rtol=1e-6)
    assert (folder / "nii" / "B0.nii.gz").is_file()


def test_the_map_is_checked_on_the_support():
    protocol = io.Protocol(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45.0, rf_duration=9e-4,
                           bwtp=3.5, rf_window=0.46, n_repetitions=10, trajectory_kind="radial")
    support = np.zeros((4, 4), bool)
    support[1:3, 1:3] = True
    b0 = np.full((4, 4), np.nan)
    b0[1, 1], b0[2, 2] = 10.0, -20.0
    filled, lines = measured_b0(b0, support, protocol, "b0.h5")
    assert filled[1, 2] in (10.0, -20.0) and not np.isnan(filled).any()
    assert lines[0].startswith("off-resonance fixed to the measured B0 map b0.h5 (-20 … +10 Hz "
                               "on the support, median ")
    assert "no value (NaN) in 2 of the first support's 4 voxels" in lines[1]
    assert len(lines) == 2  # within the passband: no warning
    band = 1 / (2 * protocol.tr)  # 111 Hz: a bSSFP band
    _, lines = measured_b0(np.full((4, 4), band - 2.0), support, protocol, "b0.h5")
    assert any("4 of the 4 support voxels lie within 11.1 Hz of a bSSFP band" in line
               for line in lines)
    in_rad_per_s = np.full((4, 4), 2 * np.pi * 15.0)  # a shimmed slice's 15 Hz, in rad/s
    _, lines = measured_b0(in_rad_per_s, support, protocol, "b0.h5")
    assert any("beyond 1/(4·TR) = 55.56 Hz" in line and "rad/s" in line for line in lines)
    tubes = np.zeros((4, 4))  # the phantom truth's map in rad/s: tubes off, background 0
    tubes[1, 1:3] = 2 * np.pi * 25.0
    _, lines = measured_b0(tubes, support, protocol, "b0.h5")
    assert any("a tenth of the support has |Δf| ≥" in line for line in lines)
    half = np.where(np.arange(4)[None, :] < 2, 5.0, np.nan) * np.ones((4, 1))
    _, lines = measured_b0(half, support, protocol, "b0.h5")
    assert lines[1].startswith("warning: the B0 map has no value (NaN) in 2 of the first")
    spoiled = dataclasses.replace(protocol, sequence_type="FLASH", tr=0.02)
    assert len(measured_b0(np.full((4, 4), 60.0), support, spoiled, "b0.h5")[1]) == 1
    with pytest.raises(InputError, match="scan.h5: the B0 map b0.h5 has no value .* inside the "
                                         "support"):
        measured_b0(np.where(support, np.nan, 5.0), support, protocol, "b0.h5", "scan.h5")
    far = np.where(support, 1e8, 5e9)  # 1e8 Hz: CVODE ran for minutes, then failed
    with pytest.raises(InputError, match=r"b0.h5 \(on the support\) reaches \|Δf\| = 1e\+08 Hz"):
        measured_b0(far, support, protocol, "b0.h5", "scan.h5")
    assert measured_b0(np.where(support, 5.0, 1e9), support, protocol, "b0.h5")[0][1, 1] == 5.0


@pytest.mark.parametrize("arguments", [["simulate", "--off-resonance", "1e15"],
                                       ["crb", "--t1", "1", "--t2", "0.1",
                                        "--off-resonance-hz", "1e12"],
                                       ["phantom", "--off-resonance-hz", "0:2e4"]])
def test_an_off_resonance_no_scanner_reaches_is_refused_first(arguments, tmp_path, capsys):
    output = ["-o", str(tmp_path / "out")] if arguments[0] != "crb" else []
    assert main([*arguments, *output]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "beyond 10000 Hz" in error[0], error
    assert not list(tmp_path.iterdir())


def test_a_b0_map_of_the_wrong_size_is_refused_before_the_work(scan, tmp_path, capsys):
    folder, _ = scan
    with h5py.File(tmp_path / "small.h5", "w") as file:
        file["B0"] = np.zeros((8, 8))
    assert main(["reconstruct", str(folder / "scan.h5"), "--b0-map", str(tmp_path / "small.h5"),
                 "-o", str(tmp_path / "maps.h5")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "the B0 map has shape (8, 8), but the image is (32, 32)" \
        in error
    assert not (tmp_path / "maps.h5").exists()


def test_the_maps_file_may_not_replace_the_b0_map_a_config_names(scan, tmp_path, capsys):
    folder, _ = scan
    (tmp_path / "maps").mkdir()
    with h5py.File(tmp_path / "maps" / "b0.h5", "w") as file:
        file["B0"] = np.zeros((32, 32))
    before = (tmp_path / "maps" / "b0.h5").read_bytes()
    (tmp_path / "run.toml").write_text('[reconstruct]\nb0_file = "maps/b0.h5"\n')
    assert main(["reconstruct", str(folder / "scan.h5"), "--config", str(tmp_path / "run.toml"),
                 "-o", str(tmp_path / "maps" / "b0.h5")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "b0.h5" in error
    assert (tmp_path / "maps" / "b0.h5").read_bytes() == before
