"""Tube analysis: segmentation of synthetic maps with noise and ringing, exact means on the
shared truth, reference matching, the tubes.csv contract and one-line errors."""
import csv
import os
from pathlib import Path

import numpy as np
import pytest

from service import analysis, io
from service.analyze_command import read_reference
from service.cli import main
from service.errors import InputError
from service.phantom import THESIS_T1, THESIS_T2

SHARED = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                             Path(__file__).resolve().parents[3] / "shared" / "data"))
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
                                     {"closing": 0}, {"erosion_shape": "disc"}, {"m0_fraction": 1.5}])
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
