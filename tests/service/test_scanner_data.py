"""Data as scanners write it (issue #10): files from the official ismrmrd writer with noise,
calibration and navigator scans, trimmed/reversed readouts, averages and slices; the receiver
phase convention; protocol tables; noise prewhitening; convergence reporting.

Files are written here with the official ``ismrmrd`` package (not blochmap's writer) from the
shared tubes24 data, whose signals come from exact matrix exponentials (independent code).
"""
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import h5py
import ismrmrd
import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.conditioning import (decide_receiver_phase, lag_one_correlation, prewhiten,
                                           whitening_matrix)
from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom, make_slices
from blochmap.service.pipeline import run_reconstruction
from blochmap.service.frames import organise_frames, receiver_phases
from blochmap.service.reconstruct import reconstruct

from helpers.scanner_files import (SCANNER, SCANNER_PROTOCOL, SCANNER_TRUTH, SHARED, TUBES,
                                   needs_shared, official_file, one_line, quiet, tube_errors)


@pytest.fixture(scope="module")
def tubes():
    if not TUBES.exists():
        pytest.skip(f"shared data not found in {SHARED}")
    return io.read_raw(TUBES)


@needs_shared
def test_official_writer_file_with_noise_calibration_navigator_trim_reverse_average(tubes, tmp_path):
    path = official_file(tmp_path / "scan.h5", tubes, pad=(3, 2), reverse_every=5, averages=2)
    back = io.read_raw(path)
    np.testing.assert_allclose(back.kspace, tubes.kspace, atol=2e-3 * np.abs(tubes.kspace).max())
    np.testing.assert_allclose(back.trajectory, tubes.trajectory, atol=1e-6)
    for name in ("repetition", "inversion", "spoke"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tubes, name))
    assert back.noise_covariance.shape == (3, 3)
    np.testing.assert_allclose(np.diag(back.noise_covariance).real, 2.0, rtol=0.25)  # E|n|² = 2
    assert back.geometry[0].slice_dir == (0.0, 0.0, 1.0)


@needs_shared
def test_two_slices_are_two_problems_in_slice_order(tubes, tmp_path):
    back = io.read_raw(official_file(tmp_path / "two.h5", tubes, slices=2))
    assert back.slice_indices == (0, 1)
    second = back.slice_data(1)
    np.testing.assert_allclose(second.kspace, 2 * tubes.kspace, rtol=1e-5, atol=1e-6)
    assert second.geometry[0].position == pytest.approx((0.0, 0.0, 0.005))
    assert "slice 1" in second.source


@needs_shared
@pytest.mark.parametrize("counter", ["contrast", "phase", "kspace_encode_step_2", "segment"])
def test_counters_without_a_meaning_are_refused(tubes, tmp_path, counter):
    path = official_file(tmp_path / "scan.h5", tubes, extras=False)
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        table["head"]["idx"][counter][::2] = 1
        file["dataset/data"][...] = table
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), f"idx.{counter} varies")


@needs_shared
@pytest.mark.parametrize("edit, words", [
    (lambda table: table["head"].__setitem__("center_sample", 5), ["center_sample 5", "trajectory"]),
    (lambda table: [row.__imul__(1 / 24) for row in table["traj"]], ["normalised", "cycles per FOV"]),
    (lambda table: [row.__imul__(2) for row in table["traj"]],  # per the 2× oversampled FOV
     ["beyond +/-12", "2× oversampled readout (ISMRMRD encodedSpace) (divide it by 2)"]),
    # in 1/mm and rad/m (FOV 200 mm): the hint had said 'multiply by the matrix size, 24', and
    # '5× oversampled readout' for 1/m
    (lambda table: [row.__imul__(1 / 200) for row in table["traj"]],
     ["cycles per mm (multiply by the FOV in mm, 200)"]),
    (lambda table: [row.__imul__(2 * np.pi / 0.2) for row in table["traj"]],
     ["in rad/m (multiply by 0.2/(2π))"]),
])
def test_acquisition_header_checks(tubes, tmp_path, edit, words):
    path = official_file(tmp_path / "scan.h5", tubes, extras=False)
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        edit(table)
        file["dataset/data"][...] = table
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), *words)


# --- protocol tables -----------------------------------------------------------------------------


@needs_shared
def test_a_scanner_file_needs_the_protocol_and_names_every_missing_value():
    with pytest.raises(InputError) as excinfo:
        io.read_raw(SCANNER)
    one_line(excinfo, str(SCANNER), "rf_duration_s, bwtp", "--protocol")
    raw = io.read_raw(SCANNER, SCANNER_PROTOCOL)
    assert (raw.protocol.rf_duration, raw.protocol.bwtp, raw.protocol.sequence_type) == (0.0009, 3.5, "IR-bSSFP")
    assert raw.protocol.tr == pytest.approx(4.5e-3) and raw.protocol.receiver_phase == "auto"


@needs_shared
def test_protocol_values_override_the_header_for_every_format(tubes, tmp_path):
    given = {"flip_angle_deg": 30.0, "receiver_phase": "fixed"}
    io.write_native(tmp_path / "raw.h5", tubes)
    for path in (TUBES, tmp_path / "raw.h5"):
        protocol = io.read_raw(path, given).protocol
        assert (protocol.flip_angle_deg, protocol.receiver_phase, protocol.bwtp) == (30.0, "fixed", 3.5)
    with pytest.raises(InputError) as excinfo:
        io.read_raw(TUBES, {"flip_angle": 30})
    one_line(excinfo, "unknown protocol key", "flip_angle")
    for bad, words in (({"bwtp": -1}, "bwtp must be positive"), ({"receiver_phase": "scanner"}, "one of"),
                       ({"tr_s": "fast"}, "must be a number")):
        with pytest.raises(InputError) as excinfo:
            io.read_raw(TUBES, bad)
        one_line(excinfo, words)


# --- receiver phase ------------------------------------------------------------------------------


def small_phantom(**changes):
    values = dict(image_size=16, n_coils=2, trajectory="radial-single-shot",
                  sequence=SequenceSpec(repetitions=120), noise=0.01)
    spec = PhantomSpec(**{**values, **changes})
    return make_phantom(spec, np.random.default_rng(0))


def as_fixed(raw):
    """The same acquisition as the magnetisation alternates (receiver phase fixed)."""
    phases = receiver_phases(raw)
    kspace = raw.kspace * np.exp(1j * phases)[raw.repetition, None, None]
    return dataclasses.replace(raw, kspace=kspace, protocol=dataclasses.replace(raw.protocol, receiver_phase="auto"))


@needs_shared
def test_the_receiver_phase_is_detected_on_files_of_either_convention(tubes):
    assert decide_receiver_phase(tubes, receiver_phases(tubes)).convention == "fixed"
    scanner = io.read_raw(SCANNER, SCANNER_PROTOCOL)
    decision = decide_receiver_phase(scanner, receiver_phases(scanner))
    assert (decision.convention, decision.how) == ("rf", "detected") and decision.correlation_rf > 0.5
    raw, _ = small_phantom()
    assert raw.protocol.receiver_phase == "rf"
    automatic = dataclasses.replace(raw, protocol=dataclasses.replace(raw.protocol, receiver_phase="auto"))
    assert decide_receiver_phase(automatic, receiver_phases(raw)).convention == "rf"
    assert decide_receiver_phase(as_fixed(raw), receiver_phases(raw)).convention == "fixed"


def test_data_of_either_convention_give_the_same_frames_and_maps():
    raw, _ = small_phantom()
    config = ReconConfig(spokes_per_frame=10)
    rf, fixed = organise_frames(raw, config), organise_frames(as_fixed(raw), config)
    np.testing.assert_allclose(fixed.data, rf.data, rtol=1e-6, atol=1e-7 * np.abs(rf.data).max())
    short = ReconConfig(steps=3, spokes_per_frame=10)
    maps_rf = reconstruct(raw, short, log=quiet).maps
    result = reconstruct(as_fixed(raw), short, log=quiet)
    assert result.receiver_phase == "fixed"
    for name in ("T1", "T2"):
        np.testing.assert_allclose(result.maps[name], maps_rf[name], rtol=1e-4)


def test_a_scanner_file_of_flip_angle_plateaus_gets_the_split_frames(tmp_path):
    """A variable flip-angle train as a converter writes it — the official writer, the per-TR
    angles only in the header's flipAngle_deg, the data not demodulated (receiver fixed) —
    gets the even/odd frames of the in-memory data (service/frames.py), the same values."""
    from blochmap.service.flip_angles import sine_flip_angles

    angles = sine_flip_angles(np.radians(45), np.radians(25), 60, 120, hold=10)
    raw, _ = small_phantom(sequence=SequenceSpec(repetitions=120, flip_angles=angles))
    path = official_file(tmp_path / "vfa.h5", as_fixed(raw), extras=False)
    read = io.read_raw(path)
    np.testing.assert_allclose(read.protocol.flip_angles(), np.degrees(angles), rtol=1e-6)
    expected, frames = organise_frames(raw, ReconConfig()), organise_frames(read, ReconConfig())
    assert "split into even and odd TRs" in frames.binning and frames.binning == expected.binning
    np.testing.assert_array_equal(frames.frame_of_tr, expected.frame_of_tr)
    np.testing.assert_allclose(frames.data, expected.data, rtol=1e-5, atol=1e-6 * np.abs(expected.data).max())


def test_a_wrong_receiver_phase_does_not_converge_and_says_so(tmp_path):
    raw, _ = small_phantom()
    wrong = dataclasses.replace(raw, protocol=dataclasses.replace(raw.protocol, receiver_phase="fixed"))
    messages = []
    results = run_reconstruction(wrong, ReconConfig(steps=4, spokes_per_frame=10), tmp_path / "maps.h5",
                                 log=messages.append)
    assert not results[0].converged
    assert any("not converged" in message for message in messages)
    assert any("warning" in message and "receiver phase" in message and "--protocol" in message
               for message in messages)
    attrs = io.read_maps_attributes(tmp_path / "maps.h5")
    assert attrs["converged"] is False or attrs["converged"] == np.False_
    assert attrs["receiver_phase"] == "fixed"
    assert attrs["gauss_newton_steps"] == 4 and attrs["preconditioner"] == "none"


# --- noise prewhitening --------------------------------------------------------------------------


def test_whitening_decorrelates_the_noise():
    rng = np.random.default_rng(4)
    mixing = np.array([[6.0, 0, 0], [1.5, 1.0, 0], [0.3 + 0.4j, 0.2, 0.8]])
    noise = mixing @ (rng.standard_normal((3, 20000)) + 1j * rng.standard_normal((3, 20000)))
    covariance = noise @ noise.conj().T / noise.shape[1]
    white = whitening_matrix(covariance) @ noise
    empirical = white @ white.conj().T / noise.shape[1]
    np.testing.assert_allclose(empirical, np.eye(3) * np.mean(np.diag(covariance).real), atol=1e-9)


def test_the_coils_as_read_undo_the_whitening_and_the_compression():
    """M0 is written × the RSS of the coils as read: the model's coils (whitened, then mixed into
    virtual coils) mapped back by coils_as_read are the coils read; without a noise covariance
    none is needed, the compression's orthonormal rows keeping every pixel's RSS."""
    from blochmap.service.conditioning import coils_as_read
    from blochmap.solver.coils import root_sum_of_squares, svd_coil_compression

    rng = np.random.default_rng(5)
    mixing = np.array([[6.0, 0, 0], [1.5, 1.0, 0], [0.3 + 0.4j, 0.2, 0.8]])
    covariance = mixing @ mixing.conj().T
    coils = rng.standard_normal((3, 40)) + 1j * rng.standard_normal((3, 40))
    whitened = whitening_matrix(covariance) @ coils
    compression = svd_coil_compression(whitened[None], 3, coil_axis=1).matrix
    model = compression @ whitened
    np.testing.assert_allclose(coils_as_read(covariance, compression) @ model, coils, atol=1e-12)
    np.testing.assert_allclose(coils_as_read(covariance, None) @ whitened, coils, atol=1e-12)
    assert coils_as_read(None, compression) is None
    # 6 coils mixing 3 sources, compressed to 3 virtual coils: back exactly (nothing is lost)
    six = np.vstack([mixing, mixing[::-1] * 0.5]) @ coils
    covariance6 = np.diag([1.0, 2, 3, 4, 5, 6]) + 0.3
    whitened6 = whitening_matrix(covariance6) @ six
    compression6 = svd_coil_compression(whitened6[None], 3, coil_axis=1).matrix
    np.testing.assert_allclose(coils_as_read(covariance6, compression6) @ (compression6 @ whitened6),
                               six, atol=1e-10)
    np.testing.assert_allclose(root_sum_of_squares(model, 0), root_sum_of_squares(whitened, 0))
    assert not np.allclose(root_sum_of_squares(whitened, 0), root_sum_of_squares(coils, 0))


def test_m0_with_prewhitening_and_compression_is_in_the_units_read():
    """10 coils compressed to 8 virtual ones after prewhitening with a covariance of unequal
    coil noise: |M0| as without the covariance (it took the whitened coils' RSS)."""
    raw, truth = small_phantom(n_coils=10)
    rng = np.random.default_rng(7)
    mixing = np.diag(np.linspace(1.0, 4.0, 10)) + 0.2 * rng.standard_normal((10, 10))
    covariance = mixing @ mixing.T
    config = ReconConfig(spokes_per_frame=10)  # the default steps (at 6, M0 has not settled)
    lines = []
    whitened = reconstruct(dataclasses.replace(raw, noise_covariance=covariance), config,
                           log=lines.append)
    assert any("coil compression 10 → 8" in line for line in lines)
    plain = reconstruct(raw, config, log=lambda _: None)
    inside = (truth["label"] > 0) & whitened.support & plain.support  # 16²: no interior
    assert inside.sum() > 0.9 * np.count_nonzero(truth["label"])
    ratio = np.abs(whitened.maps["M0"][inside]) / np.abs(plain.maps["M0"][inside])
    assert np.median(ratio) == pytest.approx(1.0, abs=0.03)


@needs_shared
@pytest.mark.slow
def test_scanner_file_end_to_end_with_prewhitening():
    """The shared converted scanner file (receiver following the RF phase, correlated coil
    noise with one much noisier coil, noise scans, no blochmap user parameters) with its
    protocol file, defaults: within 3 % T1 / 6 % T2 per tube (issue #10)."""
    raw = io.read_raw(SCANNER, SCANNER_PROTOCOL)
    messages = []
    result = reconstruct(raw, ReconConfig(), log=messages.append)
    assert result.receiver_phase == "rf" and result.prewhitened and result.converged
    assert any("prewhitened 3 coils" in message for message in messages)
    truth = _scanner_truth()
    errors = tube_errors(result.maps, truth)
    assert errors[:, 0].max() <= 0.03 and errors[:, 1].max() <= 0.06, errors
    # M0 in the input data's units: the same file without its noise scans gives the same |M0|
    # (2.36× smaller when M0 took the whitened coils' RSS)
    plain = reconstruct(dataclasses.replace(raw, noise_covariance=None), ReconConfig(),
                        log=lambda _: None)
    inside = truth.interior > 0
    ratio = np.median(np.abs(result.maps["M0"][inside]) / np.abs(plain.maps["M0"][inside]))
    assert ratio == pytest.approx(1.0, abs=0.03)


def _scanner_truth():
    """The scanner truth (T1, T2, label, interior; no coils in that file)."""
    with h5py.File(SCANNER_TRUTH, "r") as file:
        return io.Truth(t1=file["T1"][()], t2=file["T2"][()], m0=file["M0"][()], label=file["label"][()],
                        interior=file["interior"][()], coils=np.zeros((0,) + file["T1"].shape, complex))


def test_prewhiten_without_noise_scans_changes_nothing():
    raw, _ = small_phantom()
    same, message = prewhiten(raw)
    assert same is raw and message is None


# --- slices and the command line -----------------------------------------------------------------


def test_two_slice_phantom_gives_stacked_maps(tmp_path):
    spec = PhantomSpec(image_size=16, n_coils=2, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=120), noise=0.01)
    raw, _ = make_slices(spec, 2)
    io.write_ismrmrd(tmp_path / "two.h5", raw)
    back = io.read_raw(tmp_path / "two.h5")
    assert back.slice_indices == (0, 1) and back.geometry[1].position[2] == pytest.approx(0.0025)
    messages = []
    run_reconstruction(back, ReconConfig(steps=2, spokes_per_frame=10), tmp_path / "maps.h5",
                       log=messages.append)
    steps = [line for line in messages if "Gauss-Newton step " in line]  # not the warnings
    assert len(steps) == 4 and all(line.startswith(f"{back.source} (slice {k}): Gauss-Newton")
                                   for line, k in zip(steps, (0, 0, 1, 1))), steps
    maps = io.read_maps(tmp_path / "maps.h5")
    assert maps["T1"].shape == (2, 16, 16) and maps["coils"].shape == (2, 2, 16, 16)
    assert maps["attrs"]["residual"].shape == (2, 2) and maps["attrs"]["n_slices"] == 2
    single = reconstruct(back.slice_data(1), ReconConfig(steps=2, spokes_per_frame=10), log=quiet)
    np.testing.assert_allclose(maps["T1"][1], single.maps["T1"], rtol=1e-5)


@needs_shared
def test_cli_scanner_file_without_protocol_is_one_line_exit_2(tmp_path):
    command = [sys.executable, "-m", "blochmap.service.cli", "reconstruct", str(SCANNER), "-o", str(tmp_path / "m.h5")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--protocol" in lines[0] and "Traceback" not in done.stderr
    assert not (tmp_path / "m.h5").exists()


def test_cli_reads_the_b1_file_of_the_config_relative_to_it(tmp_path):
    """b1_file in the [reconstruct] table is used (here: a wrong-shape map is refused naming it)."""
    raw, _ = small_phantom()
    io.write_native(tmp_path / "raw.h5", raw)
    with h5py.File(tmp_path / "b1.h5", "w") as file:
        file["B1"] = np.ones((8, 8))
    (tmp_path / "recon.toml").write_text('[reconstruct]\nb1_file = "b1.h5"\nsteps = 1\n')
    command = [sys.executable, "-m", "blochmap.service.cli", "reconstruct", str(tmp_path / "raw.h5"),
               "-o", str(tmp_path / "m.h5"), "--config", str(tmp_path / "recon.toml")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, cwd="/")
    assert done.returncode == 2, done.stderr
    assert "b1.h5" in done.stderr and "shape (8, 8)" in done.stderr, done.stderr


def test_slices_with_fewer_trs_and_a_b1_map_per_slice(tmp_path):
    spec = PhantomSpec(image_size=16, n_coils=2, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=120), noise=0.01)
    raw, _ = make_slices(spec, 2)
    keep = (raw.slice == 0) | (raw.repetition < 100)  # slice 1 stopped after 100 TRs
    arrays = {name: getattr(raw, name)[keep] for name in ("kspace", "trajectory", "repetition", "inversion", "spoke", "slice")}
    short = dataclasses.replace(raw, **arrays)
    assert short.slice_data(1).protocol.n_repetitions == 100
    # with a sequence file (--seq-file) its sequence is cut too: it was refused, 'the sequence
    # file has 120 readouts but the data have 100 repetitions'
    from_file = dataclasses.replace(short, protocol=dataclasses.replace(
        short.protocol, sequence=spec.sequence.sequence(), seq_file="seq.toml"))
    cut = from_file.slice_data(1).protocol.sequence
    assert cut.n_readouts == 100 and from_file.slice_data(0).protocol.sequence.n_readouts == 120
    np.testing.assert_array_equal(cut.readout_times(), from_file.protocol.sequence.readout_times()[:100])
    with h5py.File(tmp_path / "b1.h5", "w") as file:
        file["B1"] = np.stack([np.ones((16, 16)), np.full((16, 16), 1.1)])
    b1 = io.read_b1_map(tmp_path / "b1.h5", (16, 16), n_slices=2)
    with pytest.raises(InputError) as excinfo:
        io.read_b1_map(tmp_path / "b1.h5", (16, 16))
    one_line(excinfo, "b1.h5", "(2, 16, 16)")
    run_reconstruction(short, ReconConfig(steps=1, spokes_per_frame=10), tmp_path / "maps.h5", b1_map=b1, log=quiet)
    assert io.read_maps(tmp_path / "maps.h5")["T1"].shape == (2, 16, 16)


def test_a_bad_slice_is_refused_before_any_slice_is_reconstructed(tmp_path):
    """Slice 2 lacks TRs 50-59: refused in one line before slice 0 takes a Gauss-Newton step
    (it was refused only after slices 0 and 1 were reconstructed, 11.5 s on a helper's file)."""
    spec = PhantomSpec(image_size=16, n_coils=2, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=120), noise=0.01)
    raw, _ = make_slices(spec, 3)
    keep = ~((raw.slice == 2) & (raw.repetition >= 50) & (raw.repetition < 60))
    arrays = {name: getattr(raw, name)[keep] for name in ("kspace", "trajectory", "repetition", "inversion", "spoke", "slice")}
    messages = []
    with pytest.raises(InputError) as excinfo:
        run_reconstruction(dataclasses.replace(raw, **arrays), ReconConfig(steps=2, spokes_per_frame=10),
                           tmp_path / "maps.h5", log=messages.append)
    one_line(excinfo, "(slice 2)", "TR 50–59")
    assert not any("Gauss-Newton" in line for line in messages), messages
    assert not (tmp_path / "maps.h5").exists()


@needs_shared
def test_noise_scans_labelled_per_slice_are_said_to_be_pooled(tubes, tmp_path):
    """Noise rows carrying several idx.slice values: one covariance serves every slice, and each
    slice's prewhitening line quoted the pooled figures without saying so."""
    path = official_file(tmp_path / "scan.h5", tubes, slices=2)
    assert not any("pooled" in note for note in io.read_raw(path).notes)
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        table["head"]["idx"]["slice"][1] = 1  # the second noise scan, slice 1's
        file["dataset/data"][...] = table
    assert ("the noise scans carry 2 slice numbers (idx.slice): they are pooled into one noise "
            "covariance, used for every slice") in io.read_raw(path).notes


@needs_shared
@pytest.mark.parametrize("fault", ["length", "coils"])
def test_a_noise_scan_of_the_wrong_size_is_one_line_naming_its_row(tubes, tmp_path, fault):
    """The noise scans moved after the imaging rows: the refused one is named by its row of
    /dataset/data (its index among the noise scans, 1, was given as 'noise scan 1')."""
    path = official_file(tmp_path / "scan.h5", tubes)
    with h5py.File(path, "a") as file:
        table = np.roll(file["dataset/data"][()], -2)  # the two noise scans last
        if fault == "length":
            table["data"][-1] = table["data"][-1][:-2]
        else:
            table["head"]["active_channels"][-1] += 1
        file["dataset/data"][...] = table
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    row = len(table) - 1
    one_line(excinfo, str(path), f"acquisition {row} (row of /dataset/data), a noise scan, has")


def cartesian_single_shot(raw, step: int = 7):
    """A Cartesian single shot from a Cartesian phantom of one line per inversion experiment
    (identical ideal inversions): TR t keeps line step·t mod ny only, as one inversion."""
    ny = raw.image_shape[0]
    n_tr = raw.protocol.n_repetitions
    keep = np.flatnonzero(raw.spoke == (step * raw.repetition) % ny)
    assert len(keep) == n_tr
    return dataclasses.replace(raw, kspace=raw.kspace[keep], repetition=raw.repetition[keep],
                               inversion=np.zeros(n_tr, int), spoke=raw.spoke[keep],
                               slice=None)


def test_the_receiver_phase_of_cartesian_data_is_judged_on_lines_seen_twice():
    """The lag-one correlation compared the centre samples of consecutive TRs; on a Cartesian
    single shot (a new line every TR) those are samples of different lines, unrelated numbers:
    a file was decided 'fixed' on a margin of 0.10 (T1 −100 % in some tubes).  Only TRs that
    sample the same k-space point count now; a single shot has none, and the scanner
    convention is taken and said so.  One line per inversion (each TR of an inversion at the
    same line) is still decided from the data, either way."""
    from blochmap.service.frames import cartesian_binning_warning

    raw, _ = small_phantom(trajectory="cartesian")
    automatic = dataclasses.replace(raw, protocol=dataclasses.replace(raw.protocol, receiver_phase="auto"))
    phases = receiver_phases(raw)
    assert decide_receiver_phase(automatic, phases).convention == "rf"
    decision = decide_receiver_phase(as_fixed(raw), phases)
    assert (decision.convention, decision.how) == ("fixed", "detected")
    # lines in order (step 1): adjacent lines are 1 cycle/FOV apart, and an alternating
    # receiver on them looks like the object shifted by FOV/2 ((−1)^line): no pair either
    shifted = dataclasses.replace(automatic, kspace=automatic.kspace * (-1.0) ** automatic.spoke[
        :, None, None])
    for shot in (cartesian_single_shot(automatic), cartesian_single_shot(as_fixed(raw)),
                 cartesian_single_shot(automatic, 1), cartesian_single_shot(shifted, 1)):
        decision = decide_receiver_phase(shot, receiver_phases(shot))
        assert (decision.convention, decision.how) == ("rf", "undetectable")
        assert "no two consecutive TRs sample the same k-space point" in decision.describe()
        assert 'receiver_phase = "fixed"' in decision.describe()
    shot = cartesian_single_shot(raw)
    warning = cartesian_binning_warning(shot, organise_frames(shot, ReconConfig(spokes_per_frame=20)))
    assert "frames of up to 20 TRs" in warning and "--spokes-per-frame 1" in warning
    assert cartesian_binning_warning(shot, organise_frames(shot, ReconConfig(spokes_per_frame=1))) == ""
    assert cartesian_binning_warning(raw, organise_frames(raw, ReconConfig())) == ""


def test_a_noisy_or_dead_coil_without_a_noise_scan_is_named():
    """One coil of 4 at 100× the noise and no noise scan: T2 +20 % without a word (the coils
    are weighted alike); an all-zero coil passed unremarked."""
    from blochmap.service.conditioning import coil_warnings

    raw, _ = small_phantom(n_coils=4)
    assert raw.noise_covariance is None and coil_warnings(raw) == []
    rng = np.random.default_rng(5)
    kspace = raw.kspace.copy()
    scale = np.sqrt(np.mean(np.abs(kspace[:, 1]) ** 2))
    kspace[:, 1] += scale * (rng.standard_normal(kspace[:, 1].shape)
                             + 1j * rng.standard_normal(kspace[:, 1].shape))
    kspace[:, 3] = 0
    lines = coil_warnings(dataclasses.replace(raw, kspace=kspace))
    assert lines[0] == "note: coil 3 records only zeros (it adds nothing)"
    assert lines[1].startswith("warning: coil 1 looks noisy") and "noise scan" in lines[1]
    assert len(lines) == 2


def test_inversion_and_slice_labels_are_labels_not_counts():
    """A converter's 'unset' idx.set or idx.slice (0xFFFF on every readout) made the receiver
    check allocate (max + 1) groups × TRs × coils: 3 GB for a 24² single shot."""
    rng = np.random.default_rng(1)
    repetition = np.tile(np.arange(50), 2)
    samples = rng.standard_normal((100, 3)) + 1j * rng.standard_normal((100, 3))
    positions = np.zeros((100, 2))
    dense = lag_one_correlation(samples, repetition, np.repeat([0, 1], 50), positions)
    sparse = lag_one_correlation(samples, repetition, np.repeat([7, 2 ** 40], 50), positions)
    assert np.isfinite(dense) and sparse == dense


def test_a_covariance_that_no_noise_makes_is_not_called_singular():
    """An indefinite matrix (an eigenvalue of −1) was reported as 'singular (two coils with the
    same noise?)'; a duplicated channel still is."""
    with pytest.raises(InputError, match="not positive semi-definite .* -1"):
        whitening_matrix(np.array([[1.0, 0.0], [0.0, -1.0]], complex))
    with pytest.raises(InputError, match="singular .* duplicated channel"):
        whitening_matrix(np.array([[1.0, 1.0], [1.0, 1.0]], complex))
