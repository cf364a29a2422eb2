"""NIfTI-1 maps: T1, T2 [s], |M0| and B1 as ``.nii.gz`` volumes placed in the scanner's space.

The only module of blochmap that imports nibabel. Layout (docs/formats.md, "NIfTI maps"):
float32 volumes (x, y, slice), ``data[ix, iy, k] = map[k, iy, ix]``; the affine maps voxel
(i, j, k) to the scanner position [mm, RAS]

    p_LPS = c_0 + (i − nx/2)·Δx·read_dir + (j − ny/2)·Δy·phase_dir + k·s·slice_dir   [m]
    p_RAS = diag(−1, −1, 1) · 1000 · p_LPS                                          [mm]

with Δx = fov_x/nx, Δy = fov_y/ny, c_0 the centre of the first slice and s the slice spacing
(the distance between consecutive slice centres along slice_dir; one slice: its thickness).
ISMRMRD (as DICOM) gives positions in the patient's LPS frame, NIfTI wants RAS: x and y flip.
Pixel centres are x = (ix − nx/2)·Δx, y = (iy − ny/2)·Δy, as everywhere in blochmap.
"""

from __future__ import annotations

import dataclasses
import gzip
import os
import zlib
from pathlib import Path
from typing import Mapping

import nibabel
import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.raw import RawData, SliceGeometry

NIFTI_MAPS = {"T1": "T1 [s]", "T2": "T2 [s]", "M0": "|M0| [a.u.]", "B1": "B1 [1]",
              "B0": "off-resonance [Hz]"}
"""Maps written as NIfTI (file ``<name>.nii.gz``) and their description (header ``descrip``)."""
DEFAULT_THICKNESS = 5e-3
"""Slice thickness and spacing [m] assumed when the raw data say nothing about the geometry."""
DEFAULT_GEOMETRY = SliceGeometry(position=(0.0, 0.0, 0.0), read_dir=(1.0, 0.0, 0.0),
                                 phase_dir=(0.0, 1.0, 0.0), slice_dir=(0.0, 0.0, 1.0),
                                 thickness=DEFAULT_THICKNESS)
"""Geometry of slice 0 without one in the raw data: axial, read along x, phase along y, at 0."""
LPS_TO_RAS_MM = np.diag([-1000.0, -1000.0, 1000.0, 1.0])
"""From metres in the patient's LPS frame (ISMRMRD, DICOM) to NIfTI's millimetres RAS."""
SCANNER_CODE = 1
"""NIfTI ``sform_code``/``qform_code`` 1: scanner-based anatomical coordinates."""
SPACING_TOLERANCE = 0.01
"""Slice centres may deviate from a regular stack by this fraction of the smallest voxel edge."""


def slice_spacing(geometry: tuple[SliceGeometry, ...], voxel_edge: float, source: str) -> float:
    """Signed spacing [m] of the slice centres along the first slice's ``slice_dir``; the
    thickness for one slice. InputError if the slices do not form one regular, parallel stack
    (an affine cannot place them)."""
    first = geometry[0]
    if len(geometry) == 1:
        return first.thickness
    normal = np.asarray(first.slice_dir)
    offsets = np.array([g.position for g in geometry]) - np.asarray(first.position)
    along = offsets @ normal
    spacing = float(along[-1] / (len(geometry) - 1))
    tolerance = SPACING_TOLERANCE * min(voxel_edge, abs(spacing) or voxel_edge)
    regular = np.abs(along - spacing * np.arange(len(geometry))).max() <= tolerance
    stacked = np.abs(offsets - along[:, None] * normal).max() <= tolerance
    parallel = all(np.allclose([g.read_dir, g.phase_dir, g.slice_dir],
                               [first.read_dir, first.phase_dir, first.slice_dir], atol=1e-4)
                   for g in geometry)
    if spacing == 0 or not (regular and stacked and parallel):
        raise InputError(f"{source}: the {len(geometry)} slices are not one stack of parallel, "
                         "equally spaced slices; NIfTI cannot place them (spacings "
                         f"{', '.join(f'{1e3 * d:.3g}' for d in np.diff(along))} mm)")
    return spacing


DIRECTION_TOLERANCE = 1e-3
"""read_dir, phase_dir and slice_dir must be unit vectors and orthogonal to this accuracy."""


def orthonormal_directions(geometry: SliceGeometry, source: str) -> tuple[np.ndarray, ...]:
    """(read, phase, slice) directions of a slice; a zero slice_dir is read × phase (DICOM's
    slice normal).  InputError if they are not orthonormal: the voxels of an affine built
    from them would not be the FOV's (a read_dir of length 2 halves the pixel size, and
    readers that use the qform and those that use the sform place skewed voxels apart)."""
    read, phase, normal = (np.asarray(v, float) for v in (geometry.read_dir, geometry.phase_dir,
                                                          geometry.slice_dir))
    if not np.any(normal):
        normal = np.cross(read, phase)
    axes = np.stack([read, phase, normal])
    error = np.abs(axes @ axes.T - np.eye(3)).max()
    if error > DIRECTION_TOLERANCE:
        lengths = ", ".join(f"{np.linalg.norm(v):.4g}" for v in axes)
        raise InputError(f"{source}: read_dir, phase_dir and slice_dir are not orthonormal "
                         f"(lengths {lengths}; read·phase {read @ phase:.3g}, read·slice "
                         f"{read @ normal:.3g}, phase·slice {phase @ normal:.3g}); NIfTI cannot "
                         "place the maps")
    return read, phase, normal


def nifti_affine(geometry: tuple[SliceGeometry, ...] | None, image_shape: tuple[int, int],
                 fov: tuple[float, float], n_slices: int, source: str = "raw data") -> np.ndarray:
    """The 4 × 4 voxel (i = ix, j = iy, k = slice) → scanner [mm, RAS] affine (module docstring)."""
    ny, nx = image_shape
    step_y, step_x = fov[0] / ny, fov[1] / nx
    if geometry is None:
        geometry = tuple(SliceGeometry(position=(0.0, 0.0, k * DEFAULT_THICKNESS),
                                       read_dir=DEFAULT_GEOMETRY.read_dir,
                                       phase_dir=DEFAULT_GEOMETRY.phase_dir,
                                       slice_dir=DEFAULT_GEOMETRY.slice_dir,
                                       thickness=DEFAULT_THICKNESS) for k in range(n_slices))
    if len(geometry) != n_slices:
        raise ValueError(f"{len(geometry)} slice geometries for {n_slices} slices")
    first = geometry[0]
    read, phase, normal = orthonormal_directions(first, source)
    geometry = tuple(dataclasses.replace(g, slice_dir=tuple(normal)) for g in geometry) \
        if not np.any(first.slice_dir) else geometry
    spacing = slice_spacing(geometry, min(step_x, step_y), source)
    lps = np.eye(4)
    lps[:3, 0] = step_x * read
    lps[:3, 1] = step_y * phase
    lps[:3, 2] = spacing * normal
    lps[:3, 3] = np.asarray(first.position) - nx / 2 * step_x * read - ny / 2 * step_y * phase
    return LPS_TO_RAS_MM @ lps


def nifti_volume(image: np.ndarray) -> np.ndarray:
    """Our (ny, nx) or (n_slices, ny, nx) map as a float32 NIfTI volume (x, y, slice)."""
    stack = np.asarray(image)
    stack = stack[None] if stack.ndim == 2 else stack
    return np.ascontiguousarray(np.transpose(stack, (2, 1, 0)), dtype=np.float32)


def nifti_image(volume: np.ndarray, affine: np.ndarray, description: str) -> nibabel.Nifti1Image:
    """A NIfTI-1 image of a float32 volume with sform and qform (scanner), units mm and s."""
    image = nibabel.Nifti1Image(volume, affine)
    header = image.header
    header.set_data_dtype(np.float32)
    header.set_xyzt_units("mm", "sec")
    header["descrip"] = description.encode("ascii")
    image.set_sform(affine, code=SCANNER_CODE)
    image.set_qform(affine, code=SCANNER_CODE)
    return image


def write_maps_nifti(directory: str | os.PathLike, maps: Mapping[str, np.ndarray],
                     raw: RawData, log=None) -> list[Path]:
    """Write ``T1.nii.gz``, ``T2.nii.gz`` [s], ``M0.nii.gz`` (|M0|) and, if present,
    ``B1.nii.gz`` [1] and ``B0.nii.gz`` [Hz] into `directory` (created; its parent must exist), each atomically;
    placed with the geometry of `raw` (default axial geometry without one). A map of
    :data:`NIFTI_MAPS` left in the directory by an earlier run that this one does not write
    (a T2 beside an IR-FLASH T1) is removed, and ``log`` told. Returns the paths written."""
    directory = Path(directory)
    shape = np.shape(maps["T1"])
    if len(shape) not in (2, 3) or tuple(shape[-2:]) != tuple(raw.image_shape):
        raise ValueError(f"T1 map of shape {shape} for images of shape {raw.image_shape}")
    n_slices = 1 if len(shape) == 2 else shape[0]
    affine = nifti_affine(raw.geometry, raw.image_shape, raw.fov, n_slices, raw.source or "raw data")
    files.make_directory(directory, "the NIfTI directory")
    written = []
    for name, description in NIFTI_MAPS.items():
        if name not in maps:
            continue
        values = np.abs(maps[name]) if name == "M0" else np.real(maps[name])
        image = nifti_image(nifti_volume(values), affine, description)
        path = directory / f"{name}.nii.gz"
        with files.atomic_output(path) as temporary:
            temporary.write_bytes(gzip.compress(image.to_bytes(), compresslevel=6, mtime=0))
        written.append(path)
    for name in NIFTI_MAPS:
        stale = directory / f"{name}.nii.gz"
        if name not in maps and written_by_blochmap(stale, name):
            stale.unlink()
            if log is not None:
                log(f"removed {stale}: a map of an earlier run, not of these data")
    return written


def written_by_blochmap(path: Path, name: str) -> bool:
    """True when ``path`` is a NIfTI map this module wrote as ``name`` (its ``descrip``)."""
    if not path.is_file():
        return False
    try:
        description = nibabel.load(path).header["descrip"].item()
    except Exception:  # not readable as NIfTI at all: not ours
        return False
    return description.decode("ascii", "replace").strip("\x00 ") == NIFTI_MAPS[name]


def check_output(directory: str | os.PathLike, raw: RawData) -> None:
    """Before any work: InputError unless `directory` can be made, holds no map file that
    blochmap did not write, and the slices of `raw` can be placed by one affine (what
    :func:`write_maps_nifti` needs)."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise InputError(f"{directory}: --nifti needs a directory, this is a file")
    if not directory.parent.is_dir():
        raise InputError(f"{directory}: cannot create the NIfTI directory, {directory.parent} "
                         "does not exist")
    # its maps (or the directory itself) must be creatable there: tried now, not after the work
    files.check_writable(directory if directory.is_dir() else directory.parent, "--nifti")
    foreign = [f"{name}.nii.gz" for name in NIFTI_MAPS if (directory / f"{name}.nii.gz").exists()
               and not written_by_blochmap(directory / f"{name}.nii.gz", name)]
    if foreign:
        raise InputError(f"{directory}: holds {', '.join(foreign)}, which blochmap did not write; "
                         "choose another --nifti directory (its maps would replace or sit beside "
                         "them)")
    nifti_affine(raw.geometry, raw.image_shape, raw.fov, len(raw.slice_indices), raw.source or "raw data")


def read_nifti_map(path: str | os.PathLike, with_affine: bool = False):
    """One NIfTI map in our layout: (n_slices, ny, nx), or (ny, nx) for a single slice
    (``map[k, iy, ix] = data[ix, iy, k]``; scaling slope and intercept applied). The voxel
    order is taken as stored; with ``with_affine`` also the image's affine (voxel → scanner
    [mm], nibabel's choice of sform or qform) as ``(map, affine)``, so that callers can check
    that maps share one grid. Voxels must be numbers (not RGB or other records)."""
    volume, affine, _ = _volume(path)
    stack = _stack(volume)
    return (stack, affine) if with_affine else stack


def read_nifti_scanner_map(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(map as :func:`read_nifti_map`, its voxel → scanner [mm, RAS] affine, or None when
    neither the sform nor the qform is coded 1, scanner-based: :func:`map_on_grid` places only
    maps that say where they are)."""
    volume, _, scanner = _volume(path)
    return _stack(volume), scanner


def _stack(volume: np.ndarray) -> np.ndarray:
    """(x, y, slice) → (n_slices, ny, nx), or (ny, nx) for one slice."""
    stack = np.transpose(volume, (2, 1, 0))
    return stack[0] if stack.shape[0] == 1 else stack


GRID_TOLERANCE = 1e-3
"""A map lies on the data's grid when the affines agree to this fraction of the smallest voxel
edge (as analyze's companions, service/io/foreign_maps.py)."""
COVERED = 0.5
"""A data voxel takes a placed value when at least this share of its interpolation weight falls
on the map's voxels with a value; a data slice must lie this much inside the map's extent."""


def map_on_grid(stack: np.ndarray, affine: np.ndarray | None, raw: RawData, known,
                path) -> tuple[np.ndarray, str | None]:
    """A validated real NIfTI map `stack` (our layout, as stored) with its scanner `affine`,
    placed on the voxel grid of `raw`: (map (n_slices, ny, nx) or (ny, nx), note or None).

    Taken as stored (note None) on the data's own grid (without a slice geometry in `raw`: the
    default grid that ``--nifti`` writes); in stored order with a note when the map has no
    scanner affine, or when `raw` has no geometry and the map is not that grid with its axes
    flipped or swapped.  Otherwise every data voxel centre is looked up in the map by its
    scanner position: trilinear over the map voxels where ``known(values)`` holds, weights
    renormalised (a flipped or swapped axis moves exactly, a finer or coarser map is
    interpolated, a single slice covers half its slice step on either side); data voxels with
    less than :data:`COVERED` of their weight on known voxels are NaN.  A data slice less than
    half inside the map's extent is an InputError naming the slice and both centres (without
    a geometry in `raw`: the stored order, with a note)."""
    n_slices = len(raw.slice_indices)
    volume = np.atleast_3d(stack.T) if stack.ndim == 2 else stack.transpose(2, 1, 0)
    if affine is None:
        return stack, (f"{path}: taken in stored voxel order (x first), as the data's grid: its "
                       "sform and qform are not coded as scanner coordinates (code 1), so it "
                       "cannot be placed by position")
    # without a slice geometry: the default grid, the one --nifti writes for such data
    target = nifti_affine(raw.geometry, raw.image_shape, raw.fov, n_slices, raw.source or "raw data")
    edge = float(np.min(np.linalg.norm(target[:3, :3], axis=0)))
    ny, nx = raw.image_shape
    if volume.shape == (nx, ny, n_slices) and \
            float(np.abs(affine - target).max()) <= GRID_TOLERANCE * edge:
        return stack, None
    if raw.geometry is not None:
        return _placed(volume, affine, target, raw, known, path)
    unplaced = (stack, f"{path}: taken in stored voxel order (x first): the data have no slice "
                       "geometry, and the map's affine is not the default grid that --nifti "
                       "writes for them with its axes flipped or swapped")
    if not _moved_grid(affine, target):
        return unplaced
    try:
        return _placed(volume, affine, target, raw, known, path)
    except InputError:  # e.g. a scanner map of another slice: the data cannot say which
        return unplaced


def _moved_grid(affine: np.ndarray, target: np.ndarray) -> bool:
    """True when `affine` is `target`'s voxel grid with axes flipped or swapped (target's voxel
    indices map to the map's by a signed permutation and a whole-voxel shift)."""
    try:
        to_map = np.linalg.inv(affine) @ target
    except np.linalg.LinAlgError:
        return False
    rotation, shift = to_map[:3, :3], to_map[:3, 3]
    return (np.allclose(np.abs(rotation) @ np.ones(3), 1, atol=1e-6)
            and np.allclose(np.abs(rotation), np.round(np.abs(rotation)), atol=1e-6)
            and np.allclose(shift, np.round(shift), atol=1e-6))


def _placed(volume, affine, target, raw: RawData, known, path) -> tuple[np.ndarray, str]:
    """:func:`map_on_grid`'s placement of `volume` (x, y, slice) on the grid of `target`."""
    n_slices = len(raw.slice_indices)
    ny, nx = raw.image_shape
    from scipy import ndimage

    try:
        to_map = np.linalg.inv(affine) @ target
    except np.linalg.LinAlgError:
        raise InputError(f"{path}: its affine is singular; the map cannot be placed") from None
    grid = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(n_slices),
                                indexing="ij"), axis=0).reshape(3, -1)
    where = to_map[:3, :3] @ grid + to_map[:3, 3:]
    nearest = np.round(where)
    where = np.where(np.abs(where - nearest) < 1e-6, nearest, where)  # a moved grid: exact

    def interpolate(values):  # grid-constant: partial weight up to half a voxel beyond the edge
        return ndimage.map_coordinates(values, where, order=1, mode="grid-constant")
    inside = interpolate(np.ones(volume.shape)).reshape(nx, ny, n_slices)
    for k in range(n_slices):
        share = float(np.mean(inside[:, :, k] >= COVERED))
        if share < COVERED:
            centre = (target @ [nx / 2, ny / 2, k, 1])[:3]  # the slice's position
            middle = (affine @ [*((np.array(volume.shape) - 1) / 2), 1])[:3]
            raise InputError(
                f"{path}: placed by its NIfTI affine, the map covers {100 * share:.0f} % of data "
                f"slice {k} (at {_mm(centre)} mm RAS; the map's centre {_mm(middle)} mm RAS): "
                "is it a map of this scan, in scanner RAS coordinates?")
    valid = known(volume)
    weight = interpolate(valid.astype(float))
    total = interpolate(np.where(valid, volume, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        placed = np.where(weight >= COVERED, total / weight, np.nan)
    sizes = np.linalg.norm(affine[:3, :3], axis=0)
    default = "" if raw.geometry is not None else (" (the data have no slice geometry: the "
                                                    "default axial grid at the origin, as --nifti "
                                                    "writes)")
    note = (f"{path}: placed on the data's {nx}×{ny} grid{default} by its NIfTI affine (stored "
            f"{'×'.join(str(n) for n in volume.shape)} voxels of "
            f"{' × '.join(f'{size:.3g}' for size in sizes)} mm); {int(np.isnan(placed).sum())} "
            f"of {placed.size} data voxels have no value from it")
    return _stack(placed.reshape(nx, ny, n_slices)), note


def _mm(point) -> str:
    return "(" + ", ".join(f"{value:.1f}" for value in point) + ")"


def _volume(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The stored volume (x, y, slice), float64 or complex, its affine (nibabel's choice) and
    its scanner affine (the sform, else the qform, coded 1; None without one)."""
    path = files.existing_file(path)
    try:
        image = nibabel.load(path)
        if not isinstance(image, (nibabel.Nifti1Image, nibabel.Nifti2Image)):
            raise InputError(f"{path}: is not a NIfTI image ({type(image).__name__})")
        dtype = np.dtype(image.get_data_dtype())
        if dtype.fields is not None or dtype.kind not in "biufc":
            found = "RGB" if dtype.names and set(dtype.names) <= set("RGBA") else str(dtype)
            raise InputError(f"{path}: holds {found} voxels; a map must hold one real number "
                             "per voxel")
        complex_data = dtype.kind == "c"
        volume = np.asarray(image.dataobj) if complex_data else image.get_fdata(dtype=np.float64)
        affine = np.array(image.affine, dtype=float)
        scanner = None
        for form, code in (image.header.get_sform(coded=True), image.header.get_qform(coded=True)):
            if scanner is None and form is not None and int(code) == SCANNER_CODE:
                scanner = np.array(form, dtype=float)
    except (nibabel.filebasedimages.ImageFileError, OSError, EOFError, ValueError, TypeError,
            zlib.error) as error:
        raise InputError(f"{path}: is not a readable NIfTI image ({files.first_line(error)})") from None
    while volume.ndim > 3 and volume.shape[-1] == 1:
        volume = volume[..., 0]
    if volume.ndim == 2:
        volume = volume[:, :, None]
    if volume.ndim != 3:
        raise InputError(f"{path}: a NIfTI map must be a 2D or 3D volume (x, y, slice), "
                         f"got shape {volume.shape}")
    return volume, affine, scanner


def read_nifti_labels(path: str | os.PathLike) -> np.ndarray:
    """A NIfTI label image (as ITK-SNAP or 3D Slicer write it: integer or float voxels, 0 the
    background, one whole number per tube) as int64 in our layout, by the rule of
    :func:`read_nifti_map` (``labels[k, iy, ix] = data[ix, iy, k]``; (ny, nx) for one slice,
    also from a singleton third dimension). InputError if a label is not a whole number."""
    values = read_nifti_map(path)
    real = np.real(values)
    with np.errstate(invalid="ignore"):
        fractional = (np.imag(values) != 0) | ~np.isfinite(real) | (real != np.round(real)) \
            | (np.abs(real) > np.iinfo(np.int32).max)
    if fractional.any():
        raise InputError(f"{path}: ROI labels must be whole numbers (0 background, one number "
                         f"per tube, below 2³¹); {np.count_nonzero(fractional)} voxels are not, e.g. "
                         f"{values[fractional].flat[0]:g}")
    return real.astype(np.int64)

