"""Tests of service.io: the shared ISMRMRD example, round trips, bad input and atomic writes.

h5py is imported here only to forge broken files that blochmap itself never writes and to
compare the written compound type with the official library's.
"""

import dataclasses
import hashlib
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.errors import InputError

from helpers.messages import assert_readable
from helpers.scanner_files import bart_arrays

SHARED_DATA = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                                  Path(__file__).resolve().parents[3] / "shared" / "data"))
EXAMPLE = SHARED_DATA / "tubes24-singleshot.ismrmrd.h5"
TRUTH = SHARED_DATA / "tubes24-singleshot.truth.h5"
needs_example = pytest.mark.skipif(
    not EXAMPLE.exists(), reason=f"shared example data not found at {SHARED_DATA} (set BLOCHMAP_SHARED_DATA)")


def digest(*arrays_or_paths) -> str:
    """SHA-256 over files (by content) and arrays (by bytes), to prove nothing was modified."""
    hasher = hashlib.sha256()
    for item in arrays_or_paths:
        hasher.update(Path(item).read_bytes() if isinstance(item, (str, Path)) else np.ascontiguousarray(item).tobytes())
    return hasher.hexdigest()


def assert_one_line_error(excinfo, path) -> None:
    message = str(excinfo.value)
    assert "\n" not in message and message.strip() == message
    assert str(path) in message, message


def synthetic_raw(kind="radial", n_repetitions=6, n_inversions=2, n_coils=2, n_samples=16, ny=8, nx=8) -> io.RawData:
    """A small RawData with distinct values everywhere (radial or Cartesian)."""
    rng = np.random.default_rng(7)
    n = n_repetitions * n_inversions
    kspace = (rng.standard_normal((n, n_coils, n_samples)) + 1j * rng.standard_normal((n, n_coils, n_samples)))
    repetition = np.tile(np.arange(n_repetitions), n_inversions)
    inversion = np.repeat(np.arange(n_inversions), n_repetitions)
    if kind == "radial":
        angle = np.arange(n) * 0.7
        radius = np.linspace(-nx / 2, nx / 2, n_samples, endpoint=False)
        trajectory = np.stack([np.cos(angle)[:, None] * radius, np.sin(angle)[:, None] * radius], axis=-1)
        spoke = np.arange(n)
    else:
        trajectory, spoke = None, np.arange(n) % ny
    protocol = io.Protocol(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45, rf_duration=0.9e-3, bwtp=3.5,
                           rf_window=0.46, n_repetitions=n_repetitions, trajectory_kind=kind)
    return io.RawData(kspace=kspace.astype(np.complex64), trajectory=trajectory, repetition=repetition,
                      inversion=inversion, spoke=spoke, image_shape=(ny, nx), fov=(0.2, 0.25),
                      protocol=protocol, source="synthetic")


def assert_same_raw(a: io.RawData, b: io.RawData) -> None:
    assert a.protocol == b.protocol
    assert a.image_shape == b.image_shape and np.allclose(a.fov, b.fov, rtol=1e-12)
    np.testing.assert_array_equal(a.kspace, b.kspace)
    for name in ("repetition", "inversion", "spoke"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    if a.trajectory is None:
        assert b.trajectory is None
    else:
        np.testing.assert_array_equal(a.trajectory, b.trajectory)


@pytest.fixture(scope="module")
def example() -> io.RawData:
    if not EXAMPLE.exists():
        pytest.skip(f"shared example data not found at {SHARED_DATA} (set BLOCHMAP_SHARED_DATA)")
    return io.read_ismrmrd(EXAMPLE)


# --- the shared example ---------------------------------------------------------------------


@needs_example
def test_example_sizes_and_protocol(example):
    assert example.kspace.shape == (400, 3, 48) and example.kspace.dtype == np.complex64
    assert example.trajectory.shape == (400, 48, 2)
    assert example.image_shape == (24, 24) and example.fov == (0.2, 0.2)
    p = example.protocol
    assert (p.tr, p.te, p.flip_angle_deg, p.rf_duration, p.bwtp) == (4.5e-3, 2.25e-3, 45.0, 0.9e-3, 3.5)
    assert (p.rf_window, p.inversion, p.sequence_type) == (0.46, "ideal", "IR-bSSFP")
    assert p.n_repetitions == 400 and p.trajectory_kind == "radial"
    np.testing.assert_array_equal(example.repetition, np.arange(400))
    assert not example.inversion.any() and not example.spoke.any()
    assert np.abs(example.trajectory).max() == pytest.approx(12.0)
    assert example.source == str(EXAMPLE)


@needs_example
def test_example_interleaving_matches_the_truth(example):
    """The k = 0 sample of every coil and TR is the sum of coil × M0 × tube signal (coil-major,
    real/imag interleaved); the analytic discs differ from pixels by a global scale only."""
    truth = io.read_truth(TRUTH)
    signal = np.zeros((400,) + truth.label.shape, complex)
    for tube in range(1, truth.signals.shape[0] + 1):
        signal[:, truth.label == tube] = truth.signals[tube - 1][:, None]
    predicted = np.einsum("cyx,yx,ryx->rc", truth.coils, truth.m0, signal)
    centre = np.flatnonzero(np.all(example.trajectory[0] == 0, axis=-1))[0]
    measured = example.kspace[:, :, centre]
    scale = np.vdot(predicted, measured) / np.vdot(predicted, predicted)
    assert abs(scale - 1) < 0.05
    assert np.linalg.norm(measured - scale * predicted) / np.linalg.norm(measured) < 0.01


@needs_example
def test_read_raw_detects_ismrmrd_and_leaves_the_file_alone(example):
    before = digest(EXAMPLE)
    assert_same_raw(io.read_raw(EXAMPLE), example)
    assert digest(EXAMPLE) == before


@needs_example
def test_truth_file():
    truth = io.read_truth(TRUTH)
    assert truth.t1.shape == truth.t2.shape == (24, 24) and truth.coils.shape == (3, 24, 24)
    assert truth.t1.max() == pytest.approx(1.463) and truth.t2.max() == pytest.approx(0.226)
    assert set(np.unique(truth.label)) == set(range(10)) and truth.signals.shape == (9, 400)


def test_raw_data_is_read_only_and_inputs_untouched():
    kspace = np.ones((4, 1, 8), np.complex64)
    before = digest(kspace)
    protocol = dataclasses.replace(synthetic_raw().protocol, n_repetitions=4)
    raw = io.RawData(kspace=kspace, trajectory=np.zeros((4, 8, 2)), repetition=np.arange(4),
                     inversion=np.zeros(4, int), spoke=np.arange(4), image_shape=(8, 8), fov=(0.1, 0.1),
                     protocol=protocol)
    assert kspace.flags.writeable and digest(kspace) == before
    with pytest.raises(ValueError):
        raw.kspace[0, 0, 0] = 2
    with pytest.raises(AttributeError):
        raw.fov = (1.0, 1.0)


# --- round trips ------------------------------------------------------------------------------


@needs_example
def test_ismrmrd_round_trip_of_the_example(example, tmp_path):
    target = tmp_path / "copy.h5"
    before = digest(example.kspace, example.trajectory)
    io.write_ismrmrd(target, example)
    assert digest(example.kspace, example.trajectory) == before
    assert_same_raw(io.read_ismrmrd(target), example)
    with h5py.File(EXAMPLE, "r") as original, h5py.File(target, "r") as written:
        assert written["dataset/data"].dtype == original["dataset/data"].dtype
        assert h5py.check_string_dtype(written["dataset/xml"].dtype) is not None
        for field in ("number_of_samples", "active_channels", "trajectory_dimensions", "center_sample"):
            assert written["dataset/data"][0]["head"][field] == original["dataset/data"][0]["head"][field]


@pytest.mark.parametrize("kind", ["radial", "cartesian"])
@pytest.mark.parametrize("writer, reader", [(io.write_ismrmrd, io.read_ismrmrd), (io.write_native, io.read_native),
                                            (io.write_native, io.read_raw), (io.write_ismrmrd, io.read_raw)])
def test_raw_round_trips(tmp_path, kind, writer, reader):
    raw = synthetic_raw(kind)
    target = tmp_path / "raw.h5"
    before = digest(raw.kspace)
    writer(target, raw)
    assert digest(raw.kspace) == before
    back = reader(target)
    assert_same_raw(back, raw)
    assert back.source == str(target)
    assert not list(tmp_path.glob(".*tmp-*"))


VARIABLE_ANGLES = (45.0, 50.123456789012345, 30.0, 20.0, 10.5, 179.0)
"""Per-TR flip angles [deg] of synthetic_raw's 6 TRs; the second needs all 17 digits."""


def variable_raw(kind="radial", angles=VARIABLE_ANGLES) -> io.RawData:
    raw = synthetic_raw(kind)
    protocol = dataclasses.replace(raw.protocol, flip_angle_deg=angles[0], flip_angles_deg=angles)
    return dataclasses.replace(raw, protocol=protocol)


def flip_angle_elements(path) -> list[str]:
    with h5py.File(path, "r") as file:
        text = file["dataset/xml"][0].decode()
    return [line.strip() for line in text.splitlines() if "flipAngle_deg" in line]


@pytest.mark.parametrize("kind", ["radial", "cartesian"])
@pytest.mark.parametrize("writer, reader", [(io.write_ismrmrd, io.read_ismrmrd), (io.write_native, io.read_native),
                                            (io.write_native, io.read_raw), (io.write_ismrmrd, io.read_raw)])
def test_variable_flip_angle_round_trips(tmp_path, kind, writer, reader):
    raw = variable_raw(kind)
    writer(tmp_path / "raw.h5", raw)
    back = reader(tmp_path / "raw.h5")
    assert_same_raw(back, raw)
    assert back.protocol.flip_angles_deg == VARIABLE_ANGLES and back.protocol.variable_flip_angles
    np.testing.assert_array_equal(back.protocol.flip_angles(), VARIABLE_ANGLES)


def test_flip_angles_in_the_written_files(tmp_path):
    """Constant: one flipAngle_deg element and no /flip_angles_deg; variable: one element per TR
    in order and a float64 dataset in degrees."""
    io.write_ismrmrd(tmp_path / "constant.h5", synthetic_raw())
    io.write_native(tmp_path / "constant.raw.h5", synthetic_raw())
    assert [float(line.split(">")[1].split("<")[0]) for line in flip_angle_elements(tmp_path / "constant.h5")] \
        == [45.0]
    assert io.read_ismrmrd(tmp_path / "constant.h5").protocol.flip_angles_deg is None
    with h5py.File(tmp_path / "constant.raw.h5", "r") as file:
        assert "flip_angles_deg" not in file
    io.write_ismrmrd(tmp_path / "variable.h5", variable_raw())
    io.write_native(tmp_path / "variable.raw.h5", variable_raw())
    assert [float(line.split(">")[1].split("<")[0]) for line in flip_angle_elements(tmp_path / "variable.h5")] \
        == list(VARIABLE_ANGLES)
    with h5py.File(tmp_path / "variable.raw.h5", "r") as file:
        dataset = file["flip_angles_deg"]
        assert dataset.dtype == np.float64 and dataset.attrs["units"] == "deg"
        np.testing.assert_array_equal(dataset[()], VARIABLE_ANGLES)


def drop_flip_angle(text: str) -> str:
    """The XML with its last flipAngle_deg element removed (5 angles for 6 TRs)."""
    start = text.rindex("<flipAngle_deg>")
    return text[:start] + text[text.index("</flipAngle_deg>", start) + len("</flipAngle_deg>"):]


@pytest.mark.parametrize("edit, words", [
    (drop_flip_angle, "5 per-TR flip angles for 6 TRs"),
    (lambda text: text.replace("<flipAngle_deg>20.0</flipAngle_deg>", "<flipAngle_deg>0</flipAngle_deg>"),
     "between 0 and 180"),
    (lambda text: text.replace("<flipAngle_deg>179.0</flipAngle_deg>", "<flipAngle_deg>180</flipAngle_deg>"),
     "between 0 and 180"),
    (lambda text: text.replace("<flipAngle_deg>30.0</flipAngle_deg>", "<flipAngle_deg>wide</flipAngle_deg>"),
     "not a valid"),
])
def test_bad_per_tr_flip_angles_in_ismrmrd(tmp_path, edit, words):
    path = forge_ismrmrd(tmp_path / "bad.h5", variable_raw(), edit_xml=edit)
    for reader in (io.read_ismrmrd, io.read_raw):
        with pytest.raises(InputError, match=words) as excinfo:
            reader(path)
        assert_one_line_error(excinfo, path)


@pytest.mark.parametrize("angles, words", [
    (VARIABLE_ANGLES[:5], "5 per-TR flip angles for 6 TRs"),
    (VARIABLE_ANGLES + (45.0,), "7 per-TR flip angles for 6 TRs"),
    ((45.0, 30.0, -1.0, 20.0, 10.0, 60.0), "between 0 and 180"),
    ((45.0, 30.0, 180.0, 20.0, 10.0, 60.0), "between 0 and 180"),
    ([[45.0, 30.0, 20.0], [10.0, 60.0, 45.0]], "one flip angle per TR"),
])
def test_bad_per_tr_flip_angles_in_native_files(tmp_path, angles, words):
    path = tmp_path / "raw.h5"
    io.write_native(path, variable_raw())
    with h5py.File(path, "a") as file:
        del file["flip_angles_deg"]
        file.create_dataset("flip_angles_deg", data=np.asarray(angles, np.float64))
    with pytest.raises(InputError, match=words) as excinfo:
        io.read_raw(path)
    assert_one_line_error(excinfo, path)


def test_cfl_round_trip(tmp_path):
    array = (np.arange(24) + 1j * np.arange(24)[::-1]).reshape(2, 3, 4).astype(np.complex64)
    io.write_cfl(tmp_path / "x", array)
    assert (tmp_path / "x.hdr").read_text().splitlines() == ["# Dimensions", "2 3 4"]
    np.testing.assert_array_equal(io.read_cfl(tmp_path / "x"), array)
    np.testing.assert_array_equal(io.read_cfl(tmp_path / "x.cfl"), array)
    assert (tmp_path / "x.cfl").read_bytes() == np.asfortranarray(array).tobytes(order="F")


@pytest.mark.parametrize("header_suffix", [".HDR", ".hdr"])
def test_cfl_names_in_upper_case(tmp_path, header_suffix):
    """A BART pair copied from a case-insensitive file system (B1.CFL with B1.HDR or B1.hdr)."""
    array = np.linspace(0.5, 1.5, 30).reshape(5, 6).astype(np.complex64)
    io.write_cfl(tmp_path / "x", array)
    (tmp_path / "x.cfl").rename(tmp_path / "B1.CFL")
    (tmp_path / "x.hdr").rename(tmp_path / ("B1" + header_suffix))
    for name in ("B1.CFL", "B1" + header_suffix, "B1"):
        np.testing.assert_array_equal(io.read_cfl(tmp_path / name), array)
    np.testing.assert_allclose(io.read_b1_map(tmp_path / "B1.CFL", (6, 5)), array.real.T)


PROTOCOL_TOML = """tr_s = 4.5e-3
te_s = 2.25e-3
flip_angle_deg = 45.0
rf_duration_s = 0.9e-3
bwtp = 3.5
image_size = 24
fov_m = 0.2
"""


@needs_example
def test_bart_raw_matches_ismrmrd(example, tmp_path):
    kspace, trajectory = bart_arrays(example)
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    (tmp_path / "protocol.toml").write_text(PROTOCOL_TOML)
    raw = io.read_bart_raw(tmp_path / "k", tmp_path / "t", tmp_path / "protocol.toml")
    np.testing.assert_array_equal(raw.kspace, example.kspace)
    np.testing.assert_allclose(raw.trajectory, example.trajectory, atol=1e-6)
    np.testing.assert_array_equal(raw.repetition, example.repetition)
    assert raw.protocol == example.protocol and raw.image_shape == (24, 24) and raw.fov == (0.2, 0.2)
    (tmp_path / "k.toml").write_text('trajectory = "t"\n' + PROTOCOL_TOML)
    for path in (tmp_path / "k.toml", tmp_path / "k.cfl", tmp_path / "k"):
        np.testing.assert_array_equal(io.read_raw(path).kspace, example.kspace)
    dictionary = io.read_bart_raw(tmp_path / "k", tmp_path / "t", {
        "tr_s": 4.5e-3, "te_s": 2.25e-3, "flip_angle_deg": 45, "rf_duration_s": 0.9e-3, "bwtp": 3.5,
        "image_size": [24, 24], "fov_m": [0.2, 0.2]})
    assert dictionary.protocol == example.protocol


BART_TABLE = {"tr_s": 4.5e-3, "te_s": 2.25e-3, "flip_angle_deg": 45, "rf_duration_s": 0.9e-3,
              "bwtp": 3.5, "image_size": 8, "fov_m": 0.2}


def test_bart_multi_spoke_frames_as_the_table_says(tmp_path):
    kspace = np.ones((1, 8, 3, 2) + (1,) * 6 + (5,), np.complex64)
    trajectory = np.zeros((3, 8, 3) + (1,) * 7 + (5,), np.complex64)
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    raw = io.read_bart_raw(tmp_path / "k", tmp_path / "t",
                           {**BART_TABLE, "spoke_dimension": "inversions"})
    assert raw.kspace.shape == (15, 2, 8) and raw.notes == ()
    np.testing.assert_array_equal(raw.repetition, np.repeat(np.arange(5), 3))
    np.testing.assert_array_equal(raw.inversion, np.tile(np.arange(3), 5))
    raw = io.read_bart_raw(tmp_path / "k", tmp_path / "t", {**BART_TABLE, "spoke_dimension": "TRs"})
    np.testing.assert_array_equal(raw.repetition, np.arange(15))
    np.testing.assert_array_equal(raw.inversion, np.zeros(15))
    # a centre that never changes does not tell: consecutive TRs (BART's binning), said so
    raw = io.read_bart_raw(tmp_path / "k", tmp_path / "t", BART_TABLE)
    np.testing.assert_array_equal(raw.repetition, np.arange(15))
    note, = raw.notes
    assert "read as consecutive TRs" in note and "do not tell clearly" in note
    assert "does not change" in note and 'spoke_dimension = "inversions"' in note
    with pytest.raises(InputError, match="spoke_dimension must be one of 'auto', 'trs', "
                                         "'inversions', got 'frames'"):
        io.read_bart_raw(tmp_path / "k", tmp_path / "t", {**BART_TABLE, "spoke_dimension": "frames"})


def _recovery_kspace(tr_of, n_spokes: int, n_time: int, seed: int = 0):
    """BART radial arrays whose spoke (t, j) holds the inversion recovery 1 − 2·exp(−TR/60) of
    TR ``tr_of(t, j)`` times a Gaussian blob's k-space (angle 7·(t·n + j) golden-ish steps),
    1 % noise: the k-space centre follows the recovery whatever the spoke's angle."""
    rng = np.random.default_rng(seed)
    radius = (np.arange(16) - 7.75) / 2  # 2× oversampled for the 8-pixel image
    kspace = np.zeros((1, 16, n_spokes, 2) + (1,) * 6 + (n_time,), np.complex64)
    trajectory = np.zeros((3, 16, n_spokes) + (1,) * 7 + (n_time,), np.complex64)
    for t in range(n_time):
        for j in range(n_spokes):
            angle = 2.4 * (t * n_spokes + j)
            kx, ky = radius * np.cos(angle), radius * np.sin(angle)
            blob = np.exp(-0.08 * ((kx - 0.5) ** 2 + ky ** 2)) * (1 + 0.3j * kx / 4)
            level = 1 - 2 * np.exp(-tr_of(t, j) / 60)
            kspace[0, :, j, :, 0, 0, 0, 0, 0, 0, t] = (level * blob)[:, None] * [1, 0.5j]
            trajectory[0, :, j, 0, 0, 0, 0, 0, 0, 0, t] = kx
            trajectory[1, :, j, 0, 0, 0, 0, 0, 0, 0, t] = ky
    draws = rng.standard_normal(kspace.shape) + 1j * rng.standard_normal(kspace.shape)
    return kspace + 0.01 * np.sqrt(np.mean(np.abs(kspace) ** 2) / 2) * draws, trajectory


@pytest.mark.parametrize("n_spokes", [2, 5])
def test_bart_spokes_of_a_frame_are_told_apart_by_the_data(tmp_path, n_spokes):
    """BART's binned single shot (spoke j of frame t is TR t·n + j, as moba users reshape
    their data) against inversion experiments sampled in the same TRs (spoke j of frame t is
    TR t of inversion j): the k-space centre tells them apart, and the log says which and why."""
    n_time = 60
    for tr_of, expected in ((lambda t, j: t * n_spokes + j, "trs"), (lambda t, j: t, "inversions")):
        kspace, trajectory = _recovery_kspace(tr_of, n_spokes, n_time)
        io.write_cfl(tmp_path / "k", kspace)
        io.write_cfl(tmp_path / "t", trajectory)
        raw = io.read_bart_raw(tmp_path / "k", tmp_path / "t", BART_TABLE)
        note, = raw.notes
        if expected == "trs":
            np.testing.assert_array_equal(raw.repetition, np.arange(n_spokes * n_time))
            assert not raw.inversion.any() and "read as consecutive TRs" in note
            assert "do not tell" not in note
        else:
            np.testing.assert_array_equal(raw.repetition, np.repeat(np.arange(n_time), n_spokes))
            np.testing.assert_array_equal(raw.inversion, np.tile(np.arange(n_spokes), n_time))
            assert "read as inversion experiments" in note and 'spoke_dimension = "trs"' in note
    # noise-free aligned inversions: the centre changes only between frames (no "inf×")
    from blochmap.service.io.bart import _spoke_dimension

    samples = np.broadcast_to(np.arange(1.0, n_time + 1)[:, None, None, None],
                              (n_time, n_spokes, 2, 16)).astype(np.complex64)
    points = np.broadcast_to(np.stack([np.arange(16) - 7.5, np.zeros(16)], axis=-1),
                             (n_time, n_spokes, 16, 2))
    order, (note,) = _spoke_dimension("auto", samples, points, "k.toml")
    assert order == "inversions" and "changes only between frames" in note


def test_bart_protocol_with_per_tr_flip_angles(tmp_path):
    kspace = np.ones((1, 8, 1, 2) + (1,) * 6 + (4,), np.complex64)
    trajectory = np.zeros((3, 8, 1) + (1,) * 7 + (4,), np.complex64)
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    toml = PROTOCOL_TOML.replace("image_size = 24", "image_size = 8")
    (tmp_path / "k.toml").write_text('trajectory = "t"\n' + toml + "flip_angles_deg = [45, 50.5, 55, 60]\n")
    protocol = io.read_raw(tmp_path / "k.cfl").protocol
    assert protocol.flip_angles_deg == (45.0, 50.5, 55.0, 60.0) and protocol.flip_angle_deg == 45.0
    without_constant = toml.replace("flip_angle_deg = 45.0\n", "")
    (tmp_path / "k.toml").write_text('trajectory = "t"\n' + without_constant + "flip_angles_deg = [30, 40, 50, 60]\n")
    assert io.read_raw(tmp_path / "k.toml").protocol.flip_angle_deg == 30.0
    for angles, words in (("[45, 50, 55]", "3 per-TR flip angles for 4 TRs"), ("[45, 50, 0, 60]", "between 0 and 180"),
                          ("45", "list of numbers"), ('["45", 50, 55, 60]', "number")):
        (tmp_path / "k.toml").write_text('trajectory = "t"\n' + toml + f"flip_angles_deg = {angles}\n")
        with pytest.raises(InputError, match=words) as excinfo:
            io.read_raw(tmp_path / "k.toml")
        assert "\n" not in str(excinfo.value)


@pytest.mark.parametrize("fov", ['"0.2"', "true", "{x = 1}", "[[0.2, 0.2]]", '"abc"',
                                 "1979-05-27", "[]", "[0.2, 0.2, 0.2]"])
def test_a_bart_field_of_view_that_is_no_length_is_one_line(tmp_path, fov):
    """A table, a string or a date was a TypeError or ValueError traceback; ``true`` was read as
    1 m and "0.2" as 0.2 m."""
    io.write_cfl(tmp_path / "k", np.ones((1, 8, 1, 2) + (1,) * 6 + (4,), np.complex64))
    io.write_cfl(tmp_path / "t", np.zeros((3, 8, 1) + (1,) * 7 + (4,), np.complex64))
    toml = PROTOCOL_TOML.replace("image_size = 24", "image_size = 8")
    (tmp_path / "k.toml").write_text('trajectory = "t"\n'
                                     + toml.replace("fov_m = 0.2", f"fov_m = {fov}"))
    with pytest.raises(InputError) as error:
        io.read_raw(tmp_path / "k.cfl")
    assert_readable(error, "k.toml", "fov_m must be the field of view in m")


def maps_and_attrs():
    rng = np.random.default_rng(3)
    maps = {"T1": rng.random((6, 5)), "T2": rng.random((6, 5)) / 10,
            "M0": rng.random((6, 5)) + 1j, "coils": rng.random((2, 6, 5)) * 1j,
            "B1": np.ones((6, 5)), "R1": rng.random((6, 5))}
    attrs = {"config": {"iterations": 8, "regularisation": {"alpha": 1.0}, "path": Path("/x")},
             "residual": [3.0, 2.0, 1.0], "time_per_step": [0.5, 0.4, 0.45], "units": {"R1": "1/s"},
             "tr_s": 4.5e-3}
    return maps, attrs


def test_maps_round_trip(tmp_path):
    maps, attrs = maps_and_attrs()
    before = digest(*maps.values())
    io.write_maps(tmp_path / "maps.h5", maps, attrs)
    assert digest(*maps.values()) == before
    back = io.read_maps(tmp_path / "maps.h5")
    for name in maps:
        np.testing.assert_allclose(back[name], maps[name], rtol=1e-6)
    assert back["T1"].dtype == np.float32 and back["M0"].dtype == np.complex64 and back["coils"].dtype == np.complex64
    assert back["attrs"]["units"] == {"T1": "s", "T2": "s", "M0": "a.u.", "coils": "a.u.", "B1": "1", "R1": "1/s"}
    assert back["attrs"]["config"] == {"iterations": 8, "regularisation": {"alpha": 1.0}, "path": "/x"}
    np.testing.assert_array_equal(back["attrs"]["residual"], [3.0, 2.0, 1.0])
    assert back["attrs"]["version"] == io.MAPS_VERSION and back["attrs"]["tr_s"] == 4.5e-3


def test_simulation_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    signal = rng.random((3, 2, 10)) + 1j * rng.random((3, 2, 10))
    sensitivities = {name: signal * k for k, name in enumerate(("R1", "R2", "M0", "B1"), start=1)}
    attrs = {"tr_s": 4.5e-3, "t1_s": [0.5, 1.0, 1.5], "flip_angle_deg": 45.0, "sequence_type": "IR-bSSFP",
             "slice_thickness_m": None, "blocks": ["inversion", "rf"]}
    before = digest(signal, *sensitivities.values(), attrs["t1_s"])
    io.write_simulation(tmp_path / "sim.h5", signal, sensitivities, attrs)
    assert digest(signal, *sensitivities.values(), attrs["t1_s"]) == before
    back = io.read_simulation(tmp_path / "sim.h5")
    np.testing.assert_array_equal(back["signal"], signal)
    for name, values in sensitivities.items():
        np.testing.assert_array_equal(back["sensitivity"][name], values)
    assert back["attrs"]["tr_s"] == 4.5e-3 and back["attrs"]["sequence_type"] == "IR-bSSFP"
    np.testing.assert_array_equal(back["attrs"]["t1_s"], [0.5, 1.0, 1.5])
    assert "slice_thickness_m" not in back["attrs"] and list(back["attrs"]["blocks"]) == ["inversion", "rf"]
    with pytest.raises(ValueError, match="SI"):
        io.write_simulation(tmp_path / "bad.h5", signal, sensitivities, {"tr_ms": 4.5})


def test_simulation_written_in_tiles_across_rows(tmp_path):
    """simulation_writer: tiles of 4 flat voxels cross the T2 rows of a 3 × 5 grid (7 runs of
    (row, columns) each); the file equals the one written whole."""
    rng = np.random.default_rng(8)
    signal = rng.random((3, 5, 6)) + 1j * rng.random((3, 5, 6))
    sensitivities = {name: signal * k for k, name in enumerate(("R1", "R2", "M0", "B1"), start=1)}
    with io.simulation_writer(tmp_path / "tiles.h5", signal.shape, {"tr_s": 4.5e-3}) as writer:
        for start in range(0, 15, 4):
            part = slice(start, min(start + 4, 15))
            writer.write(part, signal.reshape(15, 6)[part],
                         {name: values.reshape(15, 6)[part] for name, values in sensitivities.items()})
        with pytest.raises(ValueError, match="must be"):
            writer.write(slice(0, 2), signal.reshape(15, 6)[:3], sensitivities)
    back = io.read_simulation(tmp_path / "tiles.h5")
    np.testing.assert_array_equal(back["signal"], signal)
    for name, values in sensitivities.items():
        np.testing.assert_array_equal(back["sensitivity"][name], values)


def test_b1_maps_from_hdf5_and_cfl(tmp_path):
    maps, attrs = maps_and_attrs()
    maps["B1"] = np.linspace(0.5, 1.5, 30).reshape(6, 5)
    io.write_maps(tmp_path / "maps.h5", maps, attrs)
    np.testing.assert_allclose(io.read_b1_map(tmp_path / "maps.h5", (6, 5)), maps["B1"], rtol=1e-6)
    io.write_cfl(tmp_path / "b1", maps["B1"].T)  # BART images are (x, y)
    np.testing.assert_allclose(io.read_b1_map(tmp_path / "b1", (6, 5)), maps["B1"], rtol=1e-6)
    with pytest.raises(InputError) as excinfo:
        io.read_b1_map(tmp_path / "b1", (5, 6))
    assert_one_line_error(excinfo, tmp_path / "b1")


def test_b0_maps_in_hertz_from_hdf5_and_cfl_negative_values_included(tmp_path):
    b0 = np.linspace(-80.0, 60.0, 30).reshape(6, 5)
    with h5py.File(tmp_path / "b0.h5", "w") as file:
        file["B0"] = b0
    np.testing.assert_array_equal(io.read_b0_map(tmp_path / "b0.h5", (6, 5)), b0)
    io.write_cfl(tmp_path / "b0", b0.T.astype(complex))  # BART images are (x, y)
    np.testing.assert_allclose(io.read_b0_map(tmp_path / "b0", (6, 5)), b0, rtol=1e-6)
    stack = np.stack([b0, -b0])
    with h5py.File(tmp_path / "stack.h5", "w") as file:
        file["B0"] = stack
    np.testing.assert_array_equal(io.read_b0_map(tmp_path / "stack.h5", (6, 5), 2), stack)
    for path, shape, words in ((tmp_path / "b0", (5, 6), "the B0 map has shape (6, 5)"),
                               (tmp_path / "maps.h5", (6, 5), None)):
        if words is None:  # a maps file has /B1 but no /B0
            maps, attrs = maps_and_attrs()
            io.write_maps(path, maps, attrs)
        with pytest.raises(InputError) as excinfo:
            io.read_b0_map(path, shape)
        assert_one_line_error(excinfo, path)
        assert words is None or words in str(excinfo.value)
    io.write_cfl(tmp_path / "complex", (b0 + 1j).T)
    with pytest.raises(InputError, match="the B0 map must be real"):
        io.read_b0_map(tmp_path / "complex", (6, 5))
    masked = np.where(b0 > 0, np.nan, b0)  # no value outside the object: kept as NaN
    for name, values in (("nan", masked), ("inf", np.where(b0 > 0, np.inf, b0)),
                         ("empty", np.full(b0.shape, np.nan))):
        with h5py.File(tmp_path / f"{name}.h5", "w") as file:
            file["B0"] = values
    np.testing.assert_array_equal(io.read_b0_map(tmp_path / "nan.h5", (6, 5)), masked)
    with pytest.raises(InputError, match="B0 map contains infinite values"):
        io.read_b0_map(tmp_path / "inf.h5", (6, 5))
    with pytest.raises(InputError, match="no value"):
        io.read_b0_map(tmp_path / "empty.h5", (6, 5))
    with h5py.File(tmp_path / "half.h5", "w") as file:  # slice 1 of the stack has no value
        file["B0"] = np.stack([b0, np.full(b0.shape, np.nan)])
    with pytest.raises(InputError, match=r"half.h5: the B0 map has no value \(NaN everywhere\) "
                                         "in slice 1 of the stack"):
        io.read_b0_map(tmp_path / "half.h5", (6, 5), 2)
    phasor = np.exp(1j * b0 / 100).T.copy()  # complex: refused, a NaN in it no way around that
    phasor[0, 0] = 0.2 + 1j * np.nan
    io.write_cfl(tmp_path / "phasor", phasor)
    with pytest.raises(InputError, match="the B0 map must be real"):
        io.read_b0_map(tmp_path / "phasor", (6, 5))
    io.write_cfl(tmp_path / "nanpart", np.where(b0 > 0, 0.2 + 1j * np.nan, b0).T)
    assert np.isnan(io.read_b0_map(tmp_path / "nanpart", (6, 5))[b0 > 0]).all()


def test_a_negative_b1_map_is_one_line(tmp_path):
    with h5py.File(tmp_path / "b1.h5", "w") as file:
        file["B1"] = -np.ones((6, 5))
    with pytest.raises(InputError) as excinfo:
        io.read_b1_map(tmp_path / "b1.h5", (6, 5))
    assert_one_line_error(excinfo, tmp_path / "b1.h5")
    assert "the B1 map has negative values (min -1)" in str(excinfo.value)



def test_maps_attributes_without_the_datasets(tmp_path):
    maps, attrs = maps_and_attrs()
    io.write_maps(tmp_path / "maps.h5", maps, attrs)
    full, header = io.read_maps(tmp_path / "maps.h5")["attrs"], io.read_maps_attributes(tmp_path / "maps.h5")
    assert header.keys() == full.keys()
    for name, value in full.items():
        np.testing.assert_equal(header[name], value)
    with h5py.File(tmp_path / "maps.h5", "a") as file:
        del file["coils"]
    for reader in (io.read_maps, io.read_maps_attributes):
        with pytest.raises(InputError, match="lacks /coils"):
            reader(tmp_path / "maps.h5")

# --- atomic writes ----------------------------------------------------------------------------


def fail_on_second_dataset(monkeypatch):
    original, calls = h5py.Group.create_dataset, []

    def create_dataset(self, *args, **kwargs):
        calls.append(args)
        if len(calls) == 2:
            raise RuntimeError("simulated crash while writing")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)


def test_maps_writing_is_atomic(tmp_path, monkeypatch):
    maps, attrs = maps_and_attrs()
    fail_on_second_dataset(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        io.write_maps(tmp_path / "maps.h5", maps, attrs)
    assert list(tmp_path.iterdir()) == []


def test_simulation_writing_is_atomic_and_keeps_an_old_file(tmp_path, monkeypatch):
    target = tmp_path / "sim.h5"
    target.write_bytes(b"previous result")
    signal = np.ones((1, 1, 4), complex)
    fail_on_second_dataset(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        io.write_simulation(target, signal, {name: signal for name in ("R1", "R2", "M0", "B1")}, {})
    assert list(tmp_path.iterdir()) == [target] and target.read_bytes() == b"previous result"


def test_writing_into_a_missing_directory_is_an_input_error(tmp_path):
    maps, attrs = maps_and_attrs()
    with pytest.raises(InputError) as excinfo:
        io.write_maps(tmp_path / "nowhere" / "maps.h5", maps, attrs)
    assert_one_line_error(excinfo, tmp_path / "nowhere" / "maps.h5")


# --- bad input --------------------------------------------------------------------------------


def forge_ismrmrd(path: Path, raw: io.RawData, edit_xml=lambda text: text, edit_table=lambda table: table,
                  drop: tuple[str, ...] = ()) -> Path:
    """An ISMRMRD file of `raw` with its XML text and acquisition table edited."""
    io.write_ismrmrd(path, raw)
    with h5py.File(path, "r") as file:
        text, table = file["dataset/xml"][0].decode(), file["dataset/data"][()]
    with h5py.File(path, "w") as file:
        if "xml" not in drop:
            file.create_dataset("dataset/xml", data=np.array([edit_xml(text).encode()], dtype=h5py.string_dtype()))
        if "data" not in drop:
            file.create_dataset("dataset/data", data=edit_table(table))
    return path


def with_nan(table):
    table["data"][3] = table["data"][3].copy()
    table["data"][3][5] = np.nan
    return table


def with_int_data(table):
    dtype = np.dtype([("head", table.dtype["head"]), ("traj", table.dtype["traj"]), ("data", "<i4", (2,))])
    forged = np.zeros(table.size, dtype)
    forged["head"] = table["head"]
    forged["traj"] = table["traj"]
    return forged


def xml_edit(old: str, new: str) -> dict:
    return {"edit_xml": lambda text: text.replace(old, new)}


BAD_ISMRMRD = {
    "TE > TR": xml_edit("<TE>2.25</TE>", "<TE>9.25</TE>"),
    "TE <= 0": xml_edit("<TE>2.25</TE>", "<TE>0</TE>"),
    "FA 0": xml_edit("<flipAngle_deg>45.0</flipAngle_deg>", "<flipAngle_deg>0</flipAngle_deg>"),
    "FA 180": xml_edit("<flipAngle_deg>45.0</flipAngle_deg>", "<flipAngle_deg>180</flipAngle_deg>"),
    "rf too long": xml_edit("<value>0.0009</value>", "<value>0.003</value>"),
    "bwtp 0": xml_edit("<value>3.5</value>", "<value>0</value>"),
    "image too small": xml_edit("<x>24</x>", "<x>3</x>"),
    "unknown sequence": xml_edit("IR-bSSFP", "GRE"),
    "missing bwtp": xml_edit("<name>bwtp</name>", "<name>bandwidth</name>"),
    "missing TR": xml_edit("<TR>4.5</TR>", ""),
    "TR not a number": xml_edit("<TR>4.5</TR>", "<TR>fast</TR>"),
    "malformed XML": xml_edit("</TR>", "</TX>"),
    "not ISMRMRD XML": dict(edit_xml=lambda t: "<html><body/></html>"),
    "trajectory too far": xml_edit("<x>24</x>", "<x>12</x>"),
    "NaN in data": dict(edit_table=with_nan),
    "empty data": dict(edit_table=lambda table: table[:0]),
    "wrong data dtype": dict(edit_table=with_int_data),
    "missing xml": dict(drop=("xml",)),
    "missing data": dict(drop=("data",)),
}


@needs_example
@pytest.mark.parametrize("case", BAD_ISMRMRD)
def test_bad_ismrmrd_files(example, tmp_path, case):
    path = forge_ismrmrd(tmp_path / "bad.h5", example, **BAD_ISMRMRD[case])
    for reader in (io.read_ismrmrd, io.read_raw):
        with pytest.raises(InputError) as excinfo:
            reader(path)
        assert_one_line_error(excinfo, path)


def write_empty_hdf5(path):
    h5py.File(path, "w").close()


def write_truncated(path):
    path.write_bytes(EXAMPLE.read_bytes()[: EXAMPLE.stat().st_size // 2])


BAD_FILES = {
    "garbage bytes": lambda path: path.write_bytes(bytes(range(256)) * 8),
    "empty file": lambda path: path.write_bytes(b""),
    "empty HDF5": write_empty_hdf5,
    "truncated HDF5": write_truncated,
    "missing file": lambda path: None,
    "HDF5 with an unknown format": lambda path: io.write_simulation(
        path, np.ones((1, 1, 1), complex), {name: np.ones((1, 1, 1), complex) for name in ("R1", "R2", "M0", "B1")}, {}),
}


@pytest.mark.parametrize("case", BAD_FILES)
@pytest.mark.parametrize("reader", [io.read_raw, io.read_ismrmrd, io.read_native, io.read_maps, io.read_truth])
def test_bad_files(tmp_path, case, reader):
    if case == "truncated HDF5" and not EXAMPLE.exists():
        pytest.skip(f"shared example data not found at {SHARED_DATA}")
    path = tmp_path / "input.h5"
    BAD_FILES[case](path)
    with pytest.raises(InputError) as excinfo:
        reader(path)
    assert_one_line_error(excinfo, path)


@pytest.mark.parametrize("layout", [{}, {"chunks": (1,)}, {"chunks": (7,)}, {"chunks": (4,), "maxshape": (None,)}])
def test_sequence_bytes_read_off_the_raw_storage(tmp_path, layout):
    """The variable-length fields' byte count, read from the raw storage without reading the
    sequences, equals what h5py reads (contiguous; chunks of 1, and of 7 and 4 that leave the
    last chunk part-filled); gzip-filtered data are not read so (None)."""
    from blochmap.service.io.files import sequence_bytes
    kind = np.dtype([("n", "<u2"), ("a", h5py.vlen_dtype(np.float32)), ("b", h5py.vlen_dtype(np.float32))])
    rows = np.zeros(23, kind)
    rng = np.random.default_rng(0)
    for row in rows:
        row["n"], row["a"], row["b"] = 3, rng.random(rng.integers(0, 9)).astype(np.float32), rng.random(rng.integers(1, 40)).astype(np.float32)
    with h5py.File(tmp_path / "t.h5", "w") as file:
        file.create_dataset("t", data=rows, **layout)
        file.create_dataset("z", data=rows, chunks=(5,), compression="gzip")
    with h5py.File(tmp_path / "t.h5", "r") as file:
        longest = max(range(23), key=lambda i: (rows[i]["b"].size, -i))
        expected = 4 * sum(row["a"].size + row["b"].size for row in rows)
        assert sequence_bytes(file["t"], ("a", "b")) == (expected, "b", longest, rows[longest]["b"].size)
        assert sequence_bytes(file["z"], ("a", "b")) is None


def test_sequence_bytes_are_not_read_off_a_file_with_other_address_sizes(tmp_path):
    """On disk a sequence takes 4 + address size + 4 bytes, in memory 16: with 4-byte addresses
    the raw layout is not the compound's, and a valid file had been refused as damaged."""
    from blochmap.service.io.files import check_sequence_lengths, sequence_bytes
    kind = np.dtype([("n", "<u2"), ("a", h5py.vlen_dtype(np.float32))])
    rows = np.zeros(5, kind)
    for row in rows:
        row["a"] = np.ones(3, np.float32)
    plist = h5py.h5p.create(h5py.h5p.FILE_CREATE)
    plist.set_sizes(4, 8)
    with h5py.File(h5py.h5f.create(os.fsencode(tmp_path / "small.h5"), fcpl=plist), "w") as file:
        file.create_dataset("t", data=rows, chunks=(2,))
    with h5py.File(tmp_path / "small.h5", "r") as file:
        assert sequence_bytes(file["t"], ("a",)) is None
        check_sequence_lengths(file["t"], ("a",))  # no refusal
        assert file["t"][()]["a"][4].tolist() == [1.0, 1.0, 1.0]


@needs_example
def test_a_damaged_sequence_length_is_refused_before_it_is_read(tmp_path):
    """One row's data length overwritten with 4e9: HDF5 would allocate and fill 16 GB before it
    finds the values missing (31 s on a scanner file with 30 kB overwritten); the lengths are
    checked against the file's size first."""
    path = tmp_path / "damaged.h5"
    path.write_bytes(EXAMPLE.read_bytes())
    path.chmod(0o644)
    with h5py.File(path, "r") as file:
        node = file["dataset/data"]
        chunks = []
        node.id.chunk_iter(chunks.append)
        kind = node.id.get_type()
        member = [kind.get_member_name(i) for i in range(kind.get_nmembers())].index(b"data")
        at = chunks[5].byte_offset + kind.get_member_offset(member) if chunks else \
            node.id.get_offset() + 5 * kind.get_size() + kind.get_member_offset(member)
    with open(path, "r+b") as file:
        file.seek(at)
        file.write((4_000_000_000).to_bytes(4, "little"))
    with pytest.raises(InputError, match="damaged") as excinfo:
        io.read_raw(path)
    assert_one_line_error(excinfo, path)
    assert "row 5's data: 4000000000 values" in str(excinfo.value)


def test_bad_native_values(tmp_path):
    raw = synthetic_raw()
    io.write_native(tmp_path / "raw.h5", raw)
    with h5py.File(tmp_path / "raw.h5", "a") as file:
        file.attrs["te_s"] = 5e-3
    with pytest.raises(InputError, match="TE") as excinfo:
        io.read_native(tmp_path / "raw.h5")
    assert_one_line_error(excinfo, tmp_path / "raw.h5")


@pytest.mark.parametrize("change, words", [
    ({"tr": 0.0}, "TR must be positive"), ({"te": 5e-3}, "longer than TR"), ({"flip_angle_deg": 0}, "flip angle"),
    ({"rf_duration": 2.25e-3}, "TR/2"), ({"rf_duration": 0.0}, "RF pulse duration"), ({"bwtp": -1.0}, "bwtp"),
    ({"sequence_type": "GRE"}, "sequence_type"), ({"inversion": "adiabatic"}, "inversion"),
    ({"trajectory_kind": "spiral"}, "trajectory"), ({"tr": float("nan")}, "finite"), ({"te": "2"}, "number"),
])
def test_protocol_validation(change, words):
    values = {**vars(synthetic_raw().protocol), **change}
    with pytest.raises(InputError, match=words) as excinfo:
        io.Protocol(**values)
    assert "\n" not in str(excinfo.value)


@pytest.mark.parametrize("change, words", [
    ({"kspace": np.full((12, 2, 16), np.nan, np.complex64)}, "NaN"),
    ({"trajectory": np.full((12, 16, 2), 4.5)}, "beyond"),
    ({"trajectory": np.zeros((12, 15, 2))}, "shape"),
    ({"repetition": np.arange(11)}, "one per acquisition"),
    ({"repetition": np.arange(12.0)}, "integers"),
    ({"image_shape": (2000, 8)}, "image size"),
    ({"fov": (0.2, -1.0)}, "field of view"),
    ({"kspace": np.zeros((0, 2, 16), np.complex64), "repetition": [], "inversion": [], "spoke": []}, "non-empty"),
])
def test_raw_data_validation_names_the_source(change, words):
    raw = synthetic_raw()
    values = {**{field: getattr(raw, field) for field in raw.__dataclass_fields__}, **change}
    with pytest.raises(InputError, match=words) as excinfo:
        io.RawData(**values)
    assert str(excinfo.value).startswith("synthetic: ") and "\n" not in str(excinfo.value)


def test_bad_cfl_and_toml(tmp_path):
    io.write_cfl(tmp_path / "k", np.ones((1, 8, 1, 2), np.complex64))
    (tmp_path / "k.cfl").write_bytes((tmp_path / "k.cfl").read_bytes()[:-8])
    with pytest.raises(InputError, match="truncated") as excinfo:
        io.read_cfl(tmp_path / "k")
    assert_one_line_error(excinfo, tmp_path / "k.cfl")
    (tmp_path / "p.toml").write_text("tr_s = [")
    with pytest.raises(InputError, match="TOML") as excinfo:
        io.read_raw(tmp_path / "p.toml")
    assert_one_line_error(excinfo, tmp_path / "p.toml")
    (tmp_path / "q.toml").write_text('kspace = "k"\ntrajectory = "t"\n' + PROTOCOL_TOML.replace("bwtp", "bwtp_typo"))
    with pytest.raises(InputError, match="bwtp") as excinfo:
        io.read_raw(tmp_path / "q.toml")
    assert_one_line_error(excinfo, tmp_path / "q.toml")
    with pytest.raises(InputError) as excinfo:
        io.read_raw(tmp_path / "k.cfl")
    assert_one_line_error(excinfo, tmp_path / "k.cfl")


def test_protocol_and_config_files_may_start_with_a_byte_order_mark(tmp_path):
    """Sequence files took a UTF-8 BOM (Windows editors write one), protocol TOML did not."""
    path = tmp_path / "protocol.toml"
    path.write_bytes(b"\xef\xbb\xbftr_s = 0.0045\nbwtp = 3.5\n")
    assert io.read_protocol(path).values == {"tr_s": 0.0045, "bwtp": 3.5}
    path.write_bytes(b"tr_s = 0.0045\n# \xfc\n")
    with pytest.raises(InputError) as excinfo:
        io.read_protocol(path)
    assert "not UTF-8 text" in str(excinfo.value) and "\n" not in str(excinfo.value)


def test_a_name_that_is_not_utf8_is_stored_with_its_bytes_escaped(tmp_path):
    """A Latin-1 input name (Python holds it with a lone surrogate) made writing the maps fail
    with UnicodeEncodeError after the whole reconstruction."""
    from blochmap.service.io.files import storable_text
    name = os.fsdecode(b"caf\xe9.h5")
    assert storable_text(name) == "caf\\xe9.h5" and storable_text("café.h5") == "café.h5"
    zeros = np.zeros((2, 2), np.float32)
    io.write_maps(tmp_path / "m.h5", {"T1": zeros, "T2": zeros, "M0": zeros.astype(np.complex64),
                                      "coils": zeros[None].astype(np.complex64)},
                  {"config": {}, "residual": [1.0], "time_per_step": [0.1], "source": name})
    assert io.read_maps(tmp_path / "m.h5")["attrs"]["source"] == "caf\\xe9.h5"


def test_hdf5_output_writes_nothing_when_the_block_fails(tmp_path):
    """Files are built in memory and written in plain writes (a full disk had crashed h5py's
    close with SIGSEGV): an exception inside the block leaves no file and no temporary."""
    from blochmap.service.io.files import hdf5_output
    with pytest.raises(RuntimeError):
        with hdf5_output(tmp_path / "x.h5") as file:
            file["a"] = np.arange(3)
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []
    with hdf5_output(tmp_path / "x.h5") as file:
        file["a"] = np.arange(3)
    with h5py.File(tmp_path / "x.h5", "r") as file:
        assert file["a"][()].tolist() == [0, 1, 2]
    assert [path.name for path in tmp_path.iterdir()] == ["x.h5"]


def test_bart_paths_of_a_name_too_long_for_a_suffix_are_absent(tmp_path):
    """A 255-byte name with '.cfl' or '.toml' appended raised ENAMETOOLONG (a traceback)."""
    name = tmp_path / ("M" * 252 + ".h5")
    name.write_bytes(b"x")
    header, data = io.cfl_paths(name)
    assert header.name.endswith(".h5.hdr") and data.name.endswith(".h5.cfl")  # no such files
    assert io.bart.described_files(name) == []
