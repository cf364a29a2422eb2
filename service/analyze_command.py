"""Tube analysis of a maps file: per-tube T1/T2 statistics, optionally against references.

MAPS: a blochmap maps file (reconstruct or fit output) or a truth file (/T1, /T2, /M0, /label).
Tubes are found automatically (threshold T1/T2 and |M0|, particle size range, per-tube closing
2x2 and erosion 3x3, numbered row by row from the top left; docs/analysis.md) or given as manual
ROIs (--roi: an integer label image, .npy or HDF5 with /label). Times in seconds.

REPORT_DIR (created if needed; every file written to a temporary name and renamed):
  tubes.csv       label,pixels,T1_mean,T1_std,T2_mean,T2_std  [+ T1_ref,T2_ref,T1_rel_error,
                  T2_rel_error with --reference]; std with N - 1, NaN for a one-pixel tube
  tubes.png       T1 and T2 maps with the labelled ROIs
  comparison.png  measured (mean +- std) against reference (with --reference)
  analysis.json   settings, matching, ROI centroids

--reference: CSV with a header row and columns label,T1,T2 [s]; tubes are matched by position
(k-th tube <-> k-th row), by value, or (auto) by position when the counts agree.

Example:
  blochmap analyze maps.h5 --reference phantom-ref.csv -o report/
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

from service import analysis, atomic, io
from service.errors import InputError

NAME = "analyze"
HELP = "per-tube T1/T2 statistics of a maps file, optionally against reference values"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("maps", help="maps file (HDF5: reconstruct/fit output, or a truth file)")
    parser.add_argument("-o", "--output", required=True, metavar="REPORT_DIR",
                        help="report directory (created if needed)")
    parser.add_argument("--reference", help="CSV with columns label,T1,T2 [s]")
    parser.add_argument("--match", choices=analysis.MATCHING, default="auto",
                        help="match tubes to references by position or value (default auto)")
    parser.add_argument("--roi", help="manual ROIs: integer label image (.npy, or HDF5 with /label)")
    group = parser.add_argument_group("automatic segmentation (docs/analysis.md)")
    group.add_argument("--t1-limits", nargs=2, type=float, metavar=("LOW", "HIGH"),
                       default=analysis.DEFAULT_T1_LIMITS, help="T1 window [s] (default %(default)s)")
    group.add_argument("--t2-limits", nargs=2, type=float, metavar=("LOW", "HIGH"),
                       default=analysis.DEFAULT_T2_LIMITS, help="T2 window [s] (default %(default)s)")
    group.add_argument("--m0-fraction", type=float, default=analysis.DEFAULT_M0_FRACTION,
                       help="least |M0| relative to its 99th percentile within the T1/T2 windows "
                            "(default %(default)s; 0 off)")
    group.add_argument("--size-fractions", nargs=2, type=float, metavar=("LOW", "HIGH"),
                       default=analysis.DEFAULT_SIZE_FRACTIONS,
                       help="particle size range as fractions of the image area (default %(default)s)")
    group.add_argument("--closing", type=int, default=analysis.DEFAULT_CLOSING,
                       help="closing kernel edge [px] (default %(default)s; 1 off)")
    group.add_argument("--erosion", type=int, default=analysis.DEFAULT_EROSION,
                       help="erosion kernel edge [px] (default %(default)s; 1 off)")
    group.add_argument("--erosion-shape", choices=analysis.EROSION_SHAPES, default="cross",
                       help="3x3 erosion kernel: cross (4-neighbours) or square (default %(default)s)")


# --- inputs ----------------------------------------------------------------------------------


def read_maps_or_truth(path: str) -> dict:
    """The datasets of a maps file, or of a truth file as a fallback (T1, T2 [s], M0, label),
    and "kind": "maps" or "truth". A file that is neither raises the maps reader's error."""
    try:
        return {**io.read_maps(path), "kind": "maps"}
    except InputError as maps_error:
        if "is not a blochmap-maps file" not in str(maps_error):
            raise
        try:
            truth = io.read_truth(path)
        except InputError:
            raise maps_error from None
        return {"T1": truth.t1, "T2": truth.t2, "M0": truth.m0, "label": truth.label, "kind": "truth"}


def read_roi(path: str, shape: tuple[int, int]) -> np.ndarray:
    """Manual ROIs: an integer label image (0 background) of the maps' shape."""
    if Path(path).suffix == ".npy":
        labels = io.read_numpy(path, "a readable .npy array")
    else:
        labels = _hdf5_labels(path)
    labels = np.asarray(labels)
    if labels.dtype.kind not in "biu" or labels.shape != tuple(shape):
        raise InputError(f"{path}: ROIs must be a non-negative integer image of shape {tuple(shape)}, "
                         f"got {labels.dtype} {labels.shape}")
    if labels.min() < 0 or not labels.any():
        raise InputError(f"{path}: the ROI image has no positive labels")
    return labels.astype(np.int64)


def _hdf5_labels(path: str) -> np.ndarray:
    datasets = read_maps_or_truth(path)
    for name in ("label", "roi"):
        if name in datasets:
            return datasets[name]
    raise InputError(f"{path}: the maps file has no /label dataset with ROIs")


def read_reference(path: str) -> list[analysis.Reference]:
    """References from a CSV with a header and columns label, T1, T2 [s] (any order/case)."""
    try:
        with open(path, newline="") as file:
            lines = [line for line in file if line.strip() and not line.lstrip().startswith("#")]
    except OSError as error:
        raise InputError(f"{path}: cannot read the reference file ({error.strerror})") from None
    reader = csv.reader(lines)
    header = [name.strip().lower() for name in next(reader, [])]
    missing = [name for name in ("label", "t1", "t2") if name not in header]
    if missing:
        raise InputError(f"{path}: the header must name the columns label,T1,T2 (missing "
                         f"{', '.join(missing)})")
    positions = {name: header.index(name) for name in ("label", "t1", "t2")}
    references = [_reference_row(row, positions, f"{path}: row {number}")
                  for number, row in enumerate(reader, start=2)]
    if not references:
        raise InputError(f"{path}: has no reference rows")
    if max(reference.t1 for reference in references) > 100:
        raise InputError(f"{path}: T1 values above 100 s look like milliseconds; give seconds")
    return references


def _reference_row(row: list[str], positions: dict, where: str) -> analysis.Reference:
    if len(row) < len(positions) or len(row) <= max(positions.values()):
        raise InputError(f"{where}: expected columns label,T1,T2, got {','.join(row)!r}")
    try:
        label = int(row[positions["label"]])
        t1, t2 = float(row[positions["t1"]]), float(row[positions["t2"]])
    except ValueError:
        raise InputError(f"{where}: label must be a whole number and T1, T2 numbers [s], got "
                         f"{','.join(row)!r}") from None
    if not (math.isfinite(t1) and math.isfinite(t2) and t1 > 0 and t2 > 0):
        raise InputError(f"{where}: T1 and T2 must be positive seconds, got {t1:g}, {t2:g}")
    return analysis.Reference(label, t1, t2)


def settings_from_args(args) -> analysis.SegmentationSettings:
    return analysis.SegmentationSettings(
        t1_limits=tuple(args.t1_limits), t2_limits=tuple(args.t2_limits),
        m0_fraction=args.m0_fraction, size_fractions=tuple(args.size_fractions),
        closing=args.closing, erosion=args.erosion, erosion_shape=args.erosion_shape)


# --- outputs ---------------------------------------------------------------------------------


def _cell(value) -> str:
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return "nan" if not math.isfinite(value) else f"{value:.6g}"


def write_table(path: Path, rows: list[dict], with_reference: bool) -> None:
    columns = analysis.TABLE_COLUMNS + (analysis.REFERENCE_COLUMNS if with_reference else ())
    with atomic.replacing(path) as temporary, open(temporary, "w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row[name]) for name in columns])


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    return pyplot


def _save(figure, path: Path) -> None:
    pyplot = _pyplot()
    try:
        figure.tight_layout()
        with atomic.replacing(path, keep_suffix=True) as temporary:
            figure.savefig(temporary, dpi=110, format="png")
    finally:
        pyplot.close(figure)


def write_roi_figure(path: Path, images: dict, labels: np.ndarray, tubes: list) -> None:
    """T1 and T2 maps [s] with the ROI outlines and tube numbers."""
    pyplot = _pyplot()
    panels = [(name, images[name]) for name in ("T1", "T2") if np.isfinite(images[name]).any()]
    figure, axes = pyplot.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.4), squeeze=False)
    for axis, (name, image) in zip(axes[0], panels):
        inside = image[labels > 0]
        high = np.nanpercentile(inside, 99) * 1.3 if inside.size else np.nanmax(image)
        shown = axis.imshow(image, cmap="viridis", vmin=0, vmax=high, origin="upper")
        for tube in tubes:
            axis.contour(labels == tube.label, levels=[0.5], colors="white", linewidths=0.8)
            axis.text(tube.centroid[1], tube.centroid[0], str(tube.label), color="red",
                      ha="center", va="center", fontsize=9, fontweight="bold")
        axis.set_title(f"{name} [s] and ROIs")
        axis.set_axis_off()
        figure.colorbar(shown, ax=axis, fraction=0.046)
    _save(figure, path)


def write_comparison_figure(path: Path, rows: list[dict]) -> None:
    """Measured mean ± std against reference for T1 and T2, with the identity line."""
    pyplot = _pyplot()
    figure, axes = pyplot.subplots(1, 2, figsize=(10, 4.4))
    for axis, name in zip(axes, ("T1", "T2")):
        pairs = [(row[f"{name}_ref"], row[f"{name}_mean"], row[f"{name}_std"], row["label"])
                 for row in rows if math.isfinite(row[f"{name}_ref"]) and math.isfinite(row[f"{name}_mean"])]
        if pairs:
            reference, mean, std, label = (np.array(values) for values in zip(*pairs))
            axis.errorbar(reference, mean, yerr=np.nan_to_num(std), fmt="o", capsize=3)
            for x, y, number in zip(reference, mean, label):
                axis.annotate(str(number), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
            span = [0, max(reference.max(), (mean + np.nan_to_num(std)).max()) * 1.1]
            axis.plot(span, span, "k--", linewidth=0.8, label="identity")
            axis.legend(loc="upper left")
        axis.set_xlabel(f"reference {name} [s]")
        axis.set_ylabel(f"measured {name} [s] (mean ± std)")
        axis.set_title(name)
    _save(figure, path)


def _summary(args, settings, tubes, matches, kind) -> dict:
    return {
        "maps": str(args.maps), "maps_kind": kind, "roi": args.roi, "reference": args.reference,
        "match": args.match, "settings": None if args.roi else {
            "t1_limits_s": settings.t1_limits, "t2_limits_s": settings.t2_limits,
            "m0_fraction": settings.m0_fraction, "size_fractions": settings.size_fractions,
            "closing_px": settings.closing, "erosion_px": settings.erosion,
            "erosion_shape": settings.erosion_shape},
        "tubes": [{"label": tube.label, "pixels": tube.pixels,
                   "centroid_row_col_px": tube.centroid,
                   "reference_label": matches[tube.label].label if matches and tube.label in matches
                   else None} for tube in tubes],
    }


# --- the command -----------------------------------------------------------------------------


def find_tubes(args, images: dict, settings) -> np.ndarray:
    """Label image of the tubes: manual ROIs or the automatic segmentation."""
    if args.roi:
        return read_roi(args.roi, images["T1"].shape)
    labels = analysis.segment_tubes(images["T1"], images["T2"], images["M0"], settings)
    if not labels.any():
        passed = int(analysis.threshold_mask(images["T1"], images["T2"], settings, images["M0"]).sum())
        raise InputError(
            f"{args.maps}: no tubes found ({passed} pixels pass T1 {settings.t1_limits[0]:g}-"
            f"{settings.t1_limits[1]:g} s, T2 {settings.t2_limits[0]:g}-{settings.t2_limits[1]:g} s, "
            f"|M0| >= {settings.m0_fraction:g} x p99; particles of "
            f"{analysis.size_range(images['T1'].shape, settings)[0]:.0f}-"
            f"{analysis.size_range(images['T1'].shape, settings)[1]:.0f} px); adjust --t1-limits, "
            "--t2-limits, --m0-fraction or --size-fractions, or give --roi")
    return labels


def run(args) -> int:
    settings = settings_from_args(args)
    references = read_reference(args.reference) if args.reference else None
    images = read_maps_or_truth(args.maps)
    labels = find_tubes(args, images, settings)
    tubes = analysis.measure_tubes(labels, images["T1"], images["T2"])
    matches = analysis.match_references(tubes, references, args.match) if references else None
    rows = analysis.tube_table(tubes, matches)
    report = Path(args.output)
    try:
        report.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{report}: cannot create the report directory ({error.strerror})") from None
    write_table(report / "tubes.csv", rows, references is not None)
    write_roi_figure(report / "tubes.png", images, labels, tubes)
    if references is not None:
        write_comparison_figure(report / "comparison.png", rows)
    summary = _summary(args, settings, tubes, matches, images["kind"])
    with atomic.replacing(report / "analysis.json") as temporary, open(temporary, "w") as file:
        json.dump(summary, file, indent=2)
    _log(rows, references is not None)
    print(f"wrote {report / 'tubes.csv'} ({len(tubes)} tubes)", file=sys.stderr)
    return 0


def _log(rows: list[dict], with_reference: bool) -> None:
    for row in rows:
        line = (f"tube {row['label']}: {row['pixels']} px, T1 {row['T1_mean']:.4g}({row['T1_std']:.2g}) s, "
                f"T2 {row['T2_mean']:.4g}({row['T2_std']:.2g}) s")
        if with_reference:
            line += f"; vs ref {100 * row['T1_rel_error']:+.1f}% / {100 * row['T2_rel_error']:+.1f}%"
        print(line, file=sys.stderr)
