"""blochmap's native HDF5 raw layout (``format = "blochmap-raw"``, docs/formats.md)."""

from __future__ import annotations

import os

import h5py
import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.raw import (PROTOCOL_KEYS, ProtocolTable, RawData, assemble_raw,
                                     override_notes, protocol_fields)

NATIVE_FORMAT, NATIVE_VERSION = "blochmap-raw", 1



def read_native(path: str | os.PathLike, protocol: ProtocolTable | None = None) -> RawData:
    """Read blochmap's native HDF5 raw layout (``format = "blochmap-raw"``, docs/formats.md).

    Protocol attributes that are missing are taken from `protocol` (a ``--protocol`` table),
    whose values also override the file's."""
    source = str(path)
    with files.open_hdf5(path) as file:
        files.check_format(file, NATIVE_FORMAT, NATIVE_VERSION)
        layout = {name: files.attribute(file, name) for name in ("trajectory_kind", "image_shape", "fov_m")}
        found = {key: files.attribute(file, key) for key in PROTOCOL_KEYS if key in file.attrs}
        found["flip_angles_deg"] = _native_flip_angles(file)
        arrays = {name: files.dataset(file, name, "iu", "integers") for name in ("repetition", "inversion", "spoke")}
        arrays["kspace"] = files.dataset(file, "kspace", "c", "complex64")
        # a Cartesian file's trajectory is read too, so that it is refused, not ignored
        arrays["trajectory"] = (files.dataset(file, "trajectory", "f", "float32")
                                if layout["trajectory_kind"] == "radial" or "trajectory" in file
                                else None)
        arrays["slice"] = files.dataset(file, "slice", "iu", "integers") if "slice" in file else None
        arrays["noise_covariance"] = (files.dataset(file, "noise_covariance", "c", "complex")
                                      if "noise_covariance" in file else None)
    fields = protocol_fields(found, protocol, source)
    fields["trajectory_kind"] = layout["trajectory_kind"]
    arrays["notes"] = override_notes(found, protocol)
    return assemble_raw(source, fields, image_shape=layout["image_shape"], fov=layout["fov_m"], **arrays)


def _native_flip_angles(file: h5py.File) -> tuple[float, ...] | None:
    """The optional per-TR flip angles [deg] (dataset /flip_angles_deg), or None."""
    if "flip_angles_deg" not in file:
        return None
    values = files.dataset(file, "flip_angles_deg", "iuf", "float64")
    if values.ndim != 1:
        raise InputError(f"{file.filename}: /flip_angles_deg has shape {values.shape}, "
                         "expected one flip angle per TR")
    return tuple(values.astype(np.float64).tolist())


def write_native(path: str | os.PathLike, raw: RawData) -> None:
    """Write `raw` in blochmap's native HDF5 raw layout (docs/formats.md), atomically."""
    p = raw.protocol
    attrs = {
        "format": NATIVE_FORMAT, "version": NATIVE_VERSION, "tr_s": p.tr, "te_s": p.te,
        "flip_angle_deg": p.flip_angle_deg, "rf_duration_s": p.rf_duration, "bwtp": p.bwtp,
        "rf_window": p.rf_window, "inversion": p.inversion, "sequence_type": p.sequence_type,
        "receiver_phase": p.receiver_phase, "trajectory_kind": p.trajectory_kind, "image_shape": np.asarray(raw.image_shape, np.int64),
        "fov_m": np.asarray(raw.fov, np.float64)}
    if p.sequence_type == "IR-FLASH":
        attrs["ti_s"] = p.ti
    with files.hdf5_output(path) as file:
        files.write_attributes(file, attrs)
        file.create_dataset("kspace", data=raw.kspace)
        if raw.trajectory is not None:
            file.create_dataset("trajectory", data=raw.trajectory).attrs["units"] = "cycles/FOV"
        for name in ("repetition", "inversion", "spoke"):
            file.create_dataset(name, data=getattr(raw, name))
        if p.flip_angles_deg is not None:
            file.create_dataset("flip_angles_deg", data=p.flip_angles()).attrs["units"] = "deg"
        if len(raw.slice_indices) > 1 or raw.slice_indices != (0,):
            file.create_dataset("slice", data=raw.slice)
        if raw.noise_covariance is not None:
            file.create_dataset("noise_covariance", data=raw.noise_covariance).attrs["units"] = "a.u.^2"

