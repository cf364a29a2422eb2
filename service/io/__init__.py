"""File input and output of blochmap: raw k-space, maps, simulations, B1 maps and truths.

One module per file format, around one raw-data model (:mod:`blochmap.service.io.raw`, no file format
in it); h5py is imported only inside this package, nibabel only in :mod:`blochmap.service.io.nifti`.

* :mod:`~blochmap.service.io.ismrmrd` — ISMRMRD HDF5 raw data (official ``ismrmrd`` package for the
  XML header and the flags; vectorised read of the acquisition table);
* :mod:`~blochmap.service.io.native` — blochmap's native HDF5 raw layout;
* :mod:`~blochmap.service.io.bart` — BART ``.cfl/.hdr`` arrays and radial raw data with a TOML protocol;
* :mod:`~blochmap.service.io.maps`, :mod:`~blochmap.service.io.simulation` — the output files;
* :mod:`~blochmap.service.io.reference` — B1 maps, phantom truths, users' numpy files;
* :mod:`~blochmap.service.io.nifti` — NIfTI maps out and in (nibabel); :mod:`~blochmap.service.io.foreign_maps` —
  maps written by other tools (HDF5 /T1 /T2, NIfTI, BART cfl) for `blochmap analyze`;
* :mod:`~blochmap.service.io.files` — HDF5 helpers shared by the above.

Every problem with a user's file raises :class:`blochmap.service.errors.InputError` with one line that
names the file and the field. Every file layout is documented in ``docs/formats.md``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import h5py

from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.bart import cfl_paths, described_files, is_cfl, read_bart_description, read_bart_raw, read_cfl, write_cfl
from blochmap.service.io.files import package_version
from blochmap.service.io.maps import MAP_UNITS, MAPS_FORMAT, MAPS_VERSION, read_maps, read_maps_attributes, write_maps
from blochmap.service.io.native import NATIVE_FORMAT, read_native, write_native
from blochmap.service.io.raw import (HAMMING_WINDOW, MAX_FOV_M, MAX_IMAGE_SIZE, MIN_IMAGE_SIZE, PROTOCOL_KEYS,
                            RECEIVER_PHASES, Protocol, ProtocolTable, RawData, SliceGeometry,
                            read_protocol, read_sequence_file, read_toml)
from blochmap.service.io.reference import (Truth, npz_member, read_b0_map, read_b1_map, read_numpy,
                                           read_truth)
from blochmap.service.io.simulation import (SENSITIVITY_UNITS, SIGNAL_UNITS, SIMULATION_FORMAT, read_simulation, simulation_writer,
                                          write_simulation)

__all__ = [
    "described_files",
    "HAMMING_WINDOW", "MAP_UNITS", "MAPS_FORMAT", "MAPS_VERSION", "MAX_FOV_M", "MAX_IMAGE_SIZE", "MIN_IMAGE_SIZE",
    "NATIVE_FORMAT", "PROTOCOL_KEYS", "RECEIVER_PHASES", "SENSITIVITY_UNITS", "SIGNAL_UNITS",
    "Protocol", "ProtocolTable", "RawData", "SliceGeometry", "Truth", "package_version",
    "read_b0_map", "read_b1_map", "read_bart_raw", "read_cfl", "read_ismrmrd", "read_maps", "read_maps_attributes",
    "npz_member", "read_native", "read_numpy", "read_protocol", "read_raw", "read_sequence_file", "read_simulation", "read_toml",
    "read_truth", "simulation_writer", "write_cfl", "write_ismrmrd", "write_maps", "write_native",
    "write_simulation",
]


def read_raw(path: str | os.PathLike,
             protocol: str | os.PathLike | Mapping[str, Any] | ProtocolTable | None = None) -> RawData:
    """Read raw data of any supported kind, chosen by content: ISMRMRD HDF5, blochmap native
    HDF5, a BART .cfl/.hdr pair with a protocol ``<base>.toml`` beside it, or such a TOML file
    (docs/formats.md). `protocol` (a TOML file, a dict or a ProtocolTable) supplies what the
    file lacks and overrides what it has. Anything else raises InputError."""
    given = read_protocol(protocol)
    path = Path(path)
    if path.suffix == ".toml":
        return read_bart_description(path, given=given)
    if is_cfl(path):
        header, _ = cfl_paths(path)
        description = header.with_suffix(".toml")
        if not description.exists():
            raise InputError(f"{path}: BART data needs a protocol file {description} with "
                             "trajectory = \"<base>\" and tr_s, te_s, flip_angle_deg, rf_duration_s, "
                             "bwtp, image_size, fov_m")
        return read_bart_description(description, kspace=header.with_suffix("").name, given=given)
    files.existing_file(path)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: is neither HDF5 (ISMRMRD or blochmap-raw) nor BART .cfl/.hdr data")
    with files.open_hdf5(path) as file:
        is_ismrmrd = "dataset" in file
        found = files.format_of(file)
        truth = all(name in file for name in ("T1", "T2", "label"))  # a phantom's truth
    if is_ismrmrd:
        from blochmap.service.io.ismrmrd import read_ismrmrd

        return read_ismrmrd(path, given)
    if found == NATIVE_FORMAT:
        return read_native(path, given)
    what = _TRUTH if truth else _NOT_RAW.get(found)
    if what:
        raise InputError(f"{path}: is {what}, not raw k-space; give the raw data (ISMRMRD, "
                         f"{NATIVE_FORMAT} or BART)")
    raise InputError(f"{path}: is an HDF5 file but neither ISMRMRD (no /dataset group) nor "
                     f"{NATIVE_FORMAT} ({files.format_note(found)})")


#: blochmap's own output files, which users give as input by mistake
_NOT_RAW = {MAPS_FORMAT: "a blochmap maps file (the output of reconstruct or fit)",
            SIMULATION_FORMAT: "a blochmap simulation (the output of simulate)"}
_TRUTH = "a phantom's truth (T1, T2, M0 and the tube labels)"


def __getattr__(name: str):
    """The ISMRMRD reader and writer, imported on first use: the official ``ismrmrd`` package
    costs start-up time that commands without ISMRMRD files (``blochmap simulate``) skip."""
    if name in ("read_ismrmrd", "write_ismrmrd"):
        from blochmap.service.io import ismrmrd

        return getattr(ismrmrd, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
