"""Tube analysis of T1/T2 maps: per-tube T1/T2 statistics, optionally against references.

MAPS: a blochmap maps file (reconstruct or fit output), any HDF5 file with /T1 and /T2 [s]
(optional /M0; a truth file with /label qualifies), NIfTI maps (T1.nii.gz or <stem>_T1.nii.gz,
with T2 and M0 beside it named by replacing T1) or BART maps (T1.cfl/.hdr or <stem>_T1.cfl/.hdr,
likewise); one slice (ny, nx) or a stack (n_slices, ny, nx) (docs/formats.md).
Tubes are found automatically (threshold T1/T2 and |M0|, particle size range, per-tube closing
2x2 and erosion 3x3, numbered row by row from the top left; docs/analysis.md) or given as manual
ROIs (--roi: an integer label image, .npy, NIfTI .nii/.nii.gz or HDF5 with /label). Times in
seconds.

Multi-slice maps: every slice is segmented alone, tubes are numbered through the stack, and
tubes.csv starts with a slice column: one row per tube and slice, then per tube the statistics
of its pixels pooled over all slices (slice = all), which are matched to the references.

REPORT_DIR (created if needed; every file written to a temporary name and renamed):
  tubes.csv       [slice,]label,pixels,T1_mean,T1_std,T2_mean,T2_std  [+ T1_ref,T2_ref,
                  T1_rel_error,T2_rel_error with --reference]; std with N - 1, NaN for a
                  one-pixel tube
  tubes.png       T1 and T2 maps with the labelled ROIs (one row per slice)
  comparison.png  measured (mean +- std) against reference (with --reference)
  analysis.json   settings, matching, ROI centroids

--reference: CSV (UTF-8, comma, semicolon or tab) with a header row and columns label,T1,T2
[s] ("T1 [ms]" converts); tubes are matched by label, by position (k-th tube <-> k-th row), by
value, or (auto) by label when the CSV's labels are the tubes' (with --roi: hold the ROI
labels), else by position when the counts agree, else by value.

Before the work: no report file may be a directory or an input (maps, --roi, --reference); a
report file of an earlier run that this run does not write (comparison.png) is removed.

Example:
  blochmap analyze maps.h5 --reference phantom-ref.csv -o report/
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blochmap.service import analysis, atomic, io
from blochmap.service.io import files, nifti
from blochmap.service.errors import InputError
from blochmap.service.io.files import NIFTI_SUFFIXES, suffix_of
from blochmap.service.io.foreign_maps import (SECONDS_LIMITS, check_seconds, read_any_maps,
                                              read_hdf5_labels)



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("maps", help="maps: HDF5 with /T1, /T2 (reconstruct/fit output, a truth "
                                     "file, other tools), T1.nii.gz or T1.cfl with T2 beside it")
    parser.add_argument("-o", "--output", required=True, metavar="REPORT_DIR",
                        help="report directory (created if needed)")
    parser.add_argument("--reference", help="CSV with columns label,T1,T2 [s], or a phantom's "
                                            "truth HDF5 (/T1, /T2, /label: each tube's values)")
    parser.add_argument("--match", choices=analysis.MATCHING, default="auto",
                        help="match tubes to references by label, position or value (default "
                             "auto: label when the CSV's labels are the tubes', docs/analysis.md)")
    parser.add_argument("--roi", help="manual ROIs: label image, 0 background, one whole number "
                                      "per tube (.npy, NIfTI .nii/.nii.gz as ITK-SNAP or "
                                      "Slicer write it, or HDF5 with /label)")
    parser.add_argument("--interior", action="store_true",
                        help="with --roi a truth file: its /interior tubes (pixels >= 1.5 px "
                             "from the tube's edge, as blochmap's accuracy figures use)")
    parser.add_argument("--units", choices=UNITS, default="auto",
                        help="T1/T2 of maps blochmap did not write: auto (seconds; refused when "
                             "they look like milliseconds), s (taken as seconds unchecked) or ms "
                             "(converted) (default auto)")
    group = parser.add_argument_group("automatic segmentation (docs/analysis.md)")
    group.add_argument("--t1-limits", nargs=2, type=float, metavar=("LOW", "HIGH"),
                       default=analysis.DEFAULT_T1_LIMITS,
                       help="T1 window [s] (default {} to {})".format(*analysis.DEFAULT_T1_LIMITS))
    group.add_argument("--t2-limits", nargs=2, type=float, metavar=("LOW", "HIGH"),
                       default=analysis.DEFAULT_T2_LIMITS,
                       help="T2 window [s] (default {} to {})".format(*analysis.DEFAULT_T2_LIMITS))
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


def read_roi(path: str, shape: tuple[int, ...], interior: bool = False) -> np.ndarray:
    """Manual ROIs: an integer label image (0 background) of the maps' shape, from a .npy
    array, a NIfTI label image (whole-number labels, read on map[iy, ix] as NIfTI maps are:
    x is NIfTI's first axis) or an HDF5 file's ``/label``; for a stack of slices also one
    (ny, nx) image used in every slice.  ``interior``: a truth file's ``/interior`` labels
    instead of ``/label``."""
    kind = ".npy" if suffix_of(Path(path), (".npy",)) else \
        "NIfTI" if suffix_of(Path(path), NIFTI_SUFFIXES) else None
    if kind is not None and interior:
        raise InputError(f"{path}: --interior takes a truth file's /interior; a {kind} ROI "
                         "image is used as it is")
    if kind == ".npy":
        labels = io.read_numpy(path, "a readable .npy array")
    elif kind == "NIfTI":
        labels = nifti.read_nifti_labels(path)
    else:
        labels = read_hdf5_labels(path, interior)
    labels = np.asarray(labels)
    shapes = {tuple(shape), tuple(shape[-2:])}
    if labels.dtype.kind not in "biu" or labels.shape not in shapes:
        expected = " or ".join(str(item) for item in sorted(shapes, key=len, reverse=True))
        raise InputError(f"{path}: ROIs must be a non-negative integer image of shape {expected}, "
                         f"got {labels.dtype} {labels.shape}")
    if interior and not labels.any():
        raise InputError(f"{path}: /interior is empty (no tube pixel lies 1.5 px inside its "
                         "tube at this image size); use its /label without --interior")
    if labels.min() < 0 or not labels.any():
        raise InputError(f"{path}: the ROI image has no positive labels")
    if labels.max() > MAX_LABEL:  # tubes are numbered 1 … n (2**62 wrapped or counted 0 tubes)
        raise InputError(f"{path}: the ROI image holds label {labels.max()}; tubes are numbered "
                         f"1 … n with n at most {MAX_LABEL}")
    return np.broadcast_to(labels, tuple(shape)).astype(np.int64)


MAX_LABEL = 65535
"""Largest tube label of a ROI image."""


REFERENCE_UNITS = {"s": 1.0, "ms": 1e-3}
"""Units a reference column may name in its header (``T1 [s]``, ``T2 (ms)``) → seconds."""
DELIMITERS = (",", ";", "\t")
"""Column separators of a reference CSV, told apart by the header line."""


def _reference_text(path: str) -> str:
    """The reference file as text: UTF-8 (a BOM, as Excel writes it, is dropped) or UTF-16
    with a BOM; anything else is one InputError line."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise InputError(f"{path}: cannot read the reference file ({error.strerror})") from None
    try:
        if data.startswith((b"\xff\xfe", b"\xfe\xff")):
            return data.decode("utf-16")
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise InputError(f"{path}: the reference file is not UTF-8 text (byte "
                         f"0x{data[error.start]:02x} at position {error.start}); save it as "
                         "CSV UTF-8") from None
    if "\x00" in text:
        raise InputError(f"{path}: the reference file is not a text CSV file (it holds NUL bytes)")
    return text


def _header_column(name: str, where: str) -> tuple[str, float]:
    """(column name, scale to seconds) of a header cell: ``T1``, ``T1 [s]``, ``t2 (ms)`` …"""
    name = name.strip().lower()
    unit = 1.0
    found = re.fullmatch(r"(.*?)\s*[\[(]\s*([^\])]*?)\s*[\])]", name)
    if found and found.group(1) in ("t1", "t2"):
        name = found.group(1)
        if found.group(2) not in REFERENCE_UNITS:
            raise InputError(f"{where}: the {name.upper()} column has unit {found.group(2)!r}; "
                             "give s or ms")
        unit = REFERENCE_UNITS[found.group(2)]
    return name, unit


def read_reference(path: str) -> list[analysis.Reference]:
    """References from a CSV with a header and columns label, T1, T2 [s] (any order/case; a
    unit ``[s]`` or ``[ms]`` after T1/T2 is honoured), separated by commas, semicolons or tabs
    (the header line decides; with semicolons or tabs a decimal comma is accepted); or from a
    phantom's truth HDF5 file (each tube's T1 and T2, :func:`_truth_references`)."""
    if Path(path).is_file() and files.is_hdf5(path):
        return _seconds_checked(path, _truth_references(path))
    lines = [line for line in _reference_text(path).splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: the reference file is empty; it needs a header label,T1,T2 "
                         "and one row per tube")
    first = lines[0]
    delimiter = next((mark for mark in DELIMITERS if mark in first), ",")
    reader = csv.reader(lines, delimiter=delimiter)
    columns = [_header_column(name, path) for name in next(reader, [])]
    header = [name for name, _ in columns]
    missing = [name for name in ("label", "t1", "t2") if name not in header]
    if missing:
        raise InputError(f"{path}: the header must name the columns label,T1,T2 (missing "
                         f"{', '.join(missing)}; header {first.strip()!r}, separated by "
                         "commas, semicolons or tabs)")
    positions = {name: header.index(name) for name in ("label", "t1", "t2")}
    scales = {name: columns[positions[name]][1] for name in ("t1", "t2")}
    references = [_reference_row(row, positions, scales, delimiter != ",", f"{path}: row {number}")
                  for number, row in enumerate(reader, start=2)]
    if not references:
        raise InputError(f"{path}: has no reference rows")
    labels = [reference.label for reference in references]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise InputError(f"{path}: label {repeated[0]} is given in more than one row; each "
                         "reference tube needs its own label")
    return _seconds_checked(path, references)


def _truth_references(path: str) -> list[analysis.Reference]:
    """Each tube's reference from a truth file, read as analyze reads maps (``read_any_maps``:
    /T1, /T2 with their ``units``, /label): the median of T1 and T2 over its label's pixels
    (one value each in a phantom of uniform tubes)."""
    truth = read_any_maps(path, "s")  # the references' own millisecond check follows
    label = truth["label"]
    if label is None:
        raise InputError(f"{path}: an HDF5 reference must be a truth with /T1, /T2 and /label; "
                         "it has no /label")
    tubes = [int(number) for number in np.unique(label) if number > 0]
    if not tubes:
        raise InputError(f"{path}: /label has no tube (no positive label)")
    return [analysis.Reference(number, float(np.median(truth["T1"][label == number])),
                               float(np.median(truth["T2"][label == number])))
            for number in tubes]


def _seconds_checked(path: str, references: list) -> list:
    """``references``, unless a T1 or T2 looks like milliseconds (InputError)."""
    for name in ("T1", "T2"):
        largest = max(getattr(reference, name.lower()) for reference in references)
        if largest > SECONDS_LIMITS[name]:
            raise InputError(f"{path}: a reference {name} of {largest:g} s looks like milliseconds "
                             f"(above {SECONDS_LIMITS[name]:g} s); give seconds")
    return references


def _reference_row(row: list[str], positions: dict, scales: dict, decimal_comma: bool,
                   where: str) -> analysis.Reference:
    if len(row) < len(positions) or len(row) <= max(positions.values()):
        raise InputError(f"{where}: expected columns label,T1,T2, got {','.join(row)!r}")

    def number(text: str) -> float:
        return float(text.replace(",", ".") if decimal_comma else text)

    try:
        label = int(row[positions["label"]])
        t1 = number(row[positions["t1"]]) * scales["t1"]
        t2 = number(row[positions["t2"]]) * scales["t2"]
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
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return "nan" if not math.isfinite(value) else f"{value:.6g}"


def write_table(path: Path, rows: list[dict], with_reference: bool, by_slice: bool = False) -> None:
    """tubes.csv: the contract's columns (with ``slice`` first for multi-slice maps)."""
    columns = ((analysis.SLICE_COLUMN,) if by_slice else ()) + analysis.TABLE_COLUMNS + \
        (analysis.REFERENCE_COLUMNS if with_reference else ())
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


ROW_HEIGHT, MAX_FIGURE_HEIGHT = 4.4, 60.0
"""Height of one slice's row in tubes.png, and of the whole figure (rows shrink) [inch]."""


def _stack(image: np.ndarray) -> np.ndarray:
    return image[None] if np.ndim(image) == 2 else np.asarray(image)


def write_roi_figure(path: Path, images: dict, labels: np.ndarray, tubes_per_slice: list[list],
                     slice_names: list | None = None) -> None:
    """T1 and T2 maps [s] with the ROI outlines and tube numbers, one row per slice."""
    pyplot = _pyplot()
    names = [name for name in ("T1", "T2") if np.isfinite(images[name]).any()] or ["T1"]
    stacks = {name: _stack(images[name]) for name in names}
    labels = _stack(labels)
    height = min(ROW_HEIGHT, MAX_FIGURE_HEIGHT / len(labels))
    figure, axes = pyplot.subplots(len(labels), len(names), figsize=(5.2 * len(names), height * len(labels)),
                                   squeeze=False)
    for column, name in enumerate(names):
        inside = stacks[name][labels > 0]
        high = np.nanpercentile(inside, 99) * 1.3 if inside.size else np.nanmax(stacks[name])
        for k, axis in enumerate(axes[:, column]):
            shown = axis.imshow(stacks[name][k], cmap="viridis", vmin=0, vmax=high, origin="upper")
            for tube in tubes_per_slice[k]:
                axis.contour(labels[k] == tube.label, levels=[0.5], colors="white", linewidths=0.8)
                axis.text(tube.centroid[1], tube.centroid[0], str(tube.label), color="red",
                          ha="center", va="center", fontsize=9, fontweight="bold")
            where = f"slice {slice_names[k]}: " if slice_names is not None else ""
            axis.set_title(f"{where}{name} [s] and ROIs")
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


@dataclass(frozen=True)
class Measurement:
    """The tubes of one image, or of a stack of slices."""

    tubes: list
    """The tubes of a 2D map; for a stack, each tube's pixels pooled over all slices."""
    per_slice: list[list] | None = None
    """The tubes of every slice of a stack (None for a 2D map)."""
    slice_names: list | None = None
    """The slices' names in tubes.csv: the acquisitions' slice indices, else 0 … n − 1."""


def measure(labels: np.ndarray, images: dict) -> Measurement:
    """Tube statistics of 2D maps, or of a stack per slice and pooled over all slices."""
    t1, t2 = images["T1"], images["T2"]
    if np.ndim(t1) == 2:
        return Measurement(analysis.measure_tubes(labels, t1, t2))
    names = list(images.get("slice_indices") or range(np.shape(t1)[0]))
    per_slice = [analysis.measure_tubes(labels[k], t1[k], t2[k]) for k in range(len(names))]
    return Measurement(analysis.measure_tubes(labels, t1, t2), per_slice, names)


def _summary(args, settings, measurement, matches, kind) -> dict:
    def entry(tube, name=None):
        found = {} if name is None else {"slice": name}
        return {**found, "label": tube.label, "pixels": tube.pixels, "centroid_row_col_px": tube.centroid,
                "reference_label": matches[tube.label].label if matches and tube.label in matches
                else None}

    if measurement.per_slice is None:
        tubes = [entry(tube) for tube in measurement.tubes]
    else:
        tubes = [entry(tube, name) for name, slice_tubes in zip(measurement.slice_names, measurement.per_slice)
                 for tube in slice_tubes] + [entry(tube, analysis.ALL_SLICES) for tube in measurement.tubes]
    return {
        "maps": str(args.maps), "maps_kind": kind, "roi": args.roi,
        "roi_dataset": ("interior" if args.interior else "label") if args.roi else None,
        "reference": args.reference,
        "match": args.match, "settings": None if args.roi else {
            "t1_limits_s": settings.t1_limits, "t2_limits_s": settings.t2_limits,
            "m0_fraction": settings.m0_fraction, "size_fractions": settings.size_fractions,
            "closing_px": settings.closing, "erosion_px": settings.erosion,
            "erosion_shape": settings.erosion_shape},
        "slices": measurement.slice_names,
        "tubes": tubes,
    }


# --- the command -----------------------------------------------------------------------------


def _passing_pixels(images: dict, settings) -> int:
    """Pixels passing the threshold step, summed over the slices."""
    t1, t2 = _stack(images["T1"]), _stack(images["T2"])
    m0 = None if images["M0"] is None else _stack(images["M0"])
    return sum(int(analysis.threshold_mask(t1[k], t2[k], settings, None if m0 is None else m0[k]).sum())
               for k in range(len(t1)))


def _segment(images: dict, settings) -> np.ndarray:
    segment = analysis.segment_tubes if images["T1"].ndim == 2 else analysis.segment_slices
    return segment(images["T1"], images["T2"], images["M0"], settings)


def _milliseconds_found(images: dict, settings) -> tuple[str, ...]:
    """The maps ("T1", "T2" or both) with which the segmentation finds tubes once their
    window is taken in milliseconds (empty if none): those maps are in milliseconds."""
    if images["kind"] == "maps":  # blochmap's own maps are seconds
        return ()
    for names in (("T1",), ("T2",), ("T1", "T2")):
        scaled = {f"{name.lower()}_limits": tuple(1000 * limit for limit in
                                                  getattr(settings, f"{name.lower()}_limits"))
                  for name in names}
        try:
            if _segment(images, dataclasses.replace(settings, **scaled)).any():
                return names
        except InputError:
            continue
    return ()


def _note_tubes_without_interior(path: str, interior: np.ndarray) -> None:
    """A note naming the tubes of the truth's /label that its /interior lacks (small tubes at a
    small image size: none of their pixels lies 1.5 px inside the edge), which --interior
    leaves out of the report."""
    everything = read_hdf5_labels(path)
    missing = sorted(set(np.unique(everything[everything > 0]).tolist())
                     - set(np.unique(interior).tolist()))
    if missing:
        names = ", ".join(map(str, missing))
        print(f"note: {path}: tube{'s' if len(missing) > 1 else ''} {names} "
              f"{'have' if len(missing) > 1 else 'has'} no /interior pixel (none lies 1.5 px "
              "inside the tube at this image size) and "
              f"{'are' if len(missing) > 1 else 'is'} not analysed; without --interior its "
              "/label counts every tube", file=sys.stderr)


def find_tubes(args, images: dict, settings) -> np.ndarray:
    """Label image of the tubes (a stack for multi-slice maps): manual ROIs or the automatic
    segmentation."""
    if args.roi:
        labels = read_roi(args.roi, images["T1"].shape, args.interior)
        if args.interior:
            _note_tubes_without_interior(args.roi, labels)
        return labels
    if not analysis.measured(images["T1"]):  # else every pixel 'passes' the skipped T1 window
        raise InputError(f"{args.maps}: the T1 map has no finite value (NaN or infinite "
                         "everywhere): no tubes to find")
    try:
        labels = _segment(images, settings)
    except InputError as error:
        raise InputError(f"{args.maps}: {error}") from None
    if not labels.any():
        in_milliseconds = _milliseconds_found(images, settings) if args.units == "auto" else ()
        if in_milliseconds:
            names = " and ".join(in_milliseconds)
            raise InputError(f"{args.maps}: the {names} values look like milliseconds: no tubes "
                             f"lie within the {names} window in seconds, but tubes are found when "
                             "it is taken in milliseconds; give seconds or --units ms")
        smallest, largest = analysis.size_range(images["T1"].shape[-2:], settings)
        has_t2 = analysis.measured(images["T2"])
        has_m0 = images["M0"] is not None and settings.m0_fraction > 0
        windows = [f"T1 {settings.t1_limits[0]:g}-{settings.t1_limits[1]:g} s"] + \
            ([f"T2 {settings.t2_limits[0]:g}-{settings.t2_limits[1]:g} s"] if has_t2 else []) + \
            ([f"|M0| >= {settings.m0_fraction:g} x p99"] if has_m0 else [])
        alone = "" if has_t2 or has_m0 else \
            "; with T1 alone (no T2, no M0 beside it) the tubes are hard to tell from the background"
        raise InputError(
            f"{args.maps}: no tubes found ({_passing_pixels(images, settings)} pixels pass "
            f"{', '.join(windows)}; particles of {smallest:.0f}-{largest:.0f} px{alone}); adjust "
            "the limits (--t1-limits, --t2-limits, --m0-fraction, --size-fractions) or give --roi")
    return labels


def check_tube_seconds(images: dict, labels: np.ndarray, source: str, where: str) -> None:
    """InputError when the tubes' T1 or T2 of maps of another tool look like milliseconds
    (their median over all tube pixels exceeds :data:`SECONDS_LIMITS`), whatever the
    background holds."""
    if images["kind"] == "maps":
        return
    inside = np.asarray(labels) > 0
    for name in ("T1", "T2"):
        check_seconds(np.asarray(images[name])[inside], name,
                      f"{source}: the {name} values {where}")


UNITS = ("auto", "s", "ms")
"""--units: how the T1/T2 of another tool's maps are taken (blochmap's own are seconds)."""
REPORT_FILES = ("tubes.csv", "tubes.png", "comparison.png", "analysis.json")
"""Every file analyze writes into REPORT_DIR (comparison.png only with --reference)."""


def report_names(with_reference: bool) -> tuple[str, ...]:
    """The report files this run writes."""
    return tuple(name for name in REPORT_FILES if with_reference or name != "comparison.png")


def check_report(report: Path, names: tuple[str, ...], inputs: list) -> None:
    """Before the work: InputError unless REPORT_DIR is (or can become) a directory in which
    none of the report files `names` is a directory or one of the `inputs` (maps and their
    companions, --roi, --reference), which writing the report would replace."""
    if report.exists() and not report.is_dir():
        raise InputError(f"{report}: the report directory (-o) is a file")
    if report.is_dir():
        files.check_outputs({f"the report file {name}": report / name for name in names}, inputs)


def stale_report_files(report: Path, names: tuple[str, ...]) -> list[Path]:
    """Report files that an earlier analyze run left in `report` (its analysis.json is there)
    and this run, writing `names`, does not write: they would describe other data."""
    try:
        earlier = json.loads((report / "analysis.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    if not (isinstance(earlier, dict) and "maps_kind" in earlier and "tubes" in earlier):
        return []  # not written by analyze: leave the directory's files alone
    written = earlier.get("files", REPORT_FILES)  # the files it lists (older reports: all)
    return [report / name for name in REPORT_FILES
            if name in written and name not in names and (report / name).is_file()]


def run(args) -> int:
    if args.interior and not args.roi:  # it would fall back to the segmentation unseen
        raise InputError("--interior takes the /interior ROIs of the --roi truth file; give "
                         "--roi TRUTH.h5 with it")
    settings = settings_from_args(args)
    references = read_reference(args.reference) if args.reference else None
    images = read_any_maps(args.maps, args.units)
    report, names = Path(args.output), report_names(references is not None)
    check_report(report, names, [args.maps, *images["sources"], args.roi, args.reference])
    labels = find_tubes(args, images, settings)
    if args.units == "auto":
        check_tube_seconds(images, labels, args.maps,
                           f"in the ROIs of {args.roi}" if args.roi else "of the tubes")
    measurement = measure(labels, images)
    tubes = measurement.tubes
    method = analysis.matching_method(tubes, references, args.match, bool(args.roi)) \
        if references else None
    matches = analysis.match_references(tubes, references, method) if references else None
    by_slice = measurement.per_slice is not None
    rows = (analysis.slice_table(measurement.per_slice, tubes, measurement.slice_names, matches)
            if by_slice else analysis.tube_table(tubes, matches))
    try:
        report.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{report}: cannot create the report directory ({error.strerror})") from None
    stale = stale_report_files(report, names)  # read before this run's analysis.json replaces it
    write_table(report / "tubes.csv", rows, references is not None, by_slice)
    write_roi_figure(report / "tubes.png", images, labels, measurement.per_slice or [tubes],
                     measurement.slice_names)
    if references is not None:
        write_comparison_figure(report / "comparison.png", analysis.tube_table(tubes, matches))
    summary = _summary(args, settings, measurement, matches, images["kind"])
    summary.update(matched_by=method, files=list(names))
    with atomic.replacing(report / "analysis.json") as temporary, open(temporary, "w") as file:
        json.dump(summary, file, indent=2)
    for path in stale:  # once the new report is complete: a failed run leaves the old one whole
        path.unlink(missing_ok=True)
        print(f"removed {path}: a report file of an earlier run, not of this one", file=sys.stderr)
    if method is not None:
        print(f"references matched by {method}", file=sys.stderr)
    in_rows = [*(tube for tubes_of in measurement.per_slice for tube in tubes_of), *tubes] \
        if by_slice else tubes  # the tubes in the order of the rows
    _log(rows, references is not None, [tube.outside for tube in in_rows])
    slices = f" in {len(measurement.slice_names)} slices" if by_slice else ""
    print(f"wrote {report / 'tubes.csv'} ({len(tubes)} tubes{slices})", file=sys.stderr)
    return 0


def _log(rows: list[dict], with_reference: bool, outside: list[int]) -> None:
    """One line per tube; a time without a value (T2 of IR-FLASH maps, which hold none) is
    'NaN' and its error '—' (tubes.csv keeps NaN); ``outside`` the rows' pixels outside the
    maps' support (T1 = 0), said when some of a tube's are."""
    for row, zeros in zip(rows, outside):
        where = f"slice {row[analysis.SLICE_COLUMN]}, " if analysis.SLICE_COLUMN in row else ""
        times = [f"{name} {row[name + '_mean']:.4g}"
                 + (f"({row[name + '_std']:.2g})" if math.isfinite(row[name + "_std"]) else "")
                 + " s" if math.isfinite(row[name + "_mean"]) else f"{name} NaN"
                 for name in ("T1", "T2")]  # one pixel: no spread to show
        line = f"{where}tube {row['label']}: {row['pixels']} px, {', '.join(times)}"
        if with_reference:
            errors = [f"{100 * row[name + '_rel_error']:+.1f}%"
                      if math.isfinite(row[name + "_rel_error"]) else "—" for name in ("T1", "T2")]
            line += f"; vs ref {' / '.join(errors)}"
        if row["T1_mean"] == 0:  # every pixel 0: the reconstruction left the tube out
            line += (" (outside the maps' support, where T1 = T2 = 0: see docs/reconstruction.md, "
                     "\"Support\")")
        elif zeros:  # some pixels 0: its mean is pulled down
            line += (f" ({zeros} of its {row['pixels']} px lie outside the "
                     "maps' support, where T1 = T2 = 0, so its mean is biased: see "
                     "docs/reconstruction.md, \"Support\")")
        print(line, file=sys.stderr)
