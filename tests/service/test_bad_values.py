"""Bad values found by a bad-input campaign (issue #12's session of December 24): each is one
line ``blochmap: error: …`` naming what is wrong, before the long work where it can be, and the
inputs stay as they were.

Inputs: a 16² phantom of blochmap's (``blochmap phantom``, 2 coils, 200 TRs) and, for the BART
description, the shared tubes24 data written as BART files (tests/helpers/scanner_files.py).
"""
import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.service.reconstruct import measured_b1

from helpers.commands import blochmap, digest, refused
from helpers.messages import assert_readable
from helpers.scanner_files import TUBES
from helpers.scanner_files import TUBES, needs_shared

@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    folder = tmp_path_factory.mktemp("phantom")
    done = blochmap("phantom", "-o", folder / "p", "--size", 16, "--coils", 2,
                    "--repetitions", 200)
    assert done.returncode == 0, done.stderr
    with h5py.File(folder / "p.truth.h5") as truth:
        label = truth["label"][()]
    return folder / "p.ismrmrd.h5", label


def b1_file(path, values) -> Path:
    with h5py.File(path, "w") as file:
        file["B1"] = np.asarray(values, np.float32)
    return path


# --- B1 maps ----------------------------------------------------------------------------------


def test_a_measured_b1_map_masked_to_the_object_is_filled_from_its_nearest_value():
    """A scanner's B1 map is 0 outside the object, where the dilated support reaches: such a
    voxel takes the nearest measured B1 (it was a 'b1 must be positive' traceback)."""
    b1 = np.zeros((6, 6))
    b1[2:4, 2:4] = [[0.8, 0.9], [1.0, 1.1]]
    support = np.zeros((6, 6), bool)
    support[1:5, 1:5] = True
    filled, note = measured_b1(b1, support, "scan.h5")
    assert filled[1, 1] == 0.8 and filled[4, 4] == 1.1 and filled[1, 4] == 0.9
    np.testing.assert_array_equal(filled[2:4, 2:4], b1[2:4, 2:4])
    assert "12 of the 16 support voxels" in note
    same, none = measured_b1(np.where(b1 > 0, b1, 1.0), support, "scan.h5")
    assert none is None


def test_a_few_measured_b1_values_beyond_the_bounds_are_clipped_not_refused():
    """Noise at an object's edge (0.02, 5) must not stop a run whose map is relative B1."""
    b1 = np.full((4, 4), 1.0)
    b1[0, 0], b1[3, 3] = 0.02, 5.0
    filled, note = measured_b1(b1, np.ones((4, 4), bool), "scan.h5")
    assert filled[0, 0] == 0.1 and filled[3, 3] == 3.0 and filled[1, 1] == 1.0
    assert "2 support voxels outside 0.1–3: clipped" in note


@pytest.mark.parametrize("values, words", [
    (np.zeros((4, 4)), ["no value above 0", "support"]),
    (np.full((4, 4), 95.0), ["median", "95", "[0.1, 3]", "percent or in degrees"]),
    (np.full((4, 4), 1e6), ["1e+06", "[0.1, 3]"]),
])
def test_a_b1_map_without_values_or_in_other_units_is_one_line(values, words):
    with pytest.raises(InputError) as error:
        measured_b1(values, np.ones((4, 4), bool), "scan.h5")
    assert_readable(error, "scan.h5: the B1 map", *words)


def test_a_masked_b1_map_reconstructs_and_says_so(phantom, tmp_path):
    raw, label = phantom
    b1 = b1_file(tmp_path / "b1.h5", np.where(label > 0, 1.0, 0.0))
    done = blochmap("reconstruct", raw, "--b1-map", b1, "--steps", 1, "-o", tmp_path / "m.h5")
    assert done.returncode == 0, done.stderr
    assert "the nearest measured B1 is used there" in done.stderr
    assert "Traceback" not in done.stderr
    assert f"B1 fixed to the measured map {Path(b1).resolve()} (1 … 1 on the support)" \
        in done.stderr
    with h5py.File(tmp_path / "m.h5") as maps:  # the maps file names the map that fixed B1
        assert json.loads(maps.attrs["config"])["b1_file"] == str(Path(b1).resolve())


def test_a_b1_map_in_percent_and_a_b1_map_with_estimate_b1_are_refused(phantom, tmp_path):
    raw, _ = phantom
    percent = b1_file(tmp_path / "b1.h5", np.full((16, 16), 95.0))
    refused(blochmap("reconstruct", raw, "--b1-map", percent, "-o", tmp_path / "m.h5"),
            "percent or in degrees")
    fine = b1_file(tmp_path / "b1ok.h5", np.ones((16, 16)))
    refused(blochmap("reconstruct", raw, "--b1-map", fine, "--estimate-b1",
                     "-o", tmp_path / "m.h5"), "--b1-map and --estimate-b1 exclude each other")
    assert not (tmp_path / "m.h5").exists()


# --- outputs ----------------------------------------------------------------------------------


def test_an_existing_read_only_output_is_not_replaced(phantom, tmp_path):
    raw, _ = phantom
    kept = tmp_path / "m.h5"
    kept.write_bytes(b"keep me")
    kept.chmod(0o444)
    refused(blochmap("reconstruct", raw, "-o", kept), "read-only", "not replaced")
    assert kept.read_bytes() == b"keep me"


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_an_output_where_nothing_can_be_written_fails_before_the_work(phantom, tmp_path):
    """-o /proc/… failed only after the whole reconstruction; --png there left the maps."""
    raw, _ = phantom
    refused(blochmap("reconstruct", raw, "-o", "/proc/blochmap-test.h5"), "cannot write")
    refused(blochmap("reconstruct", raw, "-o", tmp_path / "m.h5", "--png",
                     "/proc/blochmap-test.png"), "cannot write", "--png")
    assert list(tmp_path.iterdir()) == []


def test_nifti_and_the_maps_file_on_one_path_are_refused_first(phantom, tmp_path):
    raw, _ = phantom
    refused(blochmap("reconstruct", raw, "-o", tmp_path / "m.h5", "--nifti", tmp_path / "m.h5"),
            "--nifti and -o name the same path")
    assert list(tmp_path.iterdir()) == []


@needs_shared
def test_no_output_replaces_a_file_that_a_bart_description_names(tmp_path):
    """`reconstruct k.cfl -o t.cfl` (k.toml beside it naming trajectory t) replaced the
    trajectory, exit 0; so did -o k.toml."""
    from helpers.scanner_files import bart_arrays

    kspace, trajectory = bart_arrays(io.read_raw(TUBES))
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    (tmp_path / "k.toml").write_text(
        'trajectory = "t"\ntr_s = 4.5e-3\nte_s = 2.25e-3\nflip_angle_deg = 45.0\n'
        "rf_duration_s = 0.9e-3\nbwtp = 3.5\nimage_size = 24\nfov_m = 0.2\n")
    before = {path.name: digest(path) for path in tmp_path.iterdir()}
    for given, output in (("k.cfl", "t.cfl"), ("k.cfl", "t.hdr"), ("k.cfl", "k.toml"),
                          ("k.toml", "t.cfl"), ("k", "k.hdr")):
        refused(blochmap("reconstruct", tmp_path / given, "-o", tmp_path / output),
                "is the input", "replace the input")
    refused(blochmap("fit", "--model", "ir-bssfp-analytic", tmp_path / "k.cfl",
                     "-o", tmp_path / "k.toml"), "is the input")
    assert {path.name: digest(path) for path in tmp_path.iterdir()} == before


@needs_shared
def test_a_bart_description_and_a_protocol_file_are_not_mixed_up_silently(tmp_path):
    """A BART user's campaign: a --protocol file with the layout keys (image_size, fov_m), given
    without --traj to data with a description beside them, was refused as "unknown protocol
    keys"; with --traj the description was ignored without a word; a trajectory of the wrong
    length compared itself with a k-space "(3, …)" whose first dimension is 1."""
    from helpers.scanner_files import bart_arrays

    kspace, trajectory = bart_arrays(io.read_raw(TUBES))
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    io.write_cfl(tmp_path / "short", trajectory[:, :-2])
    protocol = ("tr_s = 4.5e-3\nte_s = 2.25e-3\nflip_angle_deg = 45.0\nrf_duration_s = 0.9e-3\n"
                "bwtp = 3.5\nimage_size = 24\nfov_m = 0.2\n")
    (tmp_path / "k.toml").write_text('trajectory = "t"\n' + protocol)
    (tmp_path / "p.toml").write_text(protocol)
    refused(blochmap("reconstruct", tmp_path / "k", "--protocol", tmp_path / "p.toml",
                     "-o", tmp_path / "m.h5"),
            "image_size, fov_m describe BART files' layout", "the description beside them",
            "--traj")
    refused(blochmap("reconstruct", tmp_path / "k", "--traj", tmp_path / "short",
                     "--protocol", tmp_path / "p.toml", "-o", tmp_path / "m.h5"),
            f"the k-space's (1, {kspace.shape[1]}, {kspace.shape[2]})",
            f"need a trajectory of (3, {kspace.shape[1]}, {kspace.shape[2]})")
    done = blochmap("reconstruct", tmp_path / "k", "--traj", tmp_path / "t", "--protocol",
                    tmp_path / "p.toml", "-o", tmp_path / "m.h5", "--steps", "1")
    assert done.returncode == 0, done.stderr
    assert "k.toml beside the data is not read: the trajectory and protocol given with them" \
        in done.stderr
    refused(blochmap("reconstruct", tmp_path / "k", "--traj", tmp_path / "t", "--protocol",
                     tmp_path / "k.toml", "-o", tmp_path / "m2.h5"),
            "trajectory names the files of a BART description", "leave them out")


def test_a_receiver_phase_the_data_contradict_is_warned_about():
    """receiver_phase = "fixed" forced on data whose receiver followed the RF phase gave garbage
    maps with only "not converged" at the end; the data's own correlation says so at once."""
    from blochmap.service.conditioning import ReceiverDecision

    forced = ReceiverDecision("fixed", "given", 0.91, -0.91)
    assert "look like 'rf'" in forced.contradiction() and "+0.91 as read" in forced.contradiction()
    assert ReceiverDecision("rf", "given", 0.91, -0.91).contradiction() is None
    assert ReceiverDecision("fixed", "given", 0.3, 0.1).contradiction() is None  # unclear
    assert ReceiverDecision("fixed", "given").contradiction() is None  # nothing to compare
    assert ReceiverDecision("fixed", "detected", -0.9, 0.9).contradiction() is None


def test_described_files_name_the_description_and_its_arrays(tmp_path):
    (tmp_path / "k.toml").write_text('kspace = "data"\ntrajectory = "sub/t"\n')
    names = {str(path.relative_to(tmp_path)) for path in io.described_files(tmp_path / "k.cfl")}
    assert names == {"k.toml", "data.cfl", "data.hdr", "sub/t.cfl", "sub/t.hdr"}
    assert io.described_files(tmp_path / "k.toml") == io.described_files(tmp_path / "k.hdr")
    assert io.described_files(tmp_path / "other.cfl") == []
    (tmp_path / "bad.toml").write_text("not = [toml")
    assert io.described_files(tmp_path / "bad") == [tmp_path / "bad.toml"]


# --- data and sizes ---------------------------------------------------------------------------


def test_a_sample_beyond_single_precision_sums_is_refused_naming_it(phantom, tmp_path):
    """One sample of 3e38 (finite in float32) was a ValueError at step 2, and all-NaN maps
    marked converged with --steps 1."""
    raw, _ = phantom
    path = tmp_path / "big.h5"
    path.write_bytes(Path(raw).read_bytes())
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        table["data"][3][5] = 3e38
        file["dataset/data"][...] = table
    refused(blochmap("reconstruct", path, "--steps", 1, "-o", tmp_path / "m.h5"),
            "magnitude 3e+38", "overflow")
    assert not (tmp_path / "m.h5").exists()


def test_a_sequence_of_a_million_times_too_many_repetitions_is_refused():
    from blochmap.solver.protocols import MAX_COUNT, ir_bssfp
    from blochmap.solver.sequence import SequenceError

    with pytest.raises(SequenceError, match=f"at most {MAX_COUNT}"):
        ir_bssfp(4.5e-3, 2.25e-3, np.radians(45), 10 ** 12)


@pytest.mark.parametrize("error, words", [
    (MemoryError("Unable to allocate 7.28 TiB for an array"), ["not enough memory", "7.28 TiB",
                                                               "sizes"]),
    ("integration", ["the Bloch simulation failed", "max_num_steps"]),
])
def test_running_out_of_memory_or_a_failed_integration_is_one_line(monkeypatch, capsys, error,
                                                                   words):
    from blochmap.service import cli, phantom_command
    from blochmap.solver.cvode import IntegrationError

    if error == "integration":
        error = IntegrationError("CVODE failed in a block of 0.0009 s: max_num_steps")

    def fail(args):
        raise error

    monkeypatch.setattr(phantom_command, "run", fail)
    assert cli.main(["phantom", "-o", "unused"]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error: "), lines
    for word in words:
        assert word in lines[0]


def test_other_errors_still_show_their_traceback(monkeypatch):
    """Only the two resource failures become one line: a bug keeps its traceback."""
    from blochmap.service import cli, phantom_command

    def fail(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(phantom_command, "run", fail)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["phantom", "-o", "unused"])


def test_empty_and_pickled_numpy_files_are_one_line(tmp_path):
    empty = tmp_path / "e.npz"
    empty.write_bytes(b"")
    with pytest.raises(InputError) as error:
        io.read_numpy(empty)
    assert_readable(error, "is empty")
    pickled = tmp_path / "p.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError) as error:
        io.read_numpy(pickled)
    assert_readable(error, "pickled Python objects")
    assert "allow_pickle" not in str(error.value)
    other = tmp_path / "raw.h5"  # an HDF5 file, e.g. raw data given to fit --model ir-se
    with h5py.File(other, "w") as file:
        file["x"] = 1
    with pytest.raises(InputError) as error:
        io.read_numpy(other)
    assert_readable(error, "raw.h5: is not a .npy or .npz numpy file (it is an HDF5 file)")
    (tmp_path / "text.npy").write_text("1, 2, 3")
    with pytest.raises(InputError) as error:
        io.read_numpy(tmp_path / "text.npy")
    assert_readable(error, "its first bytes are neither .npy's nor .npz's")


def test_the_demo_refuses_sizes_without_interior_pixels_and_bad_configs_leave_no_folder(tmp_path):
    """`blochmap demo --size 16` wrote its maps, then an IndexError, later an empty table; a
    config with a typo left an empty output folder."""
    refused(blochmap("demo", "--size", 16, "--out", tmp_path / "d"), "--size",
            "22 to 512 pixels", "no interior pixels")
    (tmp_path / "c.toml").write_text("stpes = 3\n")
    refused(blochmap("demo", "--config", tmp_path / "c.toml", "--out", tmp_path / "d"),
            "unknown option(s) stpes")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]


def test_phantom_refuses_a_directory_as_its_base_name(tmp_path):
    """`phantom -o sub/` wrote the hidden files sub/.ismrmrd.h5 and sub/.truth.h5."""
    for given in (f"{tmp_path}/", str(tmp_path)):
        refused(blochmap("phantom", "-o", given, "--size", 16), "is a base name",
                "not a directory")
    refused(blochmap("phantom", "-o", tmp_path / "missing" / "p", "--size", 16),
            "does not exist")
    assert list(tmp_path.iterdir()) == []


def _reconstruction(*residuals, reduction=3.0, alpha_min=1e-7):
    """A Reconstruction whose steps had these residuals, α = α0·reduction⁻ᵏ (at least
    alpha_min), α0 = 1."""
    from blochmap.service.reconstruct import Reconstruction
    from blochmap.solver.optimize import StepReport

    reports = [StepReport(k, max(reduction ** -k, alpha_min), r, 10, 0.1, {})
               for k, r in enumerate(residuals)]
    return Reconstruction({}, reports, np.ones((2, 2), bool), 1.0, "rf", False)


TUBES24_RESIDUALS = (18.13, 7.076, 6.738, 6.476, 5.945, 4.926, 3.754, 2.602, 1.754, 1.634,
                     1.407, 1.398, 1.398, 1.397)  # the shared file, defaults, per step


def test_a_non_finite_residual_is_never_converged():
    """With --steps 1 all-NaN maps had been stored as converged = true."""
    assert _reconstruction(*TUBES24_RESIDUALS).converged
    assert not _reconstruction(float("nan")).converged
    assert not _reconstruction(*TUBES24_RESIDUALS[:-1], float("inf")).converged
    assert not _reconstruction(*TUBES24_RESIDUALS[:-1], 10.0).converged  # not half the first


def test_a_run_stopped_while_the_regularization_holds_its_maps_back_is_not_converged():
    """`--steps 2` (and 3, 6, 11: the residual plateaus while α is large) had been marked
    converged, their maps near the initial guess (at 3 steps the worst tube T1 −28.7 %, T2
    +85.8 %): a run that ends at α above 1e-5·α0 with its residual still moving by more than
    1 % is not."""
    for steps in (1, 2, 3, 6, 11):
        early = _reconstruction(*TUBES24_RESIDUALS[:steps])
        assert early.stopped_early() and not early.converged, steps
    for steps in (12, 13, 14):  # α0·3⁻¹¹ and below
        assert not _reconstruction(*TUBES24_RESIDUALS[:steps]).stopped_early(), steps
    # a faster schedule that ends at a larger α, its residual settled: not flagged
    settled = _reconstruction(10.0, 2.0, 1.02, 1.015, reduction=2.0)
    assert not settled.stopped_early() and settled.converged
    assert _reconstruction(10.0, 2.0, 1.2, 1.1, reduction=2.0).stopped_early()
    # α at its floor (a larger alpha_min, chosen): settled whatever the residual does
    assert not _reconstruction(10.0, 2.0, 1.5, 1.2, 1.1, alpha_min=0.1).stopped_early()


def test_the_log_says_why_a_run_is_not_converged(tmp_path):
    """--steps 2 on the shared file: the warning asks for more steps, not for a protocol check."""
    if not TUBES.exists():
        pytest.skip(f"shared data not found in {TUBES.parent}")
    done = blochmap("reconstruct", TUBES, "-o", tmp_path / "m.h5", "--steps", "2")
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stderr.splitlines() if "warning:" in line]
    assert len(warnings) == 2 and "stored as converged = false" in warnings[1]  # the summary
    assert "not converged: stopped after 2 Gauss-Newton steps at α 0.333" in warnings[0]
    assert "more --steps" in warnings[0]
    assert "receiver phase" not in warnings[0]
    assert not io.read_maps_attributes(tmp_path / "m.h5")["converged"]


def header_xml(path) -> str:
    """The ISMRMRD XML header of ``path`` as text."""
    with h5py.File(path, "r") as file:
        xml = file["dataset/xml"][()]
    xml = xml[0] if isinstance(xml, np.ndarray) else xml
    return xml.decode() if isinstance(xml, bytes) else xml


def edit_xml(path, edit) -> None:
    """Replace the ISMRMRD XML header of ``path`` by ``edit(header)``."""
    xml = edit(header_xml(path))
    with h5py.File(path, "a") as file:
        del file["dataset/xml"]
        file["dataset/xml"] = xml


def test_radial_data_under_a_cartesian_header_are_refused(phantom, tmp_path):
    """Header trajectory 'cartesian' (ISMRMRD) or trajectory_kind 'cartesian' (native) on radial
    readouts with their trajectory: every readout had gone onto line 0, exit 0."""
    raw, _ = phantom
    path = tmp_path / "cartesian.h5"
    path.write_bytes(Path(raw).read_bytes())
    assert "<trajectory>radial</trajectory>" in header_xml(path)
    edit_xml(path, lambda xml: xml.replace("<trajectory>radial</trajectory>",
                                           "<trajectory>cartesian</trajectory>"))
    refused(blochmap("reconstruct", path, "--steps", 1, "-o", tmp_path / "m.h5"),
            "'cartesian'", "no line along k_x", "radial")
    done = blochmap("phantom", "-o", tmp_path / "n", "--size", 16, "--coils", 1,
                    "--repetitions", 200, "--format", "native")
    assert done.returncode == 0, done.stderr
    with h5py.File(tmp_path / "n.raw.h5", "a") as file:
        file.attrs["trajectory_kind"] = "cartesian"
    refused(blochmap("reconstruct", tmp_path / "n.raw.h5", "--steps", 1, "-o", tmp_path / "m.h5"),
            "Cartesian data must not carry a trajectory")
    assert not (tmp_path / "m.h5").exists()


# --- messages that said too little or too much (the campaign's smaller items) ------------------


def test_a_non_finite_direction_names_the_file_and_the_readout(phantom, tmp_path):
    raw, _ = phantom
    path = tmp_path / "nan-dir.h5"
    path.write_bytes(Path(raw).read_bytes())
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        table["head"]["read_dir"][:] = np.nan
        file["dataset/data"][...] = table
    refused(blochmap("reconstruct", path, "--steps", 1, "-o", tmp_path / "m.h5"),
            f"{path}: acquisition 0 (slice 0): read_dir must be finite")


def test_an_ismrmrd_field_of_view_above_2_m_is_named_in_its_millimetres(phantom, tmp_path):
    """ISMRMRD's fieldOfView_mm is in mm already: 2500 mm is not refused with the generic
    'is it in millimetres (0.0025 m)?' of a length in metres."""
    raw, _ = phantom
    path = tmp_path / "wide.h5"
    path.write_bytes(Path(raw).read_bytes())

    def wider(xml: str) -> str:  # reconSpace's fieldOfView_mm x → 2500
        start = xml.index("<fieldOfView_mm>", xml.index("<reconSpace>"))
        return xml[:start] + re.sub(r"<x>[^<]*</x>", "<x>2500</x>", xml[start:], count=1)

    edit_xml(path, wider)
    done = blochmap("reconstruct", path, "--steps", 1, "-o", tmp_path / "m.h5")
    refused(done, "encoding/reconSpace/fieldOfView_mm is (2500, ", "more than 2 m across",
            "in millimetres")
    assert "is it in millimetres" not in done.stderr


def test_a_cfl_longer_than_its_header_is_not_called_truncated(tmp_path):
    io.write_cfl(tmp_path / "k", np.ones((4, 3), np.complex64))
    with open(tmp_path / "k.cfl", "ab") as file:
        file.write(bytes(8))
    with pytest.raises(InputError) as error:
        io.read_cfl(tmp_path / "k")
    assert_readable(error, "k.cfl: holds 104 bytes", "= 96 bytes", "does k.hdr belong to it?")
    assert "truncated" not in str(error.value)


def test_a_field_of_view_in_millimetres_is_refused_with_the_metres_it_meant(tmp_path):
    from blochmap.service.io.raw import checked_fov

    assert checked_fov((0.2, 0.25)) == (0.2, 0.25)
    with pytest.raises(InputError) as error:
        checked_fov((200, 200))
    assert_readable(error, "(200, 200) m exceeds 2 m", "millimetres (0.2, 0.2 m)")
    with pytest.raises(InputError) as error:  # metres in ISMRMRD's fieldOfView_mm
        checked_fov((0.0002, 0.0002))
    assert_readable(error, "(0.0002, 0.0002) m is below 1 mm", "(0.2, 0.2 m;",
                    "fieldOfView_mm is in mm")
    refused(blochmap("phantom", "-o", tmp_path / "p", "--fov", 220),
            "220 m exceeds 2 m", "(0.22 m)")
    assert not list(tmp_path.iterdir())


def test_a_long_flip_angle_list_is_named_by_its_wrong_entry_not_printed_whole():
    angles = [45.0] * 300
    angles[57] = 190.0
    with pytest.raises(InputError) as error:
        io.ProtocolTable({"flip_angles_deg": angles}, where="p.toml")
    assert_readable(error, "p.toml: protocol flip_angles_deg", "300 values, 1 of them wrong",
                    "190.0 at index 57")
    assert len(str(error.value)) < 200
    with pytest.raises(InputError) as error:
        io.ProtocolTable({"flip_angles_deg": [45.0, 200.0]}, where="p.toml")
    assert "got [45.0, 200.0]" in str(error.value)
    with pytest.raises(InputError) as error:
        io.ProtocolTable({"tr_s": [0.005] * 20}, where="p.toml")
    assert_readable(error, "protocol tr_s must be a number", "[0.005, 0.005, 0.005, …] (20 values)")


# --- the command line (a new user's walkthrough, December 24) ----------------------------------


def test_an_option_given_twice_is_refused_not_the_last_one_taken(capsys):
    from blochmap.service.cli import main

    for arguments, words in ((["--steps", "2", "--steps", "3"], "--steps is given twice"),
                             (["--steps=2", "--steps", "3"], "--steps is given twice"),
                             (["-o", "b.h5"], "--output and -o are one option, given twice")):
        with pytest.raises(SystemExit) as stop:
            main(["reconstruct", "raw.h5", "--output", "a.h5", *arguments]
                 if arguments[0] == "-o" else ["reconstruct", "raw.h5", "-o", "a.h5", *arguments])
        assert stop.value.code == 2
        line = capsys.readouterr().err.strip()
        assert line.startswith("blochmap: error: reconstruct: ") and words in line, line


def test_an_abbreviated_option_is_refused_with_the_option_it_abbreviates(capsys):
    """argparse took --step for --steps and --spokes for --spokes-per-frame (in phantom
    --spokes means spokes per TR) without a word."""
    from blochmap.service.cli import main

    for option, meant in (("--step", "--steps"), ("--spokes", "--spokes-per-frame")):
        with pytest.raises(SystemExit) as stop:
            main(["reconstruct", "raw.h5", "-o", "a.h5", option, "10"])
        assert stop.value.code == 2
        line = capsys.readouterr().err.strip()
        assert f"unrecognized arguments: {option} 10 ({option}: did you mean {meant}?)" in line
        assert "see 'blochmap reconstruct --help'" in line


def test_a_usage_error_under_mpiexec_is_one_line_not_one_per_rank(tmp_path):
    done = blochmap("simulate", "--t1", "abc", "-o", tmp_path / "s.h5", ranks=2)
    refused(done, "--t1", "'abc' is neither a number nor min:max:N")


def test_an_output_given_as_raw_data_is_named_for_what_it_is(phantom, tmp_path):
    """A maps file, a phantom truth or a simulation given to reconstruct: the message said
    'neither ISMRMRD nor blochmap-raw (format attribute 'blochmap-maps')'."""
    raw, _ = phantom
    truth = Path(str(raw).replace(".ismrmrd.h5", ".truth.h5"))
    refused(blochmap("reconstruct", truth, "-o", tmp_path / "m.h5"),
            "is a phantom's truth", "not raw k-space")
    maps = tmp_path / "maps.h5"
    assert blochmap("reconstruct", raw, "--steps", 1, "-o", maps).returncode == 0
    refused(blochmap("reconstruct", maps, "-o", tmp_path / "m2.h5"),
            "is a blochmap maps file (the output of reconstruct or fit), not raw k-space")


def test_estimating_b1_with_a_constant_flip_angle_warns():
    from blochmap.service.config import ReconConfig
    from blochmap.service.reconstruct import b1_warnings

    constant = io.Protocol(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45, rf_duration=1e-3, bwtp=4,
                           rf_window=0.46, n_repetitions=4, trajectory_kind="radial")
    varying = io.Protocol(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45, rf_duration=1e-3, bwtp=4,
                          rf_window=0.46, n_repetitions=4, trajectory_kind="radial",
                          flip_angles_deg=(45, 30, 20, 60))
    warning, = b1_warnings(constant, ReconConfig(estimate_b1=True))
    assert "constant flip angle (45°)" in warning and "not measurements" in warning
    assert b1_warnings(varying, ReconConfig(estimate_b1=True)) == []
    assert b1_warnings(constant, ReconConfig(), has_b1_map=True) == []
    note, = b1_warnings(constant, ReconConfig())  # B1 = 1 assumed: bSSFP's T2 depends on it
    assert note.startswith("note: B1 taken as 1") and "--b1-map" in note
    flash = dataclasses.replace(constant, sequence_type="FLASH")
    assert b1_warnings(flash, ReconConfig()) == []  # T2 is not estimated there


def test_phantom_refuses_a_base_name_that_carries_the_suffix(tmp_path):
    """-o p.ismrmrd.h5 wrote p.ismrmrd.h5.ismrmrd.h5 and p.ismrmrd.h5.truth.h5 without a word."""
    refused(blochmap("phantom", "-o", tmp_path / "p.ismrmrd.h5"),
            "-o is a base name, the suffixes are added", f"e.g. -o {tmp_path / 'p'}")
    assert not list(tmp_path.iterdir())


def test_usage_hints_point_where_the_setting_lives(capsys):
    """A review of the hints: --tr suggested --traj, an option after '--' 'did you mean' itself,
    and -oa.h5 -o b.h5 (value attached) escaped the given-once check."""
    from blochmap.service.cli import main

    for arguments, words in ((["raw.h5", "-o", "a.h5", "--tr", "0.004"], "--tr: protocol values go in a --protocol FILE.toml"),
                             (["raw.h5", "-o", "a.h5", "--ranks", "2"], "--ranks: several ranks: mpiexec -n N"),
                             (["-o", "a.h5", "--", "raw.h5", "--steps", "1"], "--steps comes after '--', which ends the options"),
                             (["raw.h5", "-oa.h5", "-o", "b.h5"], "-o is given twice")):
        with pytest.raises(SystemExit):
            main(["reconstruct", *arguments])
        line = capsys.readouterr().err.strip()
        assert words in line, line
    for command in ("simulate", "crb"):  # no --protocol there: a TI goes in a sequence file
        with pytest.raises(SystemExit):
            main([command, "--t1", "1", "--t2", "0.1", "--ti", "0.1", "-o", "x.h5"])
        line = capsys.readouterr().err.strip()
        assert "--ti: a TI before the train goes in a --seq-file" in line, line


def test_an_option_before_the_command_is_named_as_such(capsys):
    """``blochmap --steps 3 reconstruct …`` was reported as reconstruct's unknown option and
    ``blochmap --foo`` as a missing COMMAND."""
    from blochmap.service.cli import main

    for arguments, words in ((["--foo", "reconstruct", "raw.h5", "-o", "a.h5"],
                              "unrecognized arguments: --foo (a command's options come after "
                              "the command: blochmap reconstruct --foo …)"),
                             (["--steps", "3", "reconstruct", "raw.h5"],
                              "unrecognized arguments: --steps (a command's options come after "
                              "the command: blochmap reconstruct --steps …)"),
                             (["--foo"], "unrecognized arguments: --foo"),
                             (["fit-maps", "--x"], "invalid choice: 'fit-maps'")):
        with pytest.raises(SystemExit) as stop:
            main(arguments)
        assert stop.value.code == 2
        line = capsys.readouterr().err.strip()
        assert line.startswith("blochmap: error: ") and words in line, line
        assert "\n" not in line and "see 'blochmap --help'" in line


@pytest.mark.parametrize("element, edit, words", [
    ("TE", lambda xml: re.sub(r"<TE>[^<]*</TE>", "<TE></TE>", xml), ["<sequenceParameters><TE>"]),
    ("TR", lambda xml: re.sub(r"<TR>[^<]*</TR>", "<TR/>", xml), ["<sequenceParameters><TR>"]),
    ("flipAngle_deg", lambda xml: re.sub(r"<flipAngle_deg>[^<]*</flipAngle_deg>",
                                         "<flipAngle_deg></flipAngle_deg>", xml),
     ["<sequenceParameters><flipAngle_deg>"]),
    ("value", lambda xml: re.sub(r"(<name>bwtp</name>\s*<value>)[^<]*", r"\1", xml),
     ["<userParameters><userParameterDouble><value>"]),
    ("fieldOfView_mm", lambda xml: xml[:xml.index("<reconSpace>")] + re.sub(
        r"(<fieldOfView_mm>\s*<x>)[^<]*", r"\1", xml[xml.index("<reconSpace>"):], count=1),
     ["<encoding><reconSpace><fieldOfView_mm><x>"]),
])
def test_an_empty_number_in_the_ismrmrd_header_is_named_not_a_traceback(phantom, tmp_path,
                                                                        element, edit, words):
    """The schema parser keeps an empty numeric element as '' (ValueError: could not convert
    string to float, or a TypeError in the FOV arithmetic, exit 1)."""
    raw, _ = phantom
    path = tmp_path / f"{element}.h5"
    path.write_bytes(Path(raw).read_bytes())
    edit_xml(path, edit)
    assert edit(header_xml(raw)) == header_xml(path) != header_xml(raw)
    with pytest.raises(InputError) as error:
        io.read_raw(path)
    assert_readable(error, str(path), *words, "is empty", "needs a number")


def test_a_number_with_an_underscore_in_the_ismrmrd_header_is_not_read_as_digits(phantom,
                                                                                 tmp_path):
    """Python's float() reads '4_5' as 45: a TR of 45 ms, silently."""
    raw, _ = phantom
    path = tmp_path / "tr.h5"
    path.write_bytes(Path(raw).read_bytes())
    edit_xml(path, lambda xml: re.sub(r"<TR>[^<]*</TR>", "<TR>4_5</TR>", xml))
    with pytest.raises(InputError) as error:
        io.read_raw(path)
    assert_readable(error, str(path), "<TR>", "'4_5'", "not a number")


def test_a_loop_of_symbolic_links_is_one_line_as_input_output_or_option(phantom, tmp_path):
    """pathlib's resolve() raised RuntimeError('Symlink loop …'): a traceback, exit 1."""
    raw, _ = phantom
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    loop = tmp_path / "loop1"
    for arguments in (("reconstruct", loop, "-o", tmp_path / "m.h5"),
                      ("reconstruct", raw, "-o", loop, "--steps", 1),
                      ("reconstruct", raw, "-o", tmp_path / "m.h5", "--nifti", loop),
                      ("simulate", "-o", loop)):
        refused(blochmap(*arguments), str(loop), "loop of symbolic links")
    assert not (tmp_path / "m.h5").exists()


def test_a_toml_or_json_file_nested_thousands_deep_is_one_line(phantom, tmp_path):
    """tomllib and json recurse: a 10 kB file of nested arrays was a RecursionError traceback
    (--protocol, --config, --seq-file)."""
    raw, _ = phantom
    nested = "[" * 5000 + "]" * 5000
    (tmp_path / "deep.toml").write_text(f"tr_s = {nested}\n")
    (tmp_path / "deep.json").write_text(f'{{"sequence": {nested}}}\n')
    for option, path in (("--protocol", "deep.toml"), ("--config", "deep.toml"),
                         ("--seq-file", "deep.json"), ("--seq-file", "deep.toml")):
        done = blochmap("reconstruct", raw, option, tmp_path / path, "-o", tmp_path / "m.h5")
        refused(done, str(tmp_path / path), "nests arrays or tables too deeply")


def test_a_native_file_with_an_array_format_or_uint64_indices_is_one_line(tmp_path):
    """A 1-element array as the format attribute was 'TypeError: unhashable type'; uint64
    repetition numbers above 2**63 wrapped to a negative 'largest repetition index'."""
    done = blochmap("phantom", "-o", tmp_path / "p", "--format", "native", "--size", 8,
                    "--coils", 1, "--repetitions", 20)
    assert done.returncode == 0, done.stderr
    path = tmp_path / "p.raw.h5"
    for name, edit, words in (
            ("format", lambda file: file.attrs.__setitem__("format", np.array([b"blochmap-raw"])),
             ["neither ISMRMRD", "format attribute"]),
            ("repetition", lambda file: file.__setitem__("repetition", np.full(
                file.pop("repetition").shape, 2 ** 63 + 5, np.uint64)),
             ["/repetition", "beyond any index"]),
            ("version", lambda file: file.attrs.__setitem__("version", 1.0),
             ["version attribute must be a whole number, got 1.0"])):
        broken = tmp_path / f"{name}.h5"
        broken.write_bytes(path.read_bytes())
        with h5py.File(broken, "a") as file:
            edit(file)
        refused(blochmap("reconstruct", broken, "-o", tmp_path / "m.h5"), str(broken), *words)


def test_fit_inputs_that_numpy_or_the_fit_cannot_take_are_one_line(tmp_path):
    """A damaged .npz was BadZipFile, an object array numpy's allow_pickle ValueError, TI as
    strings a ValueError and images of 1e300 'LinAlgError: SVD did not converge' (tracebacks)."""
    ti = np.array([0.1, 0.5, 1.0, 2.0, 4.0])
    images = 1 - 2 * np.exp(-ti[:, None, None] / np.full((6, 6), 1.0))
    cases = {"damaged": (None, "is not a .npy or .npz numpy file"),
             "objects": ({"images": np.array([None] * 5, dtype=object), "ti": ti},
                         "pickled Python objects"),
             "strings": ({"images": images, "ti": np.array(["a"] * 5)}, "must be numbers"),
             "huge": ({"images": images * 1e300, "ti": ti}, "overflow")}
    for name, (arrays, words) in cases.items():
        path = tmp_path / f"{name}.npz"
        if arrays is None:
            path.write_bytes(b"PK\x03\x04garbage")
        else:
            np.savez(path, **arrays)
        refused(blochmap("fit", "--model", "ir-se", path, "-o", tmp_path / "f.h5"), str(path),
                words)
    assert not (tmp_path / "f.h5").exists()


def test_empty_or_odd_fields_that_blochmap_does_not_read_are_left_alone(phantom, tmp_path):
    """A converter's empty vendor field (an unknown user parameter, echo_spacing, a slice limit)
    is no reason to refuse the file: only the elements blochmap reads are checked."""
    raw, _ = phantom
    path = tmp_path / "vendor.h5"
    path.write_bytes(Path(raw).read_bytes())
    extra = ("<userParameterDouble><name>vendor_gain</name><value></value></userParameterDouble>"
             "<userParameterDouble><name>vendor_delay</name><value>1_5</value>"
             "</userParameterDouble>")

    def vendor(xml: str) -> str:
        xml = xml.replace("</userParameters>", extra + "</userParameters>")
        return re.sub(r"(<TI>[^<]*</TI>)", r"\1<echo_spacing></echo_spacing>", xml, count=1)

    edit_xml(path, vendor)
    assert "<echo_spacing></echo_spacing>" in header_xml(path)
    assert io.read_raw(path).protocol == io.read_raw(raw).protocol


def test_an_empty_path_is_refused_before_anything_moves(tmp_path):
    """``watch ''`` served the current folder as INBOX and moved every file in it into failed/;
    ``--nifti ''``, ``--b1-map ''`` and ``--config ''`` were taken as not given."""
    (tmp_path / "keep.txt").write_text("mine")
    for arguments in (("watch", "", "--out", "o", "--once"),
                      ("reconstruct", "raw.h5", "-o", "m.h5", "--nifti", ""),
                      ("reconstruct", "raw.h5", "-o", "m.h5", "--b1-map", " "),
                      ("analyze", "m.h5", "-o", "")):
        done = subprocess.run([sys.executable, "-m", "blochmap.service.cli", *arguments],
                              capture_output=True, text=True, cwd=tmp_path)
        refused(done, "is empty; give a path")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["keep.txt"]
