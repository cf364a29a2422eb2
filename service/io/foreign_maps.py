"""T1/T2/M0 maps of any origin for the tube analysis: blochmap maps, plain HDF5, NIfTI, BART.

:func:`read_any_maps` picks the reader by the file name and content (docs/formats.md, "Maps
that analyze reads"):

* ``*.nii``, ``*.nii.gz``: NIfTI maps (:mod:`blochmap.service.io.nifti`); the path names the T1 map,
  ``T1.nii.gz`` or ``<stem>_T1.nii.gz``, and T2 and M0 (both optional: a missing T2 is NaN, as
  blochmap's own IR-FLASH maps have none) lie beside it, named by replacing that ``T1`` with
  ``T2`` / ``M0`` (``t1`` with ``t2`` / ``m0``);
* ``*.cfl``, ``*.hdr`` (or a base with ``<base>.hdr`` beside it): BART arrays, named as the NIfTI
  files (``T1.cfl/.hdr``, ``<stem>_T1.cfl/.hdr`` …), dimensions (x, y, 1, …) with optional slices
  in BART's SLICE_DIM 13; T1 and T2 must be real (imaginary part ≤ 1e-6 of the largest value);
* HDF5 with ``format = "blochmap-maps"``: :func:`blochmap.service.io.maps.read_maps`;
* any other HDF5 file with ``/T1`` and ``/T2`` datasets (and optional ``/M0``, ``/label``), such as
  the phantom truths or another tool's maps; a dataset attribute ``units`` of ``s`` or ``ms``
  is honoured, without one the values are seconds.

All return our layout, ``map[iy, ix]`` of shape (ny, nx) for one slice, (n_slices, ny, nx) for
several (a stack of one slice becomes (ny, nx)); times in seconds.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files, nifti
from blochmap.service.io.files import CFL_SUFFIXES, NIFTI_SUFFIXES, suffix_of
from blochmap.service.io.bart import is_cfl, read_cfl
from blochmap.service.io.maps import MAPS_FORMAT, read_maps
from blochmap.service.units import SECONDS_LIMITS

MAP_NAMES = ("T1", "T2", "M0")
"""The maps analyze reads; T1 and T2 are required, M0 optional."""
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "": 1.0}
"""Scale to seconds of a foreign HDF5 dataset's ``units`` attribute ("" = none: seconds)."""

AFFINE_TOLERANCE = 1e-3
"""NIfTI companions must share T1's affine to this fraction of T1's smallest voxel edge."""
BART_DIMS, BART_SLICE_DIM, BART_COEFF_DIM = 16, 13, 6
"""BART's number of dimensions, SLICE_DIM and COEFF_DIM (``misc/mri.h``; `bart moba` puts its
parameters along COEFF_DIM)."""
LABEL_NAMES = ("label", "roi")
"""HDF5 datasets that hold an integer tube-label image (0 background)."""
ACCEPTED = ("HDF5 maps (/T1, /T2 [s], optional /M0), NIfTI maps (T1.nii.gz or <stem>_T1.nii.gz "
            "with T2 beside it) or BART maps (T1.cfl/.hdr or <stem>_T1.cfl/.hdr with T2 beside it)")


def read_any_maps(path: str | os.PathLike, units: str = "auto") -> dict[str, Any]:
    """Maps for the tube analysis: ``{"T1", "T2": [s], "M0": array or None, "label": int array
    or None, "kind": "maps" | "truth" | "hdf5" | "nifti" | "cfl", "slice_indices": tuple or
    None, "sources": paths}``; all images share one shape, (ny, nx) or (n_slices, ny, nx).
    ``slice_indices`` are the acquisitions' slice numbers when a blochmap maps file records
    them; ``sources`` are the files read (the T1 path and its companions).  ``units``: "auto"
    refuses another tool's T1 map whose median looks like milliseconds, "s" takes the values as
    seconds unchecked, "ms" converts another tool's T1 and T2 from milliseconds."""
    path = Path(path)
    if path.is_dir():  # e.g. reconstruct's --nifti directory
        inside = [name for name in ("T1.nii.gz", "T1.nii", "T1.cfl", "maps.h5")
                  if (path / name).is_file()]
        raise InputError(f"{path}: is a directory; give the maps file"
                         + (f" or the T1 map in it ({path / inside[0]})" if inside else
                            ", or a T1 map (T1.nii.gz, T1.cfl)"))
    if suffix_of(path, NIFTI_SUFFIXES):
        images, kind = _companion_maps(path, NIFTI_SUFFIXES, _read_nifti_map), "nifti"
    elif is_cfl(path):
        images, kind = _companion_maps(path, CFL_SUFFIXES, _read_bart_map), "cfl"
    else:
        images, kind = _hdf5_maps(path)
    sources = images.pop("sources", (path,))
    images = _checked(images, path)
    if kind == "maps" and units == "ms":  # it had been ignored without a word
        raise InputError(f"{path}: --units ms is for maps blochmap did not write; a blochmap "
                         f"maps file stores T1 and T2 in seconds")
    if kind != "maps" and units == "ms":
        images = {**images, "T1": images["T1"] / 1000.0, "T2": images["T2"] / 1000.0}
    elif kind != "maps" and units == "auto":  # T2 only over the tubes: a background may pass 10 s
        check_seconds(images["T1"], "T1", f"{path}: T1 values")
    return {**images, "kind": kind, "sources": sources}


# --- HDF5 --------------------------------------------------------------------------------------


def _hdf5_maps(path: Path) -> tuple[dict[str, Any], str]:
    files.existing_file(path)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: is not a maps file; analyze reads {ACCEPTED}")
    with files.open_hdf5(path) as file:
        found = files.format_of(file)
        if found != MAPS_FORMAT:
            return _plain_hdf5_maps(path, file, found)
    maps = read_maps(path)
    indices = maps["attrs"].get("slice_indices")
    t2 = maps.get("T2", np.full(np.shape(maps["T1"]), np.nan))  # not estimated (IR-FLASH): NaN
    return {"T1": maps["T1"], "T2": t2, "M0": maps["M0"], "label": _first_label(maps),
            "slice_indices": None if indices is None else tuple(int(i) for i in np.ravel(indices))}, "maps"


def _plain_hdf5_maps(path: Path, file: h5py.File, found: str | None) -> tuple[dict[str, Any], str]:
    missing = [name for name in ("T1", "T2") if not isinstance(file.get(name), h5py.Dataset)]
    if missing:
        names = " and ".join("/" + name for name in missing) + (" datasets" if len(missing) > 1 else " dataset")
        raise InputError(f"{path}: has no {names} ({files.format_note(found)}); analyze reads {ACCEPTED}")
    images = {name: _seconds(file, name) for name in ("T1", "T2")}
    images["M0"] = files.dataset(file, "M0", "biufc", "numbers") if "M0" in file else None
    labels = {name: files.dataset(file, name, "biu", "integers") for name in LABEL_NAMES if name in file}
    images["label"] = _first_label(labels)
    return images, "truth" if images["label"] is not None else "hdf5"


def _seconds(file: h5py.File, name: str) -> np.ndarray:
    """Dataset `name` of a foreign file as real seconds (``units`` attribute s, ms or none)."""
    values = files.dataset(file, name, "biuf", "real numbers")
    unit = file[name].attrs.get("units", "")
    unit = unit.decode(errors="replace") if isinstance(unit, bytes) else str(unit)
    if unit.strip() not in TIME_UNITS:
        raise InputError(f"{file.filename}: /{name} has units {unit!r}; expected s or ms")
    return values.astype(np.float64) * TIME_UNITS[unit.strip()]


def _first_label(datasets: dict) -> np.ndarray | None:
    return next((datasets[name] for name in LABEL_NAMES if name in datasets), None)


def read_hdf5_labels(path: str | os.PathLike, interior: bool = False) -> np.ndarray:
    """The integer ``/label`` (or ``/roi``) image of any HDF5 file (a maps or truth file);
    ``interior``: a truth's ``/interior`` instead (its tubes' pixels ≥ 1.5 px from the edge)."""
    with files.open_hdf5(path) as file:
        for name in ("interior",) if interior else LABEL_NAMES:
            if name in file:
                return files.dataset(file, name, "biu", "integers")
    raise InputError(f"{path}: has no /interior dataset (a phantom truth's)" if interior else
                     f"{path}: has no /label dataset with ROIs")


# --- maps beside each other (NIfTI, BART) --------------------------------------------------------


def _companion_maps(path: Path, suffixes: tuple[str, ...], reader) -> dict[str, Any]:
    """T1 at `path`, T2 and M0 (optional; no T2: NaN) beside it: ``…T1`` → ``…T2``, ``…M0``
    (suffix as written, then each of `suffixes` in lower and upper case). `reader` gives
    (map, grid): companions whose grid differs from T1's are refused (:func:`_same_grid`)."""
    suffix = suffix_of(path, suffixes) or ""
    written = path.name[len(path.name) - len(suffix):]
    stem = path.name[: len(path.name) - len(suffix)]
    prefix, marker = stem[:-2], stem[-2:]
    if marker.upper() != "T1" or (prefix and not prefix.endswith("_")):
        raise InputError(f"{path}: name the T1 map T1{suffix} or <stem>_T1{suffix}; T2 (and M0) "
                         "are found beside it by replacing T1 with T2 (M0)")
    t1, grid = reader(path)
    images, sources = {"T1": t1}, [path]
    endings = list(dict.fromkeys([written, *suffixes, *(ending.upper() for ending in suffixes)]))
    for name in ("T2", "M0"):
        wanted = prefix + (name if marker == "T1" else name.lower())
        candidates = [path.with_name(wanted + ending) for ending in endings]
        found = next((candidate for candidate in candidates if candidate.exists()), None)
        if found is None and name == "T2":  # T1 alone (blochmap's IR-FLASH NIfTI maps): NaN
            images[name] = np.full(np.shape(t1), np.nan)
            continue
        if found is None:
            images[name] = None
            continue
        images[name], found_grid = reader(found)
        _same_grid(found, found_grid, path, grid)
        sources.append(found)
    return {**images, "label": None, "sources": tuple(sources)}


def _read_nifti_map(path: Path) -> tuple[np.ndarray, np.ndarray]:
    return nifti.read_nifti_map(path, with_affine=True)


def _same_grid(path: Path, affine: np.ndarray | None, t1_path: Path,
               t1_affine: np.ndarray | None) -> None:
    """InputError unless the companion at `path` lies on T1's voxel grid: their affines (voxel →
    scanner [mm]; None for BART, which has none) agree to :data:`AFFINE_TOLERANCE` of T1's
    smallest voxel edge. Maps stored in another orientation (a flipped axis, swapped axes) or
    shifted are refused, not resampled: analyze pairs the maps voxel by voxel."""
    if affine is None or t1_affine is None:
        return
    edge = float(np.min(np.linalg.norm(t1_affine[:3, :3], axis=0)))
    difference = float(np.abs(np.asarray(affine) - np.asarray(t1_affine)).max())
    if not difference <= AFFINE_TOLERANCE * max(edge, 1e-9):
        raise InputError(f"{path}: its affine differs from that of {t1_path} (by up to "
                         f"{difference:.3g} mm: another orientation, voxel size or position), so "
                         "its voxels are not T1's; resample it onto the T1 map's grid first")


def _read_bart_map(path: Path) -> tuple[np.ndarray, None]:
    """A BART map (x, y, 1, …, [slices in dim 13], …) in our layout (n_slices, ny, nx); BART
    files carry no geometry (grid None)."""
    array = read_cfl(path)
    if array.ndim > BART_DIMS:
        raise InputError(f"{path}: has {array.ndim} dimensions, BART has at most {BART_DIMS}")
    shape = array.shape + (1,) * (BART_DIMS - array.ndim)
    extra = [dim for dim, size in enumerate(shape) if size != 1 and dim not in (0, 1, BART_SLICE_DIM)]
    if extra:
        moba = (f" (`bart moba` output: its parameters lie along dimension {BART_COEFF_DIM}; "
                f"split it with `bart slice {BART_COEFF_DIM} 0 …` and convert the rates R1, R2 "
                f"to T1, T2, or Look-Locker output (Mss, M0, R1*) with `bart looklocker`)"
                if extra[0] == BART_COEFF_DIM else "")
        raise InputError(f"{path}: a BART map has dimensions (x, y, 1, ...) with slices in "
                         f"dimension {BART_SLICE_DIM}; size {shape[extra[0]]} in dimension "
                         f"{extra[0]}{moba}")
    volume = array.reshape((shape[0], shape[1], shape[BART_SLICE_DIM]), order="F")
    return np.transpose(volume, (2, 1, 0)), None


# --- checks ----------------------------------------------------------------------------------


def _real(values: np.ndarray, name: str, path: Path) -> np.ndarray:
    values = np.asarray(values)
    if np.iscomplexobj(values):
        scale = max(1.0, float(np.nanmax(np.abs(values.real), initial=0.0)))
        if np.nanmax(np.abs(values.imag), initial=0.0) > 1e-6 * scale:
            raise InputError(f"{path}: the {name} map must be real, its imaginary part reaches "
                             f"{np.nanmax(np.abs(values.imag)):.3g}")
        values = values.real
    return values


def _checked(images: dict[str, Any], path: Path) -> dict[str, Any]:
    """Real T1/T2, one shared (ny, nx) or (n_slices ≥ 2, ny, nx) shape for every image."""
    t1 = _real(images["T1"], "T1", path)
    shape = t1.shape
    if len(shape) not in (2, 3) or min(shape[-2:], default=0) < 2 or 0 in shape:
        raise InputError(f"{path}: the T1 map must be an (ny, nx) image or (n_slices, ny, nx) "
                         f"images, got shape {shape}")
    checked = {"T1": t1, "T2": _real(images["T2"], "T2", path)}
    for name in ("M0", "label"):
        checked[name] = None if images.get(name) is None else np.asarray(images[name])
    wrong = [name for name, image in checked.items() if image is not None and image.shape != shape]
    if wrong:
        raise InputError(f"{path}: the {', '.join(wrong)} map has shape "
                         f"{checked[wrong[0]].shape}, but T1 has {shape}")
    single = len(shape) == 3 and shape[0] == 1
    checked = {name: image[0] if single and image is not None else image for name, image in checked.items()}
    indices = images.get("slice_indices")
    n_slices = 1 if checked["T1"].ndim == 2 else checked["T1"].shape[0]
    checked["slice_indices"] = tuple(indices) if indices is not None and len(indices) == n_slices else None
    return checked


def check_seconds(values: np.ndarray, name: str, what: str) -> None:
    """InputError when the median of the finite positive `values` of map `name` ("T1", "T2")
    exceeds :data:`SECONDS_LIMITS`: milliseconds; `what` names them in the message."""
    values = np.asarray(values)
    positive = values[np.isfinite(values) & (values > 0)]
    if positive.size and np.median(positive) > SECONDS_LIMITS[name]:
        raise InputError(f"{what} (median {np.median(positive):.4g}) look like milliseconds "
                         f"(a {name} above {SECONDS_LIMITS[name]:g} s is not physical); "
                         "give seconds, or --units ms to convert (--units s to keep them)")
