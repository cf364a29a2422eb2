"""NIfTI maps: layout (x, y, slice), float32, units, and an affine that puts every voxel centre
at its scanner position (metres LPS → millimetres RAS), checked by hand on an oblique stack."""
import json
import math
from pathlib import Path

import h5py
import nibabel
import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.service.io import nifti
from helpers.scanner_files import SCANNER

NY, NX = 6, 8
FOV = (0.09, 0.16)  # (fov_y, fov_x) [m]: pixels 15 mm (y) × 20 mm (x)
COS, SIN = math.cos(math.radians(30)), math.sin(math.radians(30))
OBLIQUE = dict(read_dir=(COS, SIN, 0.0), phase_dir=(-SIN, COS, 0.0), slice_dir=(0.0, 0.0, 1.0))
"""Read direction rotated by 30° about z (phase direction with it), axial slices."""


def _raw(n_slices=2, geometry=None) -> io.RawData:
    """Small Cartesian RawData with `n_slices` slices (only its geometry matters here)."""
    n = 2 * n_slices
    protocol = io.Protocol(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45, rf_duration=0.9e-3, bwtp=3.5,
                           rf_window=0.46, n_repetitions=2, trajectory_kind="cartesian")
    return io.RawData(kspace=np.ones((n, 1, NX), np.complex64), trajectory=None,
                      repetition=np.tile([0, 1], n_slices), inversion=np.zeros(n, int),
                      spoke=np.zeros(n, int), image_shape=(NY, NX), fov=FOV, protocol=protocol,
                      source="synthetic.h5", slice=np.repeat(np.arange(n_slices), 2),
                      geometry=geometry)


def _oblique_geometry(positions_mm) -> tuple:
    return tuple(io.SliceGeometry(position=tuple(v / 1000 for v in position), thickness=5e-3, **OBLIQUE)
                 for position in positions_mm)


def _maps(n_slices=2, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    shape = (n_slices, NY, NX) if n_slices > 1 else (NY, NX)
    return {"T1": rng.uniform(0.3, 2.0, shape), "T2": rng.uniform(0.02, 0.3, shape),
            "M0": rng.standard_normal(shape) + 1j * rng.standard_normal(shape),
            "coils": np.ones((n_slices, 2, NY, NX) if n_slices > 1 else (2, NY, NX), complex),
            "B1": rng.uniform(0.8, 1.2, shape)}


def _position(image: nibabel.Nifti1Image, i, j, k) -> np.ndarray:
    return (image.affine @ [i, j, k, 1])[:3]


def test_two_slice_maps_round_trip(tmp_path):
    maps = _maps()
    written = nifti.write_maps_nifti(tmp_path / "nifti", maps, _raw(2, _oblique_geometry([(10, -20, 30), (10, -20, 36)])))
    assert [path.name for path in written] == ["T1.nii.gz", "T2.nii.gz", "M0.nii.gz", "B1.nii.gz"]
    for name in ("T1", "T2", "B1"):
        back = nifti.read_nifti_map(tmp_path / "nifti" / f"{name}.nii.gz")
        assert back.shape == (2, NY, NX)
        np.testing.assert_array_equal(back, maps[name].astype(np.float32))
    np.testing.assert_allclose(nifti.read_nifti_map(tmp_path / "nifti" / "M0.nii.gz"),
                               np.abs(maps["M0"]), rtol=1e-6)
    image = nibabel.load(tmp_path / "nifti" / "T1.nii.gz")  # nibabel's own reading: (x, y, slice)
    data = np.asarray(image.dataobj)
    assert data.shape == (NX, NY, 2) and data.dtype == np.float32
    assert data[5, 2, 1] == np.float32(maps["T1"][1, 2, 5])  # data[ix, iy, k] = map[k, iy, ix]
    assert not [path for path in (tmp_path / "nifti").iterdir() if path.name.startswith(".")]


def test_affine_puts_voxel_centres_at_their_scanner_positions(tmp_path):
    # Slice centres at (10, -20, 30) and (10, -20, 36) mm LPS: 6 mm spacing, 5 mm thick.
    raw = _raw(2, _oblique_geometry([(10, -20, 30), (10, -20, 36)]))
    nifti.write_maps_nifti(tmp_path, _maps(), raw)
    image = nibabel.load(tmp_path / "T2.nii.gz")
    # The centre voxel (nx/2, ny/2) of slice 0 is the slice centre; RAS = (−L, −P, S).
    np.testing.assert_allclose(_position(image, 4, 3, 0), [-10, 20, 30], atol=1e-4)
    # One pixel along x in slice 1: + 20 mm · read_dir = (+17.32, +10, 0) mm LPS.
    np.testing.assert_allclose(_position(image, 5, 3, 1), [-(10 + 20 * COS), -(-20 + 20 * SIN), 36], atol=1e-4)
    # One pixel along y: + 15 mm · phase_dir = (−7.5, +12.99, 0) mm LPS.
    np.testing.assert_allclose(_position(image, 4, 4, 0), [-(10 - 15 * SIN), -(-20 + 15 * COS), 30], atol=1e-4)
    # The first voxel: − nx/2 pixels along read, − ny/2 along phase.
    corner_lps = np.array([10, -20, 30]) - 4 * 20 * np.array([COS, SIN, 0]) - 3 * 15 * np.array([-SIN, COS, 0])
    np.testing.assert_allclose(_position(image, 0, 0, 0), corner_lps * [-1, -1, 1], atol=1e-4)
    assert image.header.get_zooms() == pytest.approx((20, 15, 6))  # mm: Δx, Δy, spacing (not 5 mm)
    assert image.header.get_xyzt_units() == ("mm", "sec")
    assert int(image.header["sform_code"]) == 1 and int(image.header["qform_code"]) == 1
    np.testing.assert_allclose(image.get_qform(), image.get_sform(), atol=1e-4)


def test_descending_slices_get_a_negative_slice_column(tmp_path):
    raw = _raw(3, _oblique_geometry([(0, 0, 12), (0, 0, 8), (0, 0, 4)]))
    nifti.write_maps_nifti(tmp_path, _maps(3), raw)
    image = nibabel.load(tmp_path / "T1.nii.gz")
    for k, z in enumerate((12, 8, 4)):
        np.testing.assert_allclose(_position(image, 4, 3, k), [0, 0, z], atol=1e-4)
    np.testing.assert_allclose(image.get_qform(), image.get_sform(), atol=1e-4)


def test_single_slice_map_is_a_3d_file_with_the_default_geometry(tmp_path):
    maps = _maps(1)
    del maps["B1"]
    written = nifti.write_maps_nifti(tmp_path / "out", maps, _raw(1))
    assert [path.name for path in written] == ["T1.nii.gz", "T2.nii.gz", "M0.nii.gz"]
    image = nibabel.load(tmp_path / "out" / "M0.nii.gz")
    assert image.shape == (NX, NY, 1) and image.get_data_dtype() == np.float32
    # geometry None: read along x, phase along y, 5 mm axial slice at the origin (LPS → RAS).
    np.testing.assert_allclose(image.affine, [[-20, 0, 0, 80], [0, -15, 0, 45], [0, 0, 5, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(_position(image, 4, 3, 0), [0, 0, 0])
    back = nifti.read_nifti_map(tmp_path / "out" / "T1.nii.gz")
    assert back.shape == (NY, NX) and back.dtype == np.float64
    np.testing.assert_array_equal(back, maps["T1"].astype(np.float32))


def test_single_slice_thickness_is_the_slice_column(tmp_path):
    geometry = (io.SliceGeometry(position=(0.0, 0.0, 0.0), read_dir=(0, 1, 0), phase_dir=(0, 0, 1),
                                 slice_dir=(1, 0, 0), thickness=3e-3),)  # a sagittal slice
    nifti.write_maps_nifti(tmp_path, _maps(1), _raw(1, geometry))
    affine = nibabel.load(tmp_path / "T1.nii.gz").affine
    np.testing.assert_allclose(affine[:3, :3], [[0, 0, -3], [-20, 0, 0], [0, 15, 0]])


def test_bad_outputs_and_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist") as error:
        nifti.write_maps_nifti(tmp_path / "missing" / "nifti", _maps(), _raw(2))
    assert "\n" not in str(error.value)
    uneven = _raw(3, _oblique_geometry([(0, 0, 0), (0, 0, 5), (0, 0, 12)]))
    with pytest.raises(InputError, match="synthetic.h5: .*equally spaced"):
        nifti.write_maps_nifti(tmp_path / "uneven", _maps(3), uneven)
    (tmp_path / "bad.nii.gz").write_bytes(b"not a nifti file at all")
    with pytest.raises(InputError, match="bad.nii.gz") as error:
        nifti.read_nifti_map(tmp_path / "bad.nii.gz")
    assert "\n" not in str(error.value)
    with pytest.raises(InputError, match="no such file"):
        nifti.read_nifti_map(tmp_path / "absent.nii.gz")


def test_a_nifti_directory_that_cannot_be_written_is_refused_before_the_work(tmp_path):
    """Checked by creating a file there (as the maps would be), also as root: /sys refuses it,
    and /proc has no room for a new directory; a chmod 555 folder does the same for users."""
    for directory in (Path("/sys/kernel"), Path("/proc/blochmap-nifti")):
        if not directory.parent.is_dir():
            pytest.skip(f"{directory.parent} not found")
        with pytest.raises(InputError, match="cannot write the output of --nifti") as error:
            nifti.check_output(directory, _raw(1))
        assert "\n" not in str(error.value)
    nifti.check_output(tmp_path / "new", _raw(1))  # a directory still to be made: fine
    assert not (tmp_path / "new").exists() and not list(tmp_path.iterdir())


def test_a_map_an_earlier_run_left_is_removed(tmp_path):
    """A reused --nifti folder kept the T2.nii.gz of the scan before an IR-FLASH one, and
    `blochmap analyze` then read that T2 as this scan's."""
    nifti.write_maps_nifti(tmp_path, _maps(1), _raw(1))
    messages = []
    maps = {name: value for name, value in _maps(1).items() if name not in ("T2", "B1")}
    written = nifti.write_maps_nifti(tmp_path, maps, _raw(1), messages.append)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["M0.nii.gz", "T1.nii.gz"]
    assert sorted(path.name for path in written) == ["M0.nii.gz", "T1.nii.gz"]
    assert len(messages) == 2 and all("an earlier run" in line for line in messages)


@pytest.mark.parametrize("directions, words", [
    (dict(read_dir=(2.0, 0.0, 0.0), phase_dir=(0.0, 1.0, 0.0), slice_dir=(0.0, 0.0, 1.0)),
     "lengths 2, 1, 1"),
    (dict(read_dir=(1.0, 0.0, 0.0), phase_dir=(math.sin(0.17), math.cos(0.17), 0.0),
          slice_dir=(0.0, 0.0, 1.0)), "read·phase 0.169"),
])
def test_directions_that_are_not_orthonormal_are_refused(directions, words):
    """A non-unit read_dir gave 16.7 mm voxels for a 200 mm / 24 px FOV, and skewed
    directions an sform and a qform that place voxels apart; now refused before the work."""
    geometry = (io.SliceGeometry(position=(0.0, 0.0, 0.0), thickness=5e-3, **directions),)
    with pytest.raises(InputError) as excinfo:
        nifti.check_output(Path("maps.nifti"), _raw(1, geometry))
    assert "not orthonormal" in str(excinfo.value) and words in str(excinfo.value)


def test_a_zero_slice_direction_is_read_times_phase():
    geometry = (io.SliceGeometry(position=(0.0, 0.0, 0.0), thickness=5e-3,
                                 read_dir=(0.0, 1.0, 0.0), phase_dir=(1.0, 0.0, 0.0),
                                 slice_dir=(0.0, 0.0, 0.0)),)
    affine = nifti.nifti_affine(geometry, (NY, NX), FOV, 1)
    np.testing.assert_allclose(affine[:3, 2], [0.0, 0.0, -5.0])  # LPS (0, 0, −1) · 5 mm


def test_a_map_file_blochmap_did_not_write_is_kept_and_refused_first(tmp_path):
    """The stale-map removal deleted any T2.nii.gz, a user's own spin-echo T2 too."""
    (tmp_path / "T2.nii.gz").write_bytes(b"the user's own T2")
    with pytest.raises(InputError) as excinfo:
        nifti.check_output(tmp_path, _raw(1))
    assert "T2.nii.gz, which blochmap did not write" in str(excinfo.value)
    maps = {name: value for name, value in _maps(1).items() if name != "T2"}
    nifti.write_maps_nifti(tmp_path, maps, _raw(1))  # the API alone: removes only its own maps
    assert (tmp_path / "T2.nii.gz").read_bytes() == b"the user's own T2"
    nifti.write_maps_nifti(tmp_path / "ours", _maps(1), _raw(1))
    nifti.check_output(tmp_path / "ours", _raw(1))  # its own maps: fine to replace


def test_t1_maps_without_t2_beside_them_are_read_with_t2_nan(tmp_path):
    """reconstruct --nifti writes T1 and M0 alone for IR-FLASH: analyze refused them ('the T2
    map beside it does not exist') while it read the maps file of the same run."""
    from blochmap.service.io.foreign_maps import read_any_maps

    maps = _maps(1)
    del maps["T2"]
    nifti.write_maps_nifti(tmp_path / "flash", maps, _raw(1))
    assert not (tmp_path / "flash" / "T2.nii.gz").exists()
    read = read_any_maps(tmp_path / "flash" / "T1.nii.gz")
    np.testing.assert_allclose(read["T1"], maps["T1"], rtol=1e-6)
    assert read["T2"].shape == maps["T1"].shape and np.isnan(read["T2"]).all()
    io.write_cfl(tmp_path / "lone_T1", maps["T1"].T)  # BART maps likewise
    assert np.isnan(read_any_maps(tmp_path / "lone_T1.cfl")["T2"]).all()


def test_a_t1_map_alone_written_by_nibabel_is_read_in_our_orientation(tmp_path):
    """Another tool's NIfTI (nibabel, x the first axis, no T2 beside it): T1 on map[iy, ix]."""
    from blochmap.service.io.foreign_maps import read_any_maps

    t1 = np.arange(NY * NX, dtype=np.float32).reshape(NY, NX) / (NY * NX) + 0.5
    nibabel.save(nibabel.Nifti1Image(t1.T[:, :, None], np.diag([2.0, 2.0, 5.0, 1.0])),
                 tmp_path / "T1.nii.gz")
    read = read_any_maps(tmp_path / "T1.nii.gz")
    np.testing.assert_array_equal(read["T1"], t1)
    assert np.isnan(read["T2"]).all() and read["M0"] is None


def test_a_label_stack_is_read_on_map_iy_ix_and_whole_numbers_only(tmp_path):
    """A NIfTI ROI (x, y, slice) follows the maps' rule labels[k, iy, ix] = data[ix, iy, k]
    (non-square, so a transpose cannot pass); float labels 1.0, 2.0 are integers, 2.5 is not."""
    labels = np.arange(2 * NY * NX).reshape(2, NY, NX) % 5
    path = tmp_path / "roi.nii.gz"
    nibabel.save(nibabel.Nifti1Image(np.transpose(labels, (2, 1, 0)).astype(np.float32), np.eye(4)), path)
    read = nifti.read_nifti_labels(path)
    assert read.dtype == np.int64
    np.testing.assert_array_equal(read, labels)
    nibabel.save(nibabel.Nifti1Image(np.full((NX, NY, 1), 2.5, np.float32), np.eye(4)), path)
    with pytest.raises(InputError, match=r"roi.nii.gz: ROI labels must be whole numbers.*e.g. 2.5"):
        nifti.read_nifti_labels(path)


def test_a_b1_map_written_by_nibabel_is_read_on_map_iy_ix(tmp_path):
    """`--b1-map b1.nii.gz` said 'is not an HDF5 file'; a NIfTI B1 map (x the first axis, as
    blochmap writes and reads maps) is taken now."""
    b1 = 0.8 + 0.01 * np.arange(6 * 5, dtype=float).reshape(6, 5)  # map[iy, ix], not symmetric
    nibabel.save(nibabel.Nifti1Image(b1.T[:, :, None].astype(np.float32), np.eye(4)),
                 tmp_path / "b1.nii.gz")
    np.testing.assert_allclose(io.read_b1_map(tmp_path / "b1.nii.gz", (6, 5)), b1, rtol=1e-6)
    with pytest.raises(InputError, match="the B1 map has shape"):
        io.read_b1_map(tmp_path / "b1.nii.gz", (5, 6))


def test_maps_stored_in_another_orientation_or_resolution_are_placed_by_their_affine(tmp_path):
    """A field or B1 map from another tool (dcm2niix flips rows, some swap axes, a field-map
    scan has its own resolution) is placed on the data's grid by the two affines: moved axes
    exactly, a 2× finer map by interpolation (exact for this linear ramp), voxels with no
    value left out of the interpolation; a map elsewhere is refused; on the data's own grid,
    or without a slice geometry, the stored voxels are taken as they are."""
    raw = _raw(2, _oblique_geometry([(10.0, -5.0, 0.0), (10.0, -5.0, 6.0)]))
    target = nifti.nifti_affine(raw.geometry, raw.image_shape, raw.fov, 2)
    k, iy, ix = np.mgrid[0:2, 0:NY, 0:NX]
    ramp = 2.0 * ix - 3.0 * iy + 7.0 * k + 0.5  # map[k, iy, ix] [Hz]
    volume = ramp.transpose(2, 1, 0)  # (x, y, slice)
    flip = np.eye(4)
    flip[1, 1], flip[1, 3] = -1.0, NY - 1
    swap = np.eye(4)[[1, 0, 2, 3]]
    finer = np.diag([0.5, 0.5, 1.0, 1.0])
    finer[:2, 3] = -0.25
    u, v = np.meshgrid(np.arange(2 * NX), np.arange(2 * NY), indexing="ij")
    fine = np.stack([2.0 * (u - 0.5) / 2 - 3.0 * (v - 0.5) / 2 + 7.0 * s + 0.5 for s in (0, 1)], -1)
    masked = volume[:, ::-1].copy()
    masked[0, 0, 0] = np.nan  # no value at data voxel (k 0, iy NY − 1, ix 0), none elsewhere
    cases = {"same": (volume, target), "flipped": (volume[:, ::-1], target @ flip),
             "swapped": (volume.transpose(1, 0, 2), target @ swap),
             "finer": (fine, target @ finer), "masked": (masked, target @ flip)}
    for name, (stored, affine) in cases.items():
        nibabel.save(scanner_image(stored, affine), tmp_path / f"{name}.nii")
        notes = []
        placed = io.read_b0_map(tmp_path / f"{name}.nii", raw.image_shape, 2, raw, notes)
        expected = ramp.copy()
        if name == "masked":
            expected[0, NY - 1, 0] = np.nan
        np.testing.assert_allclose(placed, expected, atol=1e-5, err_msg=name)
        assert (notes == []) == (name == "same"), (name, notes)
        assert all("placed on the data's 8×6 grid by its NIfTI affine" in n for n in notes)
    far = target.copy()
    far[:3, 3] += 500.0
    nibabel.save(scanner_image(volume, far), tmp_path / "far.nii")
    with pytest.raises(InputError, match=r"far.nii: placed by its NIfTI affine, the map covers 0 % "
                                         r"of data slice 0 \(at .* mm RAS; the map's centre"):
        io.read_b0_map(tmp_path / "far.nii", raw.image_shape, 2, raw)
    one_slice = scanner_image(0.9 + 0.01 * volume[:, :, :1], target)  # covers slice 0 only
    nibabel.save(one_slice, tmp_path / "one.nii")
    with pytest.raises(InputError, match="covers 0 % of data slice 1"):
        io.read_b1_map(tmp_path / "one.nii", raw.image_shape, 2, raw)
    nibabel.save(scanner_image(0.9 + 0.01 * volume[:, ::-1], target @ flip), tmp_path / "b1.nii")
    np.testing.assert_allclose(io.read_b1_map(tmp_path / "b1.nii", raw.image_shape, 2, raw),
                               0.9 + 0.01 * ramp, rtol=1e-6)
    nibabel.save(scanner_image(-volume[:, ::-1], target @ flip), tmp_path / "negative.nii")
    with pytest.raises(InputError, match="the B1 map has negative values"):  # as stored: refused
        io.read_b1_map(tmp_path / "negative.nii", raw.image_shape, 2, raw)
    bare = _raw(2)  # no slice geometry: the default grid --nifti writes for such data
    default = nifti.nifti_affine(None, bare.image_shape, bare.fov, 2)
    nibabel.save(scanner_image(volume[:, ::-1], default @ flip), tmp_path / "default.nii")
    notes = []
    np.testing.assert_allclose(io.read_b0_map(tmp_path / "default.nii", raw.image_shape, 2, bare,
                                              notes), ramp, atol=1e-5)
    assert "the data have no slice geometry: the default axial grid" in notes[0]
    notes = []  # a scanner map elsewhere: the data cannot say where they are, stored order
    stored = io.read_b0_map(tmp_path / "flipped.nii", raw.image_shape, 2, bare, notes)
    np.testing.assert_allclose(stored, ramp[:, ::-1], atol=1e-5)
    assert "taken in stored voxel order (x first): the data have no slice geometry" in notes[0]
    aligned = nibabel.Nifti1Image(volume[:, ::-1].astype(np.float32), target @ flip)  # code 2
    nibabel.save(aligned, tmp_path / "aligned.nii")
    notes = []
    stored = io.read_b0_map(tmp_path / "aligned.nii", raw.image_shape, 2, raw, notes)
    np.testing.assert_allclose(stored, ramp[:, ::-1], atol=1e-5)
    assert len(notes) == 1 and "taken in stored voxel order" in notes[0]


def scanner_image(volume: np.ndarray, affine: np.ndarray) -> nibabel.Nifti1Image:
    """A NIfTI image in scanner coordinates (sform and qform code 1, as blochmap's --nifti
    writer and dcm2niix store them)."""
    image = nibabel.Nifti1Image(volume.astype(np.float32), affine)
    image.set_sform(affine, code=1)
    image.set_qform(affine, code=1)
    return image


SCANNER24 = SCANNER  # the shared data (BLOCHMAP_SHARED_DATA, else ../shared/data)


@pytest.mark.skipif(not SCANNER24.exists(), reason="shared data absent")
def test_fit_places_a_nifti_b1_map_as_reconstruct_does(tmp_path, capsys):
    """`blochmap fit --b1-map`: a B1 ramp stored with flipped rows in scanner coordinates gives
    the maps of the same ramp as HDF5 on the data's grid."""
    from blochmap.service.cli import main
    protocol = SCANNER24.with_name("scanner24-singleslice.protocol.toml")
    raw = io.read_raw(SCANNER24, io.read_protocol(protocol))
    target = nifti.nifti_affine(raw.geometry, raw.image_shape, raw.fov, 1)
    ny, nx = raw.image_shape
    ramp = 0.9 + 0.01 * np.arange(ny)[:, None] * np.ones((1, nx))  # map[iy, ix]
    with h5py.File(tmp_path / "b1.h5", "w") as file:
        file["B1"] = ramp
    flip = np.eye(4)
    flip[1, 1], flip[1, 3] = -1.0, ny - 1
    nibabel.save(scanner_image(ramp.T[:, ::-1, None], target @ flip), tmp_path / "b1.nii.gz")
    outputs = {}
    for name in ("b1.h5", "b1.nii.gz"):
        outputs[name] = tmp_path / f"fit-{name}.h5"
        assert main(["fit", "--model", "ir-bssfp-analytic", str(SCANNER24), "--protocol",
                     str(protocol), "--b1-map", str(tmp_path / name), "-o",
                     str(outputs[name])]) == 0
    assert "placed on the data's 24×24 grid" in capsys.readouterr().err
    with h5py.File(outputs["b1.h5"]) as one, h5py.File(outputs["b1.nii.gz"]) as two:
        a, b = one["T1"][...], two["T1"][...]
    # the pixel fit's edge pixels move with finufft's thread order from run to run (a run
    # without any B1 map twice: 74 / 73 failed pixels); the fitted ones agree
    both = np.isfinite(a) & np.isfinite(b) & (a > 0)
    assert both.sum() > 200 and np.median(np.abs(b[both] / a[both] - 1)) < 1e-4


@pytest.mark.skipif(not SCANNER24.exists(), reason="shared data absent")
def test_reconstruct_logs_and_stores_how_a_nifti_b0_map_was_placed(tmp_path, capsys):
    """The shared scanner file (an oblique-free but real slice geometry) with a field map stored
    with flipped rows: the /B0 the model used is the map on the data's grid, and the placement
    note is in the log and in the maps file's notes."""
    from blochmap.service.cli import main
    protocol = SCANNER24.with_name("scanner24-singleslice.protocol.toml")
    raw = io.read_raw(SCANNER24, io.read_protocol(protocol))
    target = nifti.nifti_affine(raw.geometry, raw.image_shape, raw.fov, 1)
    ny, nx = raw.image_shape
    field = 1.5 * np.arange(ny)[:, None] - 0.5 * np.arange(nx)[None, :]  # map[iy, ix] [Hz]
    flip = np.eye(4)
    flip[1, 1], flip[1, 3] = -1.0, ny - 1
    nibabel.save(scanner_image(field.T[:, ::-1, None], target @ flip), tmp_path / "b0.nii.gz")
    assert main(["reconstruct", str(SCANNER24), "--protocol", str(protocol), "--b0-map",
                 str(tmp_path / "b0.nii.gz"), "--steps", "1", "-o", str(tmp_path / "m.h5")]) == 0
    assert "note: " + str(tmp_path / "b0.nii.gz") + ": placed on the data's 24×24 grid" \
        in capsys.readouterr().err
    maps = io.read_maps(tmp_path / "m.h5")
    np.testing.assert_allclose(maps["B0"], field, atol=1e-4)
    assert any("placed on the data's 24×24 grid" in note
               for note in json.loads(maps["attrs"]["notes"]))
