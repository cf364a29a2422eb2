"""The maps file: /T1, /T2 [s], /M0, /coils (and /B1, /B0), one 2D map or a stack of slices.

/T2 is absent when the sequence does not encode T2 (IR-FLASH, FLASH: T2 was held fixed, and a
fixed value is not written as if it were measured); readers that show T2 treat it as NaN.

Layout: docs/formats.md, "Maps". Several slices give (n_slices, ny, nx) maps in slice order and
(n_slices, n_coils, ny, nx) coils; one slice (ny, nx) and (n_coils, ny, nx).
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import h5py
import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files

MAPS_FORMAT, MAPS_VERSION = "blochmap-maps", 1
MAP_UNITS = {"T1": "s", "T2": "s", "M0": "a.u.", "coils": "a.u.", "B1": "1", "B0": "Hz"}
"""Units attribute of each standard dataset of a maps file."""
REQUIRED_MAPS = ("T1", "M0", "coils")
"""Datasets every maps file has (/T2 only when T2 was estimated)."""


def _map_arrays(maps: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The maps with the contract's types, after checking names and shapes."""
    missing = [name for name in REQUIRED_MAPS if name not in maps]
    if missing:
        raise ValueError(f"maps lack {', '.join(missing)}")
    shape = np.shape(maps["T1"])
    if len(shape) not in (2, 3):
        raise ValueError(f"T1 must be an (ny, nx) image or (n_slices, ny, nx) images, got shape {shape}")
    dtypes = {"T1": np.float32, "T2": np.float32, "M0": np.complex64, "coils": np.complex64,
              "B1": np.float32, "B0": np.float32}
    arrays = {}
    for name, values in maps.items():
        if not name or "/" in name or name == "attrs":
            raise ValueError(f"{name!r} cannot name a dataset of a maps file")
        array = np.asarray(values, dtype=dtypes.get(name))
        expected = shape[:-2] + (array.shape[-3:-2] if name == "coils" else ()) + shape[-2:]
        if name in dtypes and (array.ndim != len(expected) or array.shape != expected):
            raise ValueError(f"map {name} has shape {array.shape}, expected {expected} (T1 map {shape})")
        arrays[name] = array
    return arrays


def _check_steps(attrs: Mapping[str, Any]) -> None:
    missing = [name for name in ("config", "residual", "time_per_step") if name not in attrs]
    if missing:
        raise ValueError(f"maps attributes lack {', '.join(missing)}")
    if np.ndim(attrs["residual"]) not in (1, 2) or np.shape(attrs["residual"]) != np.shape(attrs["time_per_step"]):
        raise ValueError("residual and time_per_step must hold one entry per Gauss-Newton step "
                         "(1D, or (n_slices, n_steps))")


def write_maps(path: str | os.PathLike, maps: Mapping[str, Any], attrs: Mapping[str, Any]) -> None:
    """Write a maps file (layout: docs/formats.md, "Maps"), atomically.

    maps: ``T1``, ``T2`` [s] (ny, nx; T2 may be absent: not estimated), ``M0`` (ny, nx) complex, ``coils`` (n_coils, ny, nx)
    complex, optionally ``B1`` [1] and ``B0`` [Hz] (ny, nx) and further datasets, whose units come from
    ``attrs["units"]``. attrs: ``config`` (dict, dataclass or JSON string), ``residual`` [1] and
    ``time_per_step`` [s] (one per Gauss-Newton step), ``units`` (dict, for extra datasets) and
    any other scalar, string or array attribute (None values are omitted).
    """
    arrays = _map_arrays(maps)
    _check_steps(attrs)
    units = {**MAP_UNITS, **dict(attrs.get("units", {}))}
    without_unit = [name for name in arrays if name not in units]
    if without_unit:
        raise ValueError(f"datasets {', '.join(without_unit)} need a unit in attrs['units']")
    header = files.output_header(MAPS_FORMAT, MAPS_VERSION, attrs, skip=("config", "units"))
    header["config"] = files.config_json(attrs["config"])
    header["residual"] = np.asarray(attrs["residual"], np.float64)
    header["time_per_step"] = np.asarray(attrs["time_per_step"], np.float64)
    with files.hdf5_output(path) as file:
        files.write_attributes(file, header)
        for name, array in arrays.items():
            file.create_dataset(name, data=array).attrs["units"] = units[name]


def _maps_attributes(path: str | os.PathLike, file: h5py.File, units: dict[str, str]) -> dict[str, Any]:
    """The checked root attributes of an open maps file whose datasets have `units`:
    the required datasets are present, ``config`` is parsed back from JSON, ``units`` added."""
    attrs = files.root_attributes(file)
    missing = [name for name in REQUIRED_MAPS if name not in units]
    if missing:
        raise InputError(f"{path}: the maps file lacks {', '.join('/' + name for name in missing)}")
    try:
        attrs["config"] = json.loads(attrs.get("config", "{}"))
    except (TypeError, json.JSONDecodeError):
        raise InputError(f"{path}: the config attribute is not JSON") from None
    attrs["units"] = units
    return attrs


def read_maps(path: str | os.PathLike) -> dict[str, Any]:
    """Read a maps file: ``{"T1": …, ["T2": …,] "M0": …, "coils": …, [others], "attrs": {…}}``
    (no ``T2`` when the reconstruction did not estimate it, e.g. IR-FLASH)
    with ``attrs["config"]`` parsed back from JSON and ``attrs["units"]`` the datasets' units."""
    with files.open_hdf5(path) as file:
        files.check_format(file, MAPS_FORMAT, MAPS_VERSION)
        arrays, units = files.read_group(file)
        attrs = _maps_attributes(path, file, units)
    return {**arrays, "attrs": attrs}


def read_maps_attributes(path: str | os.PathLike) -> dict[str, Any]:
    """``read_maps(path)["attrs"]`` with the same checks, without reading the datasets' values."""
    with files.open_hdf5(path) as file:
        files.check_format(file, MAPS_FORMAT, MAPS_VERSION)
        return _maps_attributes(path, file, files.dataset_units(file))

