"""Tube analysis of T1/T2 maps: segmentation, per-tube statistics, matching to references.

The thesis's pipeline (chapter "Creation of T1-T2 Phantom": Thresholding of Parameter Maps,
Labeling and Filtering of Masks, Quantification of the Tubes; "Results for Phantom
Measurement": closing 2×2, erosion 3×3):

1. threshold: a pixel is tube if T1 and T2 lie within their limits (a map that is NaN everywhere,
   e.g. T2 of an IR-SE fit, is not used) and |M0| reaches a fraction of its 99th percentile
   among the pixels within the T1/T2 windows (the
   thesis's measured background was noise outside the T1/T2 windows; a regularised
   reconstruction instead fills signal-free pixels with smooth, plausible T1/T2 that bridge the
   tubes, so the signal decides what is background);
2. label the connected particles (4-connectivity) and keep those whose size lies within a range
   given as fractions of the image area (the thesis's 100…700 px belong to 256² images);
3. per particle, a morphological closing (fills holes from ringing) and an erosion (removes the
   edge pixels with partial volume), each on the particle alone so that neighbouring tubes never
   merge;
4. number the tubes row by row from the top left (reading order of their centroids);
5. per tube: pixels, mean and standard deviation (N − 1) of T1 and T2 [s].

Manual ROIs (an integer label image) replace steps 1–4. Tubes are matched to reference values
by label (tube n ↔ the reference labelled n), by position (k-th tube ↔ k-th reference) or by
value (assignment minimising the squared log ratios of T1 and T2). Pure computation; file
handling lives in ``service.analyze_command``.

Multi-slice maps (n_slices, ny, nx): every slice is segmented alone, then the tubes are numbered
consistently through the stack (a tube is a connected region of the union of all slices' ROIs,
numbered in reading order), measured per slice and pooled over all slices (the thesis reports
values averaged over all slices).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from blochmap.service.errors import InputError

DEFAULT_T1_LIMITS = (0.5, 2.0)
"""T1 window [s] of the thesis's tube analysis of reconstructed maps (table
tab::tresholding_para_real_data, whose T1/T2 rows are printed swapped)."""
DEFAULT_T2_LIMITS = (0.005, 0.5)
"""T2 window [s] of the same table."""
DEFAULT_SIZE_FRACTIONS = (0.0015, 0.05)
"""Particle sizes kept, as fractions of the image area [1]: the thesis's lower bound 100 px of
256² images; the upper bound admits tubes 2.3× wider than the thesis's (blochmap's phantom tubes
fill 2.4 % of the image) but not a phantom's background medium."""
DEFAULT_M0_FRACTION = 0.3
"""Tube pixels have |M0| ≥ this fraction of the 99th percentile of |M0| [1]; 0 disables."""
MIN_PARTICLE_PIXELS = 3
"""Smallest particle kept in any image [px], against single-pixel noise in small images."""
DEFAULT_CLOSING = 2
"""Edge of the square closing kernel [px] (thesis: 2×2); 1 disables."""
DEFAULT_EROSION = 3
"""Edge of the erosion kernel [px] (thesis: 3×3); 1 disables."""
MAX_KERNEL = 64
"""Largest closing or erosion kernel [px] (300 on a 24² map ran out of memory)."""
EROSION_SHAPES = ("cross", "square")
"""Erosion kernels: ``cross`` (4-neighbours) removes the pixels touching the background across
an edge; ``square`` (the thesis's full 3×3) also those touching it at a corner, which leaves a
single pixel of a 5-px-wide tube."""
ALL_SLICES = "all"
"""The ``slice`` entry of a tube's statistics pooled over all slices."""
MATCHING = ("auto", "label", "position", "value")
"""Reference matching: by label, by position, by value, or ``auto`` (:func:`matching_method`)."""


@dataclass(frozen=True, kw_only=True)
class SegmentationSettings:
    """Parameters of the automatic tube segmentation; validated on construction (InputError)."""

    t1_limits: tuple[float, float] = DEFAULT_T1_LIMITS
    """Lower and upper T1 of tube pixels [s]."""
    t2_limits: tuple[float, float] = DEFAULT_T2_LIMITS
    """Lower and upper T2 of tube pixels [s]."""
    m0_fraction: float = DEFAULT_M0_FRACTION
    """Smallest |M0| of tube pixels relative to the 99th percentile of |M0| [1]; 0 disables."""
    size_fractions: tuple[float, float] = DEFAULT_SIZE_FRACTIONS
    """Smallest and largest particle as fractions of the image area [1]."""
    closing: int = DEFAULT_CLOSING
    """Closing kernel edge [px]."""
    erosion: int = DEFAULT_EROSION
    """Erosion kernel edge [px]."""
    erosion_shape: str = "cross"
    """One of :data:`EROSION_SHAPES`."""

    def __post_init__(self):
        for name in ("t1_limits", "t2_limits", "size_fractions"):
            low, high = (float(value) for value in getattr(self, name))
            if not (math.isfinite(low) and math.isfinite(high) and 0 <= low < high):
                raise InputError(f"{name.replace('_', ' ')} must be two numbers 0 <= low < high, "
                                 f"got {getattr(self, name)!r}")
            object.__setattr__(self, name, (low, high))
        for name in ("closing", "erosion"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise InputError(f"the {name} kernel must be a whole number of pixels >= 1, "
                                 f"got {getattr(self, name)!r}")
            if getattr(self, name) > MAX_KERNEL:
                raise InputError(f"the {name} kernel must be at most {MAX_KERNEL} pixels (a "
                                 f"tube's edge, not the image's), got {getattr(self, name)!r}")
        if not 0 <= self.m0_fraction < 1:
            raise InputError(f"the M0 fraction must lie in [0, 1), got {self.m0_fraction!r}")
        if self.erosion_shape not in EROSION_SHAPES:
            raise InputError(f"unknown erosion shape {self.erosion_shape!r} "
                             f"(known: {', '.join(EROSION_SHAPES)})")


@dataclass(frozen=True)
class Tube:
    """Statistics of one tube (ROI); times in seconds (NaN where a map is missing)."""

    label: int
    pixels: int
    t1_mean: float
    t1_std: float
    t2_mean: float
    t2_std: float
    centroid: tuple[float, float]
    """(row, column) [px]."""
    outside: int = 0
    """Pixels where T1 is 0: outside the maps' support (a reconstruction writes 0 there)."""


@dataclass(frozen=True)
class Reference:
    """Reference (gold-standard) values of one tube [s]."""

    label: int
    t1: float
    t2: float


# --- segmentation ------------------------------------------------------------------------------


def measured(image: np.ndarray) -> bool:
    """A map is used unless it is NaN everywhere (not measured)."""
    return bool(np.isfinite(image).any())


def threshold_mask(t1: np.ndarray, t2: np.ndarray, settings: SegmentationSettings,
                   m0: np.ndarray | None = None) -> np.ndarray:
    """Pixels whose T1 and T2 [s] lie within the limits (inclusive) and whose |M0| reaches
    ``m0_fraction`` of the 99th percentile of |M0| over those pixels (fits that failed in empty
    pixels cannot set the level); missing (all-NaN) maps are skipped."""
    mask = np.ones(np.shape(t1), bool)
    for image, (low, high) in ((t1, settings.t1_limits), (t2, settings.t2_limits)):
        if measured(image):
            with np.errstate(invalid="ignore"):
                mask &= (image >= low) & (image <= high)
    if m0 is not None and settings.m0_fraction > 0 and mask.any():
        magnitude = np.nan_to_num(np.abs(np.asarray(m0)))
        level = np.percentile(magnitude[mask], 99)
        if level > 0:
            mask &= magnitude >= settings.m0_fraction * level
    return mask


def _kernel(size: int, shape: str = "square") -> np.ndarray:
    if shape == "cross" and size == 3:
        return ndimage.generate_binary_structure(2, 1)
    return np.ones((size, size), bool)


def _shaped_particle(particle: np.ndarray, settings: SegmentationSettings) -> tuple[np.ndarray, int]:
    """(eroded ROI, size after closing) of one particle's boolean mask (padded crop)."""
    closed = particle
    if settings.closing > 1:
        closed = ndimage.binary_closing(particle, _kernel(settings.closing)) | particle
    eroded = closed
    if settings.erosion > 1:
        eroded = ndimage.binary_erosion(closed, _kernel(settings.erosion, settings.erosion_shape))
    return eroded, int(closed.sum())


def size_range(image_shape: tuple[int, int], settings: SegmentationSettings) -> tuple[float, float]:
    """Particle sizes [px] kept in an image of `image_shape`."""
    area = float(np.prod(image_shape))
    low, high = settings.size_fractions
    return max(MIN_PARTICLE_PIXELS, low * area), high * area


def segment_tubes(t1: np.ndarray, t2: np.ndarray, m0: np.ndarray | None = None,
                  settings: SegmentationSettings = SegmentationSettings()) -> np.ndarray:
    """Tube label image (int32, 0 background, 1… in reading order) from T1/T2 maps [s] (and
    M0, which may be complex)."""
    particles, _ = ndimage.label(threshold_mask(t1, t2, settings, m0))
    smallest, largest = size_range(np.shape(t1), settings)
    pad = settings.closing + settings.erosion
    rois = np.zeros(np.shape(t1), np.int32)
    for number, box in enumerate(ndimage.find_objects(particles), start=1):
        crop = np.pad(particles[box] == number, pad)
        roi, size = _shaped_particle(crop, settings)
        if smallest <= size <= largest:
            rows, columns = np.nonzero(roi)
            rois[rows - pad + box[0].start, columns - pad + box[1].start] = number
    return reading_order(rois)


def reading_order(labels: np.ndarray) -> np.ndarray:
    """Relabel ROIs 1…n row by row from the top left: centroids sorted by row, a new row
    starting where the row coordinate jumps by more than the typical ROI radius."""
    present = np.unique(labels[labels > 0])
    if present.size == 0:
        return np.zeros_like(labels)
    rows, columns = np.array(ndimage.center_of_mass(labels > 0, labels, present)).T
    radius = math.sqrt(np.median(ndimage.sum_labels(labels > 0, labels, present)) / math.pi)
    by_row = np.argsort(rows, kind="stable")
    row_of = np.empty(present.size, int)
    row_number, row_start = 0, rows[by_row[0]]
    for position in by_row:  # a loop over tubes, not pixels
        if rows[position] - row_start > radius:
            row_number, row_start = row_number + 1, rows[position]
        row_of[position] = row_number
    order = np.lexsort((columns, row_of))
    lookup = np.zeros(int(labels.max()) + 1, labels.dtype)
    lookup[present[order]] = np.arange(1, present.size + 1)
    return lookup[labels]


def link_slices(labels: np.ndarray) -> np.ndarray:
    """Number the tubes of per-slice label images (n_slices, ny, nx) consistently through the
    stack: a tube is a 4-connected region of the union of all slices' ROIs, numbered in reading
    order, and every ROI takes its region's number (a tube missing in a slice leaves a gap).
    InputError if one region holds two ROIs of the same slice (tubes that shift into a
    neighbour's place from slice to slice)."""
    labels = np.asarray(labels)
    regions = reading_order(ndimage.label(labels.any(axis=0))[0])
    linked = np.where(labels > 0, regions[None], 0).astype(np.int32)
    for index, (own, common) in enumerate(zip(labels, linked)):  # a loop over slices
        pairs = np.unique(np.stack([own[own > 0], common[own > 0]]), axis=1)
        if np.unique(pairs[1]).size != pairs.shape[1]:
            raise InputError(f"tubes of slice {index} overlap each other's place in other slices, "
                             "so they cannot be numbered through the stack; give --roi")
    return linked


def segment_slices(t1: np.ndarray, t2: np.ndarray, m0: np.ndarray | None = None,
                   settings: SegmentationSettings = SegmentationSettings()) -> np.ndarray:
    """Tube labels (n_slices, ny, nx) of a stack of maps: :func:`segment_tubes` per slice,
    numbered through the stack by :func:`link_slices`."""
    per_slice = [segment_tubes(t1[k], t2[k], None if m0 is None else m0[k], settings)
                 for k in range(np.shape(t1)[0])]
    return link_slices(np.stack(per_slice))


# --- statistics ------------------------------------------------------------------------------


def _mean_and_std(image: np.ndarray, labels: np.ndarray, present: np.ndarray):
    """Per-label mean and standard deviation (N − 1; NaN for one pixel) of `image`."""
    if not measured(image):
        nan = np.full(present.size, np.nan)
        return nan, nan
    values = np.asarray(image, float)
    counts = ndimage.sum_labels(np.ones_like(values), labels, present)
    with np.errstate(invalid="ignore", divide="ignore"):  # scipy divides by absent labels' 0
        mean = ndimage.mean(values, labels, present)
        population = ndimage.variance(values, labels, present)
        std = np.sqrt(np.where(counts > 1, population * counts / (counts - 1), np.nan))
    return mean, std


def measure_tubes(labels: np.ndarray, t1: np.ndarray, t2: np.ndarray) -> list[Tube]:
    """Per ROI of `labels` (0 background): pixels, mean and std of T1 and T2 [s] (thesis sec.
    "Quantification of the Tubes"). Stacks (n_slices, ny, nx) pool each label's pixels of all
    slices; the centroid is then the (row, column) mean over them."""
    labels = np.asarray(labels)
    present = np.unique(labels[labels > 0])
    if present.size == 0:
        return []
    t1_mean, t1_std = _mean_and_std(np.asarray(t1), labels, present)
    t2_mean, t2_std = _mean_and_std(np.asarray(t2), labels, present)
    pixels = ndimage.sum_labels(np.ones(labels.shape), labels, present)
    centroids = ndimage.center_of_mass(np.ones(labels.shape), labels, present)
    outside = (ndimage.sum_labels(np.asarray(t1) == 0, labels, present) if measured(t1)
               else np.zeros(present.size))
    return [Tube(int(label), int(n), float(a), float(b), float(c), float(d),
                 (float(centroid[-2]), float(centroid[-1])), int(zeros))
            for label, n, a, b, c, d, centroid, zeros in zip(present, pixels, t1_mean, t1_std,
                                                             t2_mean, t2_std, centroids, outside)]


# --- references ------------------------------------------------------------------------------


def matching_method(tubes: list[Tube], references: list[Reference], method: str = "auto",
                    manual: bool = False) -> str:
    """The matching `method` resolves to: ``auto`` is ``label`` when the references' labels are
    the tubes' labels (with `manual` ROIs, whose labels the user chose: when they contain every
    tube's label), else ``position`` when there are as many tubes as references, else ``value``."""
    if method not in MATCHING:
        raise InputError(f"unknown matching {method!r} (known: {', '.join(MATCHING)})")
    if method != "auto":
        return method
    tube_labels = {tube.label for tube in tubes}
    reference_labels = {reference.label for reference in references}
    if manual and tube_labels <= reference_labels:
        return "label"
    if tube_labels == reference_labels:
        in_order = [reference.label for reference in references] == sorted(tube_labels)
        if in_order or len(tubes) != len(references):
            return "label"
        raise InputError("the reference labels are the tubes' labels, but the rows are in "
                         "another order: give --match label (pair by label) or --match "
                         "position (the k-th row with the k-th tube)")
    return "position" if len(tubes) == len(references) else "value"


def match_references(tubes: list[Tube], references: list[Reference],
                     method: str = "auto", manual: bool = False) -> dict[int, Reference]:
    """Tube label → its reference. ``label``: the reference of the same label (a tube without
    one is unmatched); ``position``: k-th tube (by label) ↔ k-th reference; ``value``: the
    assignment minimising Σ ln²(T1/T1_ref) + ln²(T2/T2_ref) over the measured maps; ``auto``:
    :func:`matching_method`. Reference labels must be unique (InputError)."""
    method = matching_method(tubes, references, method, manual)
    labels = [reference.label for reference in references]
    if len(set(labels)) != len(labels):
        repeated = sorted({label for label in labels if labels.count(label) > 1})
        raise InputError(f"reference label {repeated[0]} is given more than once")
    if method == "label":
        by_label = {reference.label: reference for reference in references}
        matched = {tube.label: by_label[tube.label] for tube in tubes if tube.label in by_label}
        if not matched:
            raise InputError(f"--match label: no reference label ({', '.join(map(str, sorted(by_label)))}) "
                             f"is a tube's label ({', '.join(str(tube.label) for tube in tubes)})")
        return matched
    if method == "position":
        return {tube.label: reference for tube, reference in zip(tubes, references)}
    cost = np.zeros((len(tubes), len(references)))
    for measured, wanted in (("t1_mean", "t1"), ("t2_mean", "t2")):
        values = np.array([getattr(tube, measured) for tube in tubes])
        targets = np.array([getattr(reference, wanted) for reference in references])
        if np.all(np.isfinite(values)) and np.all(targets > 0):
            with np.errstate(divide="ignore", invalid="ignore"):
                cost += np.nan_to_num(np.log(values[:, None] / targets[None, :]) ** 2, nan=1e6)
    rows, columns = linear_sum_assignment(cost)
    return {tubes[row].label: references[column] for row, column in zip(rows, columns)}


TABLE_COLUMNS = ("label", "pixels", "T1_mean", "T1_std", "T2_mean", "T2_std")
"""Columns of tubes.csv (the contract)."""
SLICE_COLUMN = "slice"
"""First column of tubes.csv for multi-slice maps: the slice, or :data:`ALL_SLICES`."""
REFERENCE_COLUMNS = ("T1_ref", "T2_ref", "T1_rel_error", "T2_rel_error")
"""Columns added when references are given."""


def tube_table(tubes: list[Tube], matches: dict[int, Reference] | None = None) -> list[dict]:
    """Rows of tubes.csv; relative error = (mean − reference)/reference, NaN without a match."""
    rows = []
    for tube in tubes:
        row = {"label": tube.label, "pixels": tube.pixels, "T1_mean": tube.t1_mean,
               "T1_std": tube.t1_std, "T2_mean": tube.t2_mean, "T2_std": tube.t2_std}
        if matches is not None:
            reference = matches.get(tube.label)
            t1_ref, t2_ref = (reference.t1, reference.t2) if reference else (math.nan, math.nan)
            row.update(T1_ref=t1_ref, T2_ref=t2_ref,
                       T1_rel_error=relative_error(tube.t1_mean, t1_ref),
                       T2_rel_error=relative_error(tube.t2_mean, t2_ref))
        rows.append(row)
    return rows


def relative_error(value: float, reference: float) -> float:
    """(value − reference)/reference, NaN if the reference is missing or zero."""
    if not (math.isfinite(reference) and reference != 0):
        return math.nan
    return (value - reference) / reference


def slice_table(per_slice: list[list[Tube]], pooled: list[Tube], slice_names: list,
                matches: dict[int, Reference] | None = None) -> list[dict]:
    """Rows of a multi-slice tubes.csv: the tubes of every slice (``slice`` = its name), then
    those pooled over all slices (``slice`` = :data:`ALL_SLICES`); each row as in
    :func:`tube_table`, with ``slice`` first."""
    rows = []
    for name, tubes in [*zip(slice_names, per_slice), (ALL_SLICES, pooled)]:
        rows += [{SLICE_COLUMN: name, **row} for row in tube_table(tubes, matches)]
    return rows
