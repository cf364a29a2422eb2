"""Tube analysis: segmentation of synthetic maps with noise and ringing, exact means on the
shared truth, reference matching, the tubes.csv contract and one-line errors."""
import csv
import os
from pathlib import Path

import numpy as np
import pytest

from blochmap.service import analysis, io
from blochmap.service.analyze_command import read_reference
from blochmap.service.cli import main
from blochmap.service.errors import InputError
from blochmap.service.io.foreign_maps import read_any_maps
from blochmap.service.phantom import THESIS_T1, THESIS_T2

from helpers.scanner_files import SHARED, needs_shared

TRUTH = SHARED / "tubes24-singleshot.truth.h5"
CONTRACT = ["label", "pixels", "T1_mean", "T1_std", "T2_mean", "T2_std"]
WITH_REFERENCE = CONTRACT + ["T1_ref", "T2_ref", "T1_rel_error", "T2_rel_error"]


def _ringing(image: np.ndarray, keep: float) -> np.ndarray:
    """Gibbs ringing: keep the central `keep` fraction of k-space (sharp cut-off)."""
    spectrum = np.fft.fftshift(np.fft.fft2(image))
    n = image.shape[0]
    k = np.abs(np.arange(n) - n // 2)
    spectrum[(k[:, None] > keep * n / 2) | (k[None, :] > keep * n / 2)] = 0
    return np.real(np.fft.ifft2(np.fft.ifftshift(spectrum)))


def synthetic_maps(size=64, radius=6.5, noise=0.02, seed=0):
    """Nine discs (row by row: the thesis's values) with ringing and noise; truth labels."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:size, :size] + 0.5
    centres = [(size * (0.25 + 0.25 * row) + 0.3 * column, size * (0.25 + 0.25 * column))
               for row in range(3) for column in range(3)]  # rows slightly tilted
    label = np.zeros((size, size), int)
    for number, (cy, cx) in enumerate(centres, start=1):
        label[np.hypot(y - cy, x - cx) < radius] = number
    values = {"T1": np.r_[0.0, THESIS_T1], "T2": np.r_[0.0, THESIS_T2], "M0": np.r_[0.0, np.ones(9)]}
    maps = {}
    for name, table in values.items():
        clean = _ringing(table[label], keep=0.6)
        maps[name] = clean * (1 + noise * rng.standard_normal(clean.shape))
    return maps, label


def test_synthetic_maps_give_nine_tubes_with_correct_means():
    maps, truth_label = synthetic_maps()
    labels = analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"])
    tubes = analysis.measure_tubes(labels, maps["T1"], maps["T2"])
    assert [tube.label for tube in tubes] == list(range(1, 10))
    for tube in tubes:  # reading order = the truth's numbering; ROIs inside their tube
        assert np.all(truth_label[labels == tube.label] == tube.label)
        assert tube.pixels > 50
    means = np.array([[tube.t1_mean, tube.t2_mean] for tube in tubes])
    # The Gibbs overshoot reaches ~2 px into the discs; the default 3×3 erosion removes one.
    assert np.allclose(means, np.column_stack([THESIS_T1, THESIS_T2]), rtol=0.035)
    assert all(0.02 < tube.t1_std / tube.t1_mean < 0.1 for tube in tubes)  # noise 2 % + ringing
    deeper = analysis.SegmentationSettings(erosion=5)
    tubes = analysis.measure_tubes(analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"], deeper),
                                   maps["T1"], maps["T2"])
    means = np.array([[tube.t1_mean, tube.t2_mean] for tube in tubes])
    assert np.allclose(means, np.column_stack([THESIS_T1, THESIS_T2]), rtol=0.012)


def test_erosion_removes_the_ringing_edge():
    maps, _ = synthetic_maps(noise=0.0)
    eroded = analysis.measure_tubes(analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"]),
                                    maps["T1"], maps["T2"])
    plain_settings = analysis.SegmentationSettings(erosion=1, closing=1)
    plain = analysis.measure_tubes(analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"],
                                                          plain_settings), maps["T1"], maps["T2"])
    error = lambda tubes: np.abs([tube.t2_mean / t2 - 1 for tube, t2 in zip(tubes, THESIS_T2)]).max()  # noqa: E731
    assert error(eroded) < error(plain)


def test_size_range_scales_with_the_image():
    settings = analysis.SegmentationSettings()
    assert analysis.size_range((256, 256), settings) == pytest.approx((98.304, 3276.8))
    assert analysis.size_range((24, 24), settings)[0] == analysis.MIN_PARTICLE_PIXELS
    maps, _ = synthetic_maps()
    tiny = analysis.SegmentationSettings(size_fractions=(0.0015, 0.01))  # discs fill 3.2 %
    assert not analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"], tiny).any()


def test_missing_t2_map_is_skipped():
    maps, _ = synthetic_maps()
    t2 = np.full_like(maps["T2"], np.nan)
    labels = analysis.segment_tubes(maps["T1"], t2, maps["M0"])
    tubes = analysis.measure_tubes(labels, maps["T1"], t2)
    assert len(tubes) == 9 and all(np.isnan(tube.t2_mean) for tube in tubes)


@pytest.mark.parametrize("options", [{"t1_limits": (1.0, 0.5)}, {"t2_limits": (-0.1, 0.5)},
                                     {"closing": 0}, {"erosion_shape": "disc"}, {"m0_fraction": 1.5},
                                     {"erosion": 300}, {"closing": 65}])
def test_settings_are_validated(options):
    with pytest.raises(InputError):
        analysis.SegmentationSettings(**options)


def _references(order=range(9)):
    return [analysis.Reference(i + 1, THESIS_T1[i], THESIS_T2[i]) for i in order]


def test_matching_by_position_and_by_value():
    maps, _ = synthetic_maps()
    tubes = analysis.measure_tubes(analysis.segment_tubes(maps["T1"], maps["T2"], maps["M0"]),
                                   maps["T1"], maps["T2"])
    shuffled = _references([4, 0, 8, 2, 6, 1, 3, 7, 5])
    by_value = analysis.match_references(tubes, shuffled, "value")
    assert all(by_value[tube.label].label == tube.label for tube in tubes)
    by_position = analysis.match_references(tubes, shuffled, "position")
    assert [by_position[tube.label].label for tube in tubes] == [5, 1, 9, 3, 7, 2, 4, 8, 6]
    partial = analysis.match_references(tubes[2:], _references(), "auto")  # counts differ → value
    assert all(partial[tube.label].label == tube.label for tube in tubes[2:])
    rows = analysis.tube_table(tubes, by_value)
    assert list(rows[0]) == WITH_REFERENCE
    assert all(abs(row["T1_rel_error"]) < 0.035 and abs(row["T2_rel_error"]) < 0.035 for row in rows)


def _write_maps(path, t1, t2, m0, **extra):
    io.write_maps(path, {"T1": t1, "T2": t2, "M0": m0, "coils": np.ones((1, *t1.shape)), **extra},
                  {"config": {}, "residual": [], "time_per_step": [],
                   "units": {name: "1" for name in extra}})


def _read_csv(path):
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        return reader.fieldnames, list(reader)


def _write_reference(path, order=range(9)):
    lines = ["label,T1,T2"] + [f"{i + 1},{THESIS_T1[i]},{THESIS_T2[i]}" for i in order]
    path.write_text("\n".join(lines) + "\n")


def test_analyze_command_contract(tmp_path):
    maps, truth_label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(tmp_path / "plain")]) == 0
    columns, rows = _read_csv(tmp_path / "plain" / "tubes.csv")
    assert columns == CONTRACT and len(rows) == 9
    assert (tmp_path / "plain" / "tubes.png").stat().st_size > 1000
    _write_reference(tmp_path / "ref.csv", order=[8, 7, 6, 5, 4, 3, 2, 1, 0])
    assert main(["analyze", str(tmp_path / "maps.h5"), "--reference", str(tmp_path / "ref.csv"),
                 "--match", "value", "-o", str(tmp_path / "report")]) == 0
    columns, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert columns == WITH_REFERENCE
    for row in rows:
        label = int(row["label"])
        assert float(row["T1_ref"]) == THESIS_T1[label - 1]
        assert abs(float(row["T1_rel_error"])) < 0.035 and abs(float(row["T2_rel_error"])) < 0.035
    assert (tmp_path / "report" / "comparison.png").stat().st_size > 1000
    assert not [name for name in os.listdir(tmp_path / "report") if name.startswith(".")]


def test_manual_roi(tmp_path):
    maps, truth_label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    roi = np.where(truth_label == 5, 2, 0) + np.where(truth_label == 1, 7, 0)
    np.save(tmp_path / "roi.npy", roi)
    assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "roi.npy"),
                 "-o", str(tmp_path / "report")]) == 0
    _, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert [(row["label"], int(row["pixels"])) for row in rows] == \
        [("2", int((truth_label == 5).sum())), ("7", int((truth_label == 1).sum()))]
    assert float(rows[0]["T2_mean"]) == pytest.approx(np.mean(maps["T2"][truth_label == 5]))


@pytest.mark.skipif(not TRUTH.exists(), reason="shared example data not available")
def test_shared_truth_maps_give_the_truth_values(tmp_path):
    truth = io.read_truth(TRUTH)
    _write_maps(tmp_path / "truth-maps.h5", truth.t1, truth.t2, truth.m0)
    _write_reference(tmp_path / "ref.csv")
    for source in (tmp_path / "truth-maps.h5", TRUTH):  # maps file, and the truth file directly
        report = tmp_path / f"report-{source.stem}"
        assert main(["analyze", str(source), "--reference", str(tmp_path / "ref.csv"),
                     "-o", str(report)]) == 0
        _, rows = _read_csv(report / "tubes.csv")
        assert [int(row["label"]) for row in rows] == list(range(1, 10))
        for row in rows:
            inside = truth.label == int(row["label"])
            assert float(row["T1_mean"]) == pytest.approx(truth.t1[inside][0], rel=1e-6)
            assert float(row["T2_mean"]) == pytest.approx(truth.t2[inside][0], rel=1e-6)
            assert abs(float(row["T1_rel_error"])) < 1e-6 and abs(float(row["T2_rel_error"])) < 1e-6


def test_reference_parsing(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("# gold standard\nLabel, T2 ,T1\n3,0.069,1.428\n")
    assert read_reference(str(path)) == [analysis.Reference(3, 1.428, 0.069)]
    for text in ("label,T1\n1,0.8\n", "label,T1,T2\n1,abc,0.05\n", "label,T1,T2\n",
                 "label,T1,T2\n1,819,54\n", "label,T1,T2\n1,0.8\n"):
        path.write_text(text)
        with pytest.raises(InputError):
            read_reference(str(path))


def test_bad_input_is_one_line(tmp_path, capsys):
    maps, _ = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    (tmp_path / "bad.csv").write_text("tube;t1\n1;2\n")
    (tmp_path / "text.h5").write_text("not hdf5")
    calls = [
        [str(tmp_path / "missing.h5")],
        [str(tmp_path / "text.h5")],
        [str(tmp_path / "maps.h5"), "--t1-limits", "3", "4"],
        [str(tmp_path / "maps.h5"), "--reference", str(tmp_path / "bad.csv")],
        [str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "missing.npy")],
    ]
    for call in calls:
        assert main(["analyze", *call, "-o", str(tmp_path / "report")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == len(calls) and all(line.startswith("blochmap: error:") for line in errors)
    assert "no such file" in errors[0] and "no tubes found" in errors[2]


# --- maps of other tools and stacks of slices ---------------------------------------------------

BY_SLICE = ["slice"] + CONTRACT


def _assert_thesis_tubes(rows, rtol=0.035):
    """Rows of the nine synthetic tubes: labels 1…9 with the thesis's values."""
    assert [int(row["label"]) for row in rows] == list(range(1, 10))
    for row in rows:
        label = int(row["label"])
        assert float(row["T1_mean"]) == pytest.approx(THESIS_T1[label - 1], rel=rtol)
        assert float(row["T2_mean"]) == pytest.approx(THESIS_T2[label - 1], rel=rtol)


def test_foreign_hdf5_maps(tmp_path):
    import h5py

    maps, _ = synthetic_maps()
    with h5py.File(tmp_path / "other.h5", "w") as file:  # another tool: no blochmap attributes
        file["T1"] = (1000 * maps["T1"]).astype(np.float32)
        file["T1"].attrs["units"] = "ms"
        file["T2"] = maps["T2"]
        file["M0"] = maps["M0"]
    assert main(["analyze", str(tmp_path / "other.h5"), "-o", str(tmp_path / "report")]) == 0
    columns, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert columns == CONTRACT
    _assert_thesis_tubes(rows)
    with h5py.File(tmp_path / "no-m0.h5", "w") as file:
        file["T1"], file["T2"] = maps["T1"], maps["T2"]
    images = read_any_maps(tmp_path / "no-m0.h5")
    assert images["kind"] == "hdf5" and images["M0"] is None
    np.testing.assert_array_equal(images["T1"], maps["T1"])


def _two_slices():
    """Two slices of the synthetic phantom (different noise); tube 5 is missing in slice 1."""
    first, truth_label = synthetic_maps(seed=1)
    second, _ = synthetic_maps(seed=2)
    for name in ("T1", "T2", "M0"):
        second[name] = np.where(truth_label == 5, 0.0, second[name])
    return {name: np.stack([first[name], second[name]]) for name in first}, truth_label


def test_two_slice_maps_give_rows_per_slice_and_all(tmp_path):
    maps, truth_label = _two_slices()
    io.write_maps(tmp_path / "stack.h5", {**maps, "coils": np.ones((2, 1, 64, 64))},
                  {"config": {}, "residual": [[1.0], [1.0]], "time_per_step": [[1.0], [1.0]],
                   "slice_indices": [3, 4]})
    _write_reference(tmp_path / "ref.csv")
    assert main(["analyze", str(tmp_path / "stack.h5"), "--reference", str(tmp_path / "ref.csv"),
                 "-o", str(tmp_path / "report")]) == 0
    columns, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert columns == ["slice"] + WITH_REFERENCE
    by_slice = {name: [row for row in rows if row["slice"] == name] for name in ("3", "4", "all")}
    assert sum(len(group) for group in by_slice.values()) == len(rows)  # slice = acquisition index
    _assert_thesis_tubes(by_slice["3"])
    assert [int(row["label"]) for row in by_slice["4"]] == [1, 2, 3, 4, 6, 7, 8, 9]  # numbered through
    _assert_thesis_tubes(by_slice["all"])
    labels = analysis.segment_slices(maps["T1"], maps["T2"], maps["M0"])
    for row in by_slice["all"]:  # pooled over the slices' pixels, matched to the references
        label, inside = int(row["label"]), labels == int(row["label"])
        assert np.all(truth_label[inside.any(axis=0)] == label)
        assert int(row["pixels"]) == inside.sum() == sum(
            int(other["pixels"]) for other in rows if other["label"] == row["label"] and other["slice"] != "all")
        assert float(row["T1_mean"]) == pytest.approx(maps["T1"][inside].mean(), rel=1e-5)
        assert float(row["T1_ref"]) == THESIS_T1[label - 1] and abs(float(row["T1_rel_error"])) < 0.035
    roi = np.where(truth_label == 5, 5, 0)  # one 2D ROI image for every slice
    np.save(tmp_path / "roi.npy", roi)
    assert main(["analyze", str(tmp_path / "stack.h5"), "--roi", str(tmp_path / "roi.npy"),
                 "-o", str(tmp_path / "roi")]) == 0
    columns, rows = _read_csv(tmp_path / "roi" / "tubes.csv")
    assert columns == BY_SLICE and [row["slice"] for row in rows] == ["3", "4", "all"]
    assert float(rows[0]["T1_mean"]) == pytest.approx(maps["T1"][0][truth_label == 5].mean(), rel=1e-5)
    assert float(rows[1]["T1_mean"]) == 0.0  # the missing tube, as the ROI says


def test_linking_refuses_tubes_that_swap_places():
    labels = np.zeros((2, 12, 12), np.int32)
    labels[0, 2:5, 2:5], labels[0, 2:5, 7:10] = 1, 2  # two tubes in slice 0
    labels[1, 2:5, 4:8] = 1  # one tube in slice 1 overlapping both
    with pytest.raises(InputError, match="slice 0"):
        analysis.link_slices(labels)
    labels[1] = 0
    labels[1, 3:6, 7:10] = 1  # only the second tube, shifted by a pixel
    linked = analysis.link_slices(labels)
    assert set(np.unique(linked[1])) == {0, 2} and set(np.unique(linked[0])) == {0, 1, 2}


def test_nifti_maps(tmp_path):
    import nibabel

    maps, _ = _two_slices()
    for name in ("T1", "T2", "M0"):  # another tool's files, (x, y, slice) volumes
        volume = np.transpose(maps[name], (2, 1, 0)).astype(np.float32)
        nibabel.save(nibabel.Nifti1Image(volume, np.diag([2.0, 2.0, 5.0, 1.0])), tmp_path / f"sub01_{name}.nii.gz")
    images = read_any_maps(tmp_path / "sub01_T1.nii.gz")
    assert images["kind"] == "nifti" and images["T1"].shape == (2, 64, 64)
    np.testing.assert_allclose(images["T1"], maps["T1"], rtol=1e-6)  # map[k, iy, ix] = data[ix, iy, k]
    assert main(["analyze", str(tmp_path / "sub01_T1.nii.gz"), "-o", str(tmp_path / "report")]) == 0
    columns, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert columns == BY_SLICE
    _assert_thesis_tubes([row for row in rows if row["slice"] == "0"])
    _assert_thesis_tubes([row for row in rows if row["slice"] == "all"])


def test_bart_cfl_maps(tmp_path):
    maps, _ = synthetic_maps()
    for name in ("T1", "T2", "M0"):  # BART images: dims (x, y), so the transpose of map[iy, ix]
        io.write_cfl(tmp_path / f"moba_{name}", maps[name].T)
    for given in ("moba_T1", "moba_T1.cfl", "moba_T1.hdr"):
        images = read_any_maps(tmp_path / given)
        assert images["kind"] == "cfl" and np.isrealobj(images["T1"])
        np.testing.assert_allclose(images["T1"], maps["T1"], rtol=1e-6)
    assert main(["analyze", str(tmp_path / "moba_T1.cfl"), "-o", str(tmp_path / "report")]) == 0
    columns, rows = _read_csv(tmp_path / "report" / "tubes.csv")
    assert columns == CONTRACT
    _assert_thesis_tubes(rows)
    stack, _ = _two_slices()  # slices in BART's SLICE_DIM 13
    for name in ("T1", "T2"):
        io.write_cfl(tmp_path / name, np.transpose(stack[name], (2, 1, 0)).reshape((64, 64) + (1,) * 11 + (2,)))
    images = read_any_maps(tmp_path / "T1.cfl")
    assert images["T1"].shape == (2, 64, 64) and images["M0"] is None
    np.testing.assert_allclose(images["T2"], stack["T2"], rtol=1e-6)


def test_bad_map_files_are_one_line_errors_naming_them(tmp_path, capsys):
    import h5py

    maps, _ = synthetic_maps()
    with h5py.File(tmp_path / "images.h5", "w") as file:
        file["images"] = maps["T1"]
    with h5py.File(tmp_path / "ms.h5", "w") as file:
        file["T1"], file["T2"] = 1000 * maps["T1"], maps["T2"]
    with h5py.File(tmp_path / "shapes.h5", "w") as file:
        file["T1"], file["T2"] = maps["T1"], maps["T2"][:32]
    io.write_cfl(tmp_path / "coil_T1", np.ones((64, 64, 1, 4)))
    io.write_cfl(tmp_path / "coil_T2", np.ones((64, 64, 1, 4)))
    io.write_cfl(tmp_path / "moba_T1", np.ones((64, 64, 1, 1, 1, 1, 3)))  # bart moba's layout
    io.write_cfl(tmp_path / "moba_T2", np.ones((64, 64, 1, 1, 1, 1, 3)))
    (tmp_path / "T2.nii.gz").write_bytes(b"garbage")
    (tmp_path / "T1.nii.gz").write_bytes(b"garbage")
    bad = {"images.h5": "no /T1 and /T2", "ms.h5": "milliseconds", "shapes.h5": "shape",
           "coil_T1.cfl": "dimension 3", "moba_T1.cfl": "bart slice 6 0",
           "T2.nii.gz": "name the T1 map", "T1.nii.gz": "not a readable NIfTI"}
    for name in bad:
        assert main(["analyze", str(tmp_path / name), "-o", str(tmp_path / "report")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == len(bad)
    for line, (name, reason) in zip(errors, bad.items()):
        assert line.startswith(f"blochmap: error: {tmp_path / name}") and reason in line, line


# --- units, grids, reference pairing, the report directory ---------------------------------------


def _write_plain(path, **datasets):
    import h5py

    with h5py.File(path, "w") as file:
        for name, (values, unit) in datasets.items():
            file[name] = values
            if unit:
                file[name].attrs["units"] = unit


def _one_error(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error:"), lines
    return lines[0]


def test_milliseconds_are_refused_whatever_the_background(tmp_path, capsys):
    """T1 in ms beside a small positive background (median over all pixels far below 100), and
    T2 in ms beside a T1 in seconds (units="ms" on /T1 only): refused, with --roi and without."""
    maps, label = synthetic_maps()
    np.save(tmp_path / "roi.npy", label)
    background = np.random.default_rng(0).uniform(1, 50, label.shape)
    t1_ms = np.where(label == 0, background, 1000 * maps["T1"])
    assert np.median(t1_ms[t1_ms > 0]) < 100
    _write_plain(tmp_path / "t1ms.h5", T1=(t1_ms, ""), T2=(maps["T2"], ""), M0=(maps["M0"], ""))
    _write_plain(tmp_path / "t2ms.h5", T1=(1000 * maps["T1"], "ms"), T2=(1000 * maps["T2"], ""))
    for name, map_name in (("t1ms.h5", "T1"), ("t2ms.h5", "T2")):
        for roi in ([], ["--roi", str(tmp_path / "roi.npy")]):
            assert main(["analyze", str(tmp_path / name), *roi, "-o", str(tmp_path / "r")]) == 2
            line = _one_error(capsys)
            assert map_name in line and "milliseconds" in line, line
    assert not (tmp_path / "r").exists()
    _write_reference(tmp_path / "ref.csv")
    text = (tmp_path / "ref.csv").read_text().splitlines()
    (tmp_path / "ref-t2ms.csv").write_text("\n".join(
        [text[0]] + [f"{a},{b},{1000 * float(c):g}" for a, b, c in (row.split(",") for row in text[1:])]))
    with pytest.raises(InputError, match="T2 of 226 s looks like milliseconds"):
        read_reference(str(tmp_path / "ref-t2ms.csv"))


def _nifti(path, stack, affine):
    import nibabel

    nibabel.save(nibabel.Nifti1Image(np.transpose(stack, (2, 1, 0)).astype(np.float32), affine), path)


def test_nifti_companions_on_another_grid_are_refused(tmp_path, capsys):
    """A T2 stored x-flipped with an affine that says so holds the same anatomy, but not voxel
    by voxel: refused, naming both files; the same affine (or upper-case names) is accepted."""
    maps, _ = _two_slices()
    affine = np.diag([2.0, 2.0, 5.0, 1.0])
    flipped = affine.copy()
    flipped[0, 0], flipped[0, 3] = -2.0, 63 * 2.0
    _nifti(tmp_path / "T1.nii.gz", maps["T1"], affine)
    _nifti(tmp_path / "T2.nii.gz", maps["T2"][:, :, ::-1], flipped)
    assert main(["analyze", str(tmp_path / "T1.nii.gz"), "-o", str(tmp_path / "r")]) == 2
    line = _one_error(capsys)
    assert f"{tmp_path / 'T2.nii.gz'}: its affine differs from that of {tmp_path / 'T1.nii.gz'}" in line
    _nifti(tmp_path / "A_T1.NII.GZ", maps["T1"], affine)
    _nifti(tmp_path / "A_T2.NII.GZ", maps["T2"], affine)
    images = read_any_maps(tmp_path / "A_T1.NII.GZ")
    np.testing.assert_allclose(images["T2"], maps["T2"], rtol=1e-6)


def test_rgb_nifti_is_one_line(tmp_path, capsys):
    import nibabel

    rgb = np.zeros((8, 8, 1), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nibabel.save(nibabel.Nifti1Image(rgb, np.eye(4)), tmp_path / "T1.nii.gz")
    _nifti(tmp_path / "T2.nii.gz", np.ones((1, 8, 8)), np.eye(4))
    assert main(["analyze", str(tmp_path / "T1.nii.gz"), "-o", str(tmp_path / "r")]) == 2
    assert "holds RGB voxels" in _one_error(capsys)


@pytest.mark.skipif(not TRUTH.exists(), reason="shared example data not available")
def test_references_are_paired_by_label(tmp_path, capsys):
    """Rows in another order: auto refuses (label and position disagree), --match label pairs by
    the label column; ROI labels that are not 1…n: paired by label; a duplicate label is
    refused; labels that are not the tubes' fall back to position."""
    truth = io.read_truth(TRUTH)
    _write_reference(tmp_path / "reversed.csv", order=range(8, -1, -1))
    assert main(["analyze", str(TRUTH), "-o", str(tmp_path / "a"), "--reference",
                 str(tmp_path / "reversed.csv")]) == 2
    assert "give --match label (pair by label) or --match position" in _one_error(capsys)
    assert main(["analyze", str(TRUTH), "-o", str(tmp_path / "a"), "--reference",
                 str(tmp_path / "reversed.csv"), "--match", "label"]) == 0
    assert "matched by label" in capsys.readouterr().err
    _, rows = _read_csv(tmp_path / "a" / "tubes.csv")
    assert all(abs(float(row["T1_rel_error"])) < 1e-6 for row in rows)
    names = {1: 3, 2: 10, 3: 200, 4: 7, 5: 8, 6: 9, 7: 50, 8: 51, 9: 52}
    np.save(tmp_path / "gaps.npy", np.vectorize(lambda k: names.get(k, 0))(truth.label))
    (tmp_path / "gaps.csv").write_text("label,T1,T2\n" + "".join(
        f"{names[k]},{THESIS_T1[k - 1]},{THESIS_T2[k - 1]}\n" for k in range(1, 10)))
    assert main(["analyze", str(TRUTH), "--roi", str(tmp_path / "gaps.npy"), "-o", str(tmp_path / "b"),
                 "--reference", str(tmp_path / "gaps.csv")]) == 0
    _, rows = _read_csv(tmp_path / "b" / "tubes.csv")
    assert len(rows) == 9 and all(abs(float(row["T2_rel_error"])) < 1e-6 for row in rows)
    (tmp_path / "other.csv").write_text("label,T1,T2\n" + "".join(
        f"{10 + k},{THESIS_T1[k]},{THESIS_T2[k]}\n" for k in range(9)))
    assert main(["analyze", str(TRUTH), "-o", str(tmp_path / "c"), "--reference",
                 str(tmp_path / "other.csv")]) == 0
    assert "matched by position" in capsys.readouterr().err
    (tmp_path / "dup.csv").write_text("label,T1,T2\n1,0.8,0.05\n1,1.1,0.06\n")
    assert main(["analyze", str(TRUTH), "-o", str(tmp_path / "d"), "--reference",
                 str(tmp_path / "dup.csv")]) == 2
    assert "label 1 is given in more than one row" in _one_error(capsys)


def test_reference_files_of_excel_and_friends(tmp_path):
    """UTF-8 with BOM, UTF-16, semicolons with decimal commas, tabs, units in the header are
    read; latin-1 and binary files are one-line errors."""
    expected = [analysis.Reference(1, 0.819, 0.054), analysis.Reference(2, 1.131, 0.063)]
    path = tmp_path / "ref.csv"
    readable = {"utf-8-sig": "label,T1,T2\n1,0.819,0.054\n2,1.131,0.063\n",
                "utf-16": "label,T1,T2\r\n1,0.819,0.054\r\n2,1.131,0.063\r\n",
                "utf-8": "label;T1;T2\n1;0,819;0,054\n2;1,131;0,063\n"}
    for encoding, text in readable.items():
        path.write_text(text, encoding=encoding)
        assert read_reference(str(path)) == expected, encoding
    for text in ("label\tT1\tT2\n1\t0.819\t0.054\n2\t1.131\t0.063\n",
                 "label,T1 [s],T2 (ms)\n1,0.819,54\n2,1.131,63\n"):
        path.write_text(text)
        assert read_reference(str(path)) == pytest.approx(expected), text
    path.write_text("# Röhrchen\nlabel,T1,T2\n1,0.8,0.05\n", encoding="latin-1")
    with pytest.raises(InputError, match="not UTF-8 text .*save it as CSV UTF-8"):
        read_reference(str(path))
    path.write_bytes(b"label,T1,T2\n\x00\x01\x02")
    with pytest.raises(InputError, match="not a text CSV"):
        read_reference(str(path))
    path.write_text("label,T1 [min],T2\n1,0.8,0.05\n")
    with pytest.raises(InputError, match="unit 'min'"):
        read_reference(str(path))


def test_report_never_replaces_an_input_and_is_checked_first(tmp_path, capsys):
    """--reference REPORT/tubes.csv, or a directory where tubes.png goes: refused before
    anything is written."""
    maps, label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    (tmp_path / "report").mkdir()
    _write_reference(tmp_path / "report" / "tubes.csv")
    before = (tmp_path / "report" / "tubes.csv").read_bytes()
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(tmp_path / "report"),
                 "--reference", str(tmp_path / "report" / "tubes.csv")]) == 2
    assert "would replace the input" in _one_error(capsys)
    assert (tmp_path / "report" / "tubes.csv").read_bytes() == before
    np.save(tmp_path / "report" / "analysis.json", label)  # an ROI image of an odd name
    (tmp_path / "report" / "analysis.json.npy").rename(tmp_path / "report" / "analysis.json")
    (tmp_path / "report" / "tubes.csv").unlink()
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(tmp_path / "report"),
                 "--roi", str(tmp_path / "report" / "analysis.json")]) == 2
    assert "would replace the input" in _one_error(capsys)
    (tmp_path / "busy" / "tubes.png").mkdir(parents=True)
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(tmp_path / "busy")]) == 2
    assert "tubes.png names a directory" in _one_error(capsys)
    assert os.listdir(tmp_path / "busy") == ["tubes.png"]


def test_a_rerun_removes_the_earlier_runs_comparison(tmp_path, capsys):
    maps, _ = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    _write_reference(tmp_path / "ref.csv")
    report = tmp_path / "report"
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(report), "--reference",
                 str(tmp_path / "ref.csv")]) == 0
    (report / "notes.png").write_bytes(b"mine")
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(report)]) == 0
    assert f"removed {report / 'comparison.png'}" in capsys.readouterr().err
    assert sorted(os.listdir(report)) == ["analysis.json", "notes.png", "tubes.csv", "tubes.png"]


def test_upper_case_roi_suffix(tmp_path):
    maps, label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    np.save(tmp_path / "lab.npy", label)
    (tmp_path / "lab.npy").rename(tmp_path / "LAB.NPY")
    assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "LAB.NPY"),
                 "-o", str(tmp_path / "r")]) == 0
    _, rows = _read_csv(tmp_path / "r" / "tubes.csv")
    assert [int(row["pixels"]) for row in rows] == [int((label == k).sum()) for k in range(1, 10)]


def test_a_nifti_label_image_gives_the_tubes_of_the_same_npy_roi(tmp_path, capsys):
    """ITK-SNAP/Slicer ROIs were refused ('is not an HDF5 file'): a label image written by
    nibabel, x the first axis, singleton third dimension, integer or float labels, lands on the
    pixels of the same ROI given as .npy (the tubes are not symmetric under a transpose); a
    label 1.5, a wrong shape and --interior are one line naming the file."""
    import nibabel

    maps, label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    np.save(tmp_path / "roi.npy", label)
    assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "roi.npy"),
                 "-o", str(tmp_path / "npy")]) == 0
    _, expected = _read_csv(tmp_path / "npy" / "tubes.csv")
    affine = np.diag([2.0, 2.0, 5.0, 1.0])

    def save(values, name):
        nibabel.save(nibabel.Nifti1Image(values.T[:, :, None], affine), tmp_path / name)
        return str(tmp_path / name)

    for roi in (save(label.astype(np.int16), "roi.nii.gz"), save(label.astype(np.float32), "roi.nii")):
        assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", roi, "-o", str(tmp_path / "r")]) == 0
        assert _read_csv(tmp_path / "r" / "tubes.csv")[1] == expected
    capsys.readouterr()
    for values, name, words in (
            (label * np.float32(1.5), "half.nii.gz", "ROI labels must be whole numbers"),
            (label[:, :32].astype(np.int16), "narrow.nii.gz", "of shape (64, 64), got int64 (64, 32)")):
        assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", save(values, name),
                     "-o", str(tmp_path / "r")]) == 2
        line = _one_error(capsys)
        assert f"{tmp_path / name}: " in line and words in line
    assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "roi.nii.gz"),
                 "--interior", "-o", str(tmp_path / "r")]) == 2
    assert "a NIfTI ROI image is used as it is" in _one_error(capsys)


def test_auto_matching_refuses_rows_out_of_label_order_and_label_needs_a_common_label():
    """A CSV written to the earlier rule (row k for tube k) with other numbers was paired by
    label silently (−44 %, −76 %); --match label without a common label gave all-NaN errors."""
    tubes = [analysis.Tube(k, 10, 1.0 + k, 0.0, 0.1 * k, 0.0, (0.0, 0.0)) for k in (1, 2, 3)]
    in_order = [analysis.Reference(k, 1.0 + k, 0.1 * k) for k in (1, 2, 3)]
    reversed_rows = in_order[::-1]
    assert analysis.matching_method(tubes, in_order) == "label"
    with pytest.raises(InputError) as excinfo:
        analysis.matching_method(tubes, reversed_rows)
    assert "--match label" in str(excinfo.value) and "--match position" in str(excinfo.value)
    assert analysis.match_references(tubes, reversed_rows, "label")[1] == in_order[0]
    with pytest.raises(InputError) as excinfo:
        analysis.match_references(tubes, [analysis.Reference(10 + k, 1.0, 0.1) for k in (1, 2, 3)],
                                  "label")
    assert "no reference label" in str(excinfo.value)


def test_units_option_keeps_or_converts_another_tools_times(tmp_path):
    """A seconds map whose tubes sit at a fit's 20 s T2 cap was refused as milliseconds with
    no way round; --units s keeps it, --units ms converts."""
    import h5py

    t1 = np.full((16, 16), 1.2)
    t2 = np.full((16, 16), 20.0)
    with h5py.File(tmp_path / "maps.h5", "w") as file:
        file["T1"], file["T2"] = t1, t2
    assert read_any_maps(tmp_path / "maps.h5", "s")["T2"].max() == 20.0
    converted = read_any_maps(tmp_path / "maps.h5", "ms")
    np.testing.assert_allclose(converted["T1"], 1.2e-3)
    np.testing.assert_allclose(converted["T2"], 2e-2)


def test_units_ms_for_a_blochmap_maps_file_is_refused(tmp_path):
    """It was ignored without a word: blochmap's own maps are seconds."""
    t1 = np.full((16, 16), 1.2)
    _write_maps(tmp_path / "maps.h5", t1, t1 / 10, np.ones((16, 16)))
    assert read_any_maps(tmp_path / "maps.h5", "s")["T1"].max() == pytest.approx(1.2)
    with pytest.raises(InputError) as error:
        read_any_maps(tmp_path / "maps.h5", "ms")
    assert "--units ms is for maps blochmap did not write" in str(error.value)


def test_status_takes_an_inbox_whose_state_folder_was_removed(tmp_path, capsys):
    """An inbox with done/ and failed/ but no .blochmap (a clean-up of dot-folders) was refused
    as never served."""
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / "scan.h5").write_bytes(b"x")
    assert main(["status", str(tmp_path)]) == 0


# --- a phantom's truth as the reference and its interior ROIs ----------------------------------


@needs_shared
def test_a_truth_file_serves_as_reference_and_its_interior_as_rois(tmp_path, capsys):
    """The truths hold every tube's T1/T2 and the interior ROIs the documented accuracy figures
    use; --reference took only a hand-made CSV ('not UTF-8 text' for the truth)."""
    truth = TRUTH
    t = io.read_truth(truth)
    references = read_reference(str(truth))
    assert [r.label for r in references] == sorted(set(t.label[t.label > 0].tolist()))
    for reference in references:
        assert reference.t1 == pytest.approx(np.median(t.t1[t.label == reference.label]))
        assert reference.t2 == pytest.approx(np.median(t.t2[t.label == reference.label]))
    maps = tmp_path / "maps.h5"  # the truth itself, 1 % off in T1: every error is +1.0 %
    _write_maps(maps, 1.01 * t.t1, t.t2, np.abs(t.m0) + 0.1)
    assert main(["analyze", str(maps), "--roi", str(truth), "--interior", "--reference",
                 str(truth), "-o", str(tmp_path / "report")]) == 0
    with open(tmp_path / "report" / "tubes.csv") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == len(references)
    for row in rows:
        assert int(row["pixels"]) == np.count_nonzero(t.interior == int(row["label"]))
        assert float(row["T1_rel_error"]) == pytest.approx(0.01, abs=1e-6)
        assert abs(float(row["T2_rel_error"])) < 1e-6
    capsys.readouterr()


def _analyze_with_zeros(tmp_path, capsys, zeroed) -> list:
    """The log lines of `analyze` (references and ROIs from the shared truth) on the truth's
    maps with T1 = T2 = 0 at the boolean image ``zeroed`` (outside the support)."""
    t = io.read_truth(TRUTH)
    t1, t2 = np.where(zeroed, 0.0, t.t1), np.where(zeroed, 0.0, t.t2)
    maps = tmp_path / "maps.h5"
    _write_maps(maps, t1, t2, np.abs(t.m0) + 0.1)
    capsys.readouterr()
    assert main(["analyze", str(maps), "--roi", str(TRUTH), "--reference", str(TRUTH),
                 "-o", str(tmp_path / "report")]) == 0
    return capsys.readouterr().err.splitlines()


def test_a_tube_outside_the_maps_support_is_marked(tmp_path, capsys):
    """A tube the reconstruction left out (T1 = T2 = 0 there) printed 'T1 0(0) s … -100.0%'
    with nothing to say why."""
    label = io.read_truth(TRUTH).label
    left_out = int(label.max())
    lines = _analyze_with_zeros(tmp_path, capsys, label == left_out)
    marked = [line for line in lines if "outside the maps' support" in line]
    assert len(marked) == 1 and marked[0].startswith(f"tube {left_out}:"), lines
    assert "lie outside" not in marked[0]  # the whole tube, not some of its pixels


def test_a_tube_partly_outside_the_maps_support_is_marked(tmp_path, capsys):
    """A weak tube the support refinement cut in part (5 of its 13 pixels 0) printed
    '-38.4% / -35.8%' with nothing to say why (a campaign with independent data)."""
    label = io.read_truth(TRUTH).label
    cut = int(label.max())
    pixels = np.argwhere(label == cut)
    zeroed = np.zeros(label.shape, bool)
    zeroed[tuple(pixels[:3].T)] = True
    lines = _analyze_with_zeros(tmp_path, capsys, zeroed)
    marked = [line for line in lines if "lie outside the maps' support" in line]
    assert len(marked) == 1 and marked[0].startswith(f"tube {cut}:"), lines
    assert f"3 of its {len(pixels)} px" in marked[0]
    with open(tmp_path / "report" / "tubes.csv") as file:  # the contract's columns, no more
        assert tuple(next(csv.reader(file))) == analysis.TABLE_COLUMNS + analysis.REFERENCE_COLUMNS


def test_a_reference_hdf5_without_a_truth_and_interior_without_a_truth_are_one_line(tmp_path, capsys):
    maps, _ = synthetic_maps()
    plain = tmp_path / "plain.h5"
    _write_plain(plain, T1=(maps["T1"], None), T2=(maps["T2"], None))
    roi = tmp_path / "roi.npy"
    np.save(roi, np.ones((64, 64), int))
    for arguments, words in ((["--reference", str(plain)], "/T1, /T2 and /label; it has no /label"),
                             (["--roi", str(plain), "--interior"], "has no /interior dataset"),
                             (["--roi", str(roi), "--interior"], "a .npy ROI image is used as it is")):
        assert main(["analyze", str(plain), *arguments, "-o", str(tmp_path / "r")]) == 2
        line = capsys.readouterr().err.strip()
        assert line.startswith("blochmap: error: ") and words in line, line


def test_a_directory_given_to_analyze_names_the_t1_map_in_it(tmp_path, capsys):
    """`analyze maps.nifti` (reconstruct's --nifti directory) said only 'is not a file'."""
    folder = tmp_path / "maps.nifti"
    folder.mkdir()
    (folder / "T1.nii.gz").write_bytes(b"x")
    assert main(["analyze", str(folder), "-o", str(tmp_path / "r")]) == 2
    line = capsys.readouterr().err.strip()
    assert line == (f"blochmap: error: {folder}: is a directory; give the maps file or the T1 "
                    f"map in it ({folder / 'T1.nii.gz'})")


def test_a_truth_reference_honours_units_and_is_checked_for_milliseconds(tmp_path):
    import h5py

    label = np.zeros((8, 8), int)
    label[2:5, 2:5] = 1
    for unit, t1, expected in (("ms", 800.0, 0.8), ("", 800.0, None)):
        path = tmp_path / f"truth{unit}.h5"
        with h5py.File(path, "w") as file:
            file["T1"], file["T2"], file["label"] = np.where(label, t1, 0.0), np.where(label, 80.0, 0.0), label
            if unit:
                file["T1"].attrs["units"] = file["T2"].attrs["units"] = unit
        if expected is None:  # no unit: seconds, and 800 s is refused as milliseconds
            with pytest.raises(InputError, match="looks like milliseconds"):
                read_reference(str(path))
        else:
            reference, = read_reference(str(path))
            assert reference.t1 == pytest.approx(expected) and reference.t2 == pytest.approx(0.08)


def test_interior_needs_a_truth_roi_and_an_empty_interior_is_named(tmp_path, capsys):
    """--interior without --roi fell back to the segmentation unseen."""
    import h5py

    maps, label = synthetic_maps()
    plain = tmp_path / "maps.h5"
    _write_plain(plain, T1=(maps["T1"], None), T2=(maps["T2"], None))
    assert main(["analyze", str(plain), "--interior", "-o", str(tmp_path / "r")]) == 2
    assert "--interior takes the /interior ROIs of the --roi truth file" in capsys.readouterr().err
    truth = tmp_path / "truth.h5"
    with h5py.File(truth, "w") as file:
        file["label"], file["interior"] = label, np.zeros_like(label)
    assert main(["analyze", str(plain), "--roi", str(truth), "--interior",
                 "-o", str(tmp_path / "r")]) == 2
    assert "/interior is empty" in capsys.readouterr().err


def test_tubes_without_interior_pixels_are_named_not_dropped_silently(tmp_path, capsys):
    """A small tube at a small image size has no pixel 1.5 px inside its edge (the 25² default
    phantom's tube 5): --interior reported '8 tubes' without saying which one was missing."""
    import h5py

    maps, label = synthetic_maps()
    plain = tmp_path / "maps.h5"
    _write_plain(plain, T1=(maps["T1"], None), T2=(maps["T2"], None))
    interior = np.where(label == 2, 0, label)
    truth = tmp_path / "truth.h5"
    with h5py.File(truth, "w") as file:
        file["label"], file["interior"] = label, interior
    assert main(["analyze", str(plain), "--roi", str(truth), "--interior",
                 "-o", str(tmp_path / "r")]) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "/interior pixel" in line]
    assert notes == [f"note: {truth}: tube 2 has no /interior pixel (none lies 1.5 px inside the "
                     "tube at this image size) and is not analysed; without --interior its "
                     "/label counts every tube"]
    _, rows = _read_csv(tmp_path / "r" / "tubes.csv")
    assert sorted(int(row["label"]) for row in rows) == sorted(set(np.unique(interior)) - {0})


def test_a_t1_map_without_values_is_named_not_counted_as_passing(tmp_path, capsys):
    """An all-NaN T1 map was skipped like a missing T2: 'no tubes found (4096 pixels pass T1
    0.5-2 s …)'."""
    maps, _ = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", np.full_like(maps["T1"], np.nan), maps["T2"], maps["M0"])
    assert main(["analyze", str(tmp_path / "maps.h5"), "-o", str(tmp_path / "report")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "the T1 map has no finite value" in error[0], error
    assert not (tmp_path / "report").exists()


def test_a_roi_label_far_beyond_any_tube_count_is_named(tmp_path, capsys):
    """Labels of 2**62 were reported as 'no positive labels' or as 0 tubes found."""
    maps, truth_label = synthetic_maps()
    _write_maps(tmp_path / "maps.h5", maps["T1"], maps["T2"], maps["M0"])
    np.save(tmp_path / "roi.npy", np.where(truth_label == 5, 2 ** 62, 0).astype(np.uint64))
    assert main(["analyze", str(tmp_path / "maps.h5"), "--roi", str(tmp_path / "roi.npy"),
                 "-o", str(tmp_path / "report")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and f"holds label {2 ** 62}" in error[0], error
