"""Reference inputs: relative B1 maps, phantom truths and users' numpy files."""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.bart import bart_image, is_cfl, read_cfl
from blochmap.service.io.raw import finite_array, naming, readonly


def read_numpy(path: str | os.PathLike, expected: str = "a .npy or .npz numpy file"):
    """np.load of a user's .npy/.npz file (no pickles); failures as one-line InputErrors."""
    files.existing_file(path)  # no such file, a directory, not a regular file, empty
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile) as error:
        reason = files.first_line(error)
        if "allow_pickle" in reason:  # numpy's advice to load it unsafely is not ours to give
            reason = _what_it_is(path)
        raise InputError(f"{path}: is not {expected} ({reason})") from None


def npz_member(archive, name: str, path: str | os.PathLike) -> np.ndarray:
    """``archive[name]`` of an .npz file that :func:`read_numpy` opened: its members are read
    only now, so a pickled (object) or damaged member is an InputError line here."""
    try:
        return archive[name]
    except (ValueError, OSError, zipfile.BadZipFile) as error:
        reason = _PICKLED if "pickle" in str(error) else files.first_line(error)
        raise InputError(f"{path}: array {name!r} of the .npz file cannot be read "
                         f"({reason})") from None


#: the first bytes of files a user may give instead of a numpy one, and what they are
_PICKLED = "it holds pickled Python objects, which are not read"
_SIGNATURES = ((b"\x93NUMPY", _PICKLED), (b"PK", _PICKLED), (b"\x80", _PICKLED),  # .npy, .npz
               (b"\x1f\x8b", "it is gzip-compressed, e.g. NIfTI"))


def _what_it_is(path) -> str:
    """Why numpy took ``path`` for a pickle: any file that is neither .npy nor .npz."""
    if files.is_hdf5(path):
        return "it is an HDF5 file"
    with open(path, "rb") as file:
        head = file.read(8)
    return next((what for signature, what in _SIGNATURES if head.startswith(signature)),
                "its first bytes are neither .npy's nor .npz's")


def read_b0_map(path: str | os.PathLike, image_shape: tuple[int, int], n_slices: int = 1,
                raw=None, notes: list | None = None) -> np.ndarray:
    """Off-resonance (B0) map Δf [Hz], float64 (ny, nx) indexed [iy, ix], or (n_slices, ny, nx):
    Δω = 2π·Δf in the Bloch equations of docs/physics.md (Δf = γ·ΔB0/2π, positive where the
    field is higher).  From an HDF5 file with dataset ``/B0`` [Hz], a BART .cfl/.hdr image or a
    NIfTI image, read as :func:`read_b1_map` reads B1 maps (a NIfTI map placed on the grid of
    `raw`).  NaN marks a voxel without a value (a field map masked outside the object) and is
    kept.  Raises InputError if the shape differs from `image_shape`, values are infinite or
    not real, or a slice has no value at all."""
    values = _map_file(path, image_shape, n_slices, "B0", "an off-resonance in Hz",
                       allow_nan=True, raw=raw, notes=notes)
    for position, plane in enumerate(values.reshape(-1, *values.shape[-2:])):
        if np.isnan(plane).all():
            where = f" in slice {position} of the stack" if values.ndim == 3 else ""
            raise InputError(f"{path}: the B0 map has no value (NaN everywhere){where}")
    return values


def read_b1_map(path: str | os.PathLike, image_shape: tuple[int, int], n_slices: int = 1,
                raw=None, notes: list | None = None) -> np.ndarray:
    """Relative B1 map [1] (1 = nominal flip angle), float64 (ny, nx) indexed [iy, ix], or
    (n_slices, ny, nx) for data of `n_slices` slices (a multi-slice maps file qualifies; a 2D
    map serves every slice).

    From an HDF5 file with dataset ``/B1`` (a maps file qualifies), a BART .cfl/.hdr image
    (dims x, y) or a NIfTI image (.nii/.nii.gz, x the first axis, as ``--nifti`` writes it;
    with `raw` placed on its grid by the affine, ``nifti.map_on_grid``, voxels without a value
    then 0).  Raises InputError if the shape differs from `image_shape` or values are not
    finite, real and non-negative (checked on the stored voxels).
    """
    def non_negative(values):
        if values.min() < 0:
            raise InputError(f"{path}: the B1 map has negative values (min {values.min():g})")
    return _map_file(path, image_shape, n_slices, "B1", "a relative flip-angle scale",
                     raw=raw, notes=notes, check=non_negative)


def _map_file(path, image_shape: tuple[int, int], n_slices: int, name: str, meaning: str,
              allow_nan: bool = False, raw=None, notes: list | None = None,
              check=None) -> np.ndarray:
    """The real map ``name`` (dataset ``/<name>`` of HDF5, or a BART or NIfTI image) of the
    image's shape or a stack of `n_slices` of it, float64, finite (NaN kept with `allow_nan`),
    passing ``check(values)``; InputError otherwise.  The stored voxels are checked; then a
    NIfTI map is placed on the grid of `raw` by its affine (``nifti.map_on_grid``; voxels
    without a value: NaN with `allow_nan`, else 0), and its note appended to `notes`."""
    source = str(path)
    scanner_affine = None
    is_nifti = files.suffix_of(Path(path), files.NIFTI_SUFFIXES)
    if is_cfl(path):
        values = bart_image(read_cfl(path), source)
    elif is_nifti:
        from blochmap.service.io import nifti  # nibabel only when asked for

        values, scanner_affine = nifti.read_nifti_scanner_map(path)  # stored order, x first
    else:
        with files.open_hdf5(path) as file:
            values = files.dataset(file, name, "fc", "float32")
    values = _real_values(values, source, name, meaning, allow_nan)
    if check is not None:
        check(values[~np.isnan(values)] if allow_nan else values)
    if raw is not None and is_nifti:
        known = (lambda v: ~np.isnan(v)) if allow_nan else (lambda v: v > 0)
        values, note = nifti.map_on_grid(values, scanner_affine, raw, known, source)
        if note is not None:
            values = values if allow_nan else np.nan_to_num(values, nan=0.0)
            if notes is not None:
                notes.append(note)
    expected = tuple(int(n) for n in image_shape)
    if values.shape != expected and not (n_slices > 1 and values.shape == (n_slices, *expected)):
        stack = f" (or {(n_slices, *expected)} for the {n_slices} slices)" if n_slices > 1 else ""
        raise InputError(f"{source}: the {name} map has shape {values.shape}, but the image is "
                         f"{expected}{stack}")
    return values


def _real_values(values, source: str, name: str, meaning: str, allow_nan: bool) -> np.ndarray:
    """`values` as real float64: complex ones only with a negligible imaginary part, finite
    (with `allow_nan` NaN in either part kept as NaN, "no value")."""
    values = np.asarray(values)
    unknown = np.zeros(values.shape, bool)
    if allow_nan and values.dtype.kind in "fc":  # no value: NaN in either part
        unknown = np.isnan(values.real) | np.isnan(values.imag)
        values = np.where(unknown, 0, values)
    if np.iscomplexobj(values):
        if values.size and np.abs(values.imag).max() > 1e-6 * max(1.0, float(np.abs(values.real).max())):
            raise InputError(f"{source}: the {name} map must be real ({meaning})")
        values = values.real
    with naming(source):
        if allow_nan and values.dtype.kind == "f" and np.isinf(values).any():
            first = tuple(np.argwhere(np.isinf(values))[0].tolist())
            raise InputError(f"the {name} map contains infinite values (first at index {first}); "
                             "NaN marks a voxel without a value")
        values = finite_array(values, np.float64, f"{name} map")
    return np.where(unknown, np.nan, values) if unknown.any() else values


@dataclass(frozen=True, kw_only=True)
class Truth:
    """Ground truth of a phantom (layout of ../shared/data/*.truth.h5, relative to the repository)."""

    t1: np.ndarray
    """T1 [s], float (ny, nx); 0 outside the object."""
    t2: np.ndarray
    """T2 [s], float (ny, nx); 0 outside the object."""
    m0: np.ndarray
    """Equilibrium magnetisation [a.u.], (ny, nx)."""
    label: np.ndarray
    """Tube index per pixel, int (ny, nx); 0 is background."""
    interior: np.ndarray
    """Tube index of pixels at least 1.5 px inside their tube, else 0; int (ny, nx)."""
    coils: np.ndarray
    """Coil sensitivities [a.u.], complex (n_coils, ny, nx)."""
    signals: np.ndarray | None = None
    """Per tube, Mx + iMy at each TR (M0 = 1), complex (n_tubes, n_repetitions), if stored."""


def read_truth(path: str | os.PathLike) -> Truth:
    """Read a truth file (``T1``, ``T2`` [s], ``M0``, ``label``, ``interior``, ``coils``,
    optional ``signals``) into a :class:`Truth`."""
    with files.open_hdf5(path) as file:
        images = {name: files.dataset(file, name, "biufc", "numbers") for name in ("T1", "T2", "M0", "label", "interior")}
        coils = files.dataset(file, "coils", "c", "complex")
        signals = files.dataset(file, "signals", "c", "complex") if "signals" in file else None
    shape = images["T1"].shape
    wrong = [name for name, image in images.items() if image.shape != shape] + \
        (["coils"] if coils.ndim != 3 or coils.shape[1:] != shape else [])
    if len(shape) != 2 or wrong:
        raise InputError(f"{path}: truth images {', '.join(wrong) or 'T1'} do not share the (ny, nx) shape {shape}")
    return Truth(t1=readonly(images["T1"]), t2=readonly(images["T2"]), m0=readonly(images["M0"]),
                 label=readonly(images["label"]), interior=readonly(images["interior"]),
                 coils=readonly(coils), signals=None if signals is None else readonly(signals))
