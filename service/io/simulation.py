"""The simulation file of ``blochmap simulate``: signals and sensitivities (docs/formats.md)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io import files

SIMULATION_FORMAT, SIMULATION_VERSION = "blochmap-simulation", 1
SENSITIVITY_UNITS = {"R1": "s", "R2": "s", "M0": "1", "B1": "1"}
"""Units of dS/dp for each parameter p of a simulation file (S in units of M0, R in 1/s)."""
SIGNAL_UNITS = "1 (M0 = 1)"


def write_simulation(path: str | os.PathLike, signal: Any, sensitivities: Mapping[str, Any],
                     attrs: Mapping[str, Any]) -> None:
    """Write a simulation file (layout: docs/formats.md, "Simulation"), atomically.

    signal: complex (n_t1, n_t2, n_readouts) [1, M0 = 1]; sensitivities: exactly ``R1``,
    ``R2`` [s], ``M0``, ``B1`` [1] (dS/dp, same shape); attrs in SI units, named with their
    unit (``tr_s``, ``t1_s``, …; ``flip_angle_deg`` is the one degree value); None values are
    omitted.
    """
    signal = np.asarray(signal)
    if not np.iscomplexobj(signal) or signal.ndim != 3:
        raise ValueError(f"signal must be complex (n_t1, n_t2, n_readouts), got {signal.dtype} {signal.shape}")
    if set(sensitivities) != set(SENSITIVITY_UNITS):
        raise ValueError(f"sensitivities must be exactly {sorted(SENSITIVITY_UNITS)}, got {sorted(sensitivities)}")
    arrays = {name: np.asarray(values) for name, values in sensitivities.items()}
    wrong = [name for name, array in arrays.items() if array.shape != signal.shape]
    if wrong:
        raise ValueError(f"sensitivities {', '.join(wrong)} do not have the signal's shape {signal.shape}")
    flat = signal.shape[0] * signal.shape[1]
    with simulation_writer(path, signal.shape, attrs) as writer:
        writer.write(slice(0, flat), signal.reshape(flat, -1),
                     {name: array.reshape(flat, -1) for name, array in arrays.items()})


class SimulationWriter:
    """Writes a simulation file's datasets in runs of voxels (T1-major flat voxel index)."""

    def __init__(self, file: h5py.File, shape: tuple):
        self.shape = tuple(shape)
        self.signal = file.create_dataset("signal", shape=self.shape, dtype=complex)
        self.signal.attrs["units"] = SIGNAL_UNITS
        group = file.create_group("sensitivity")
        self.sensitivity = {}
        for name, units in SENSITIVITY_UNITS.items():
            self.sensitivity[name] = group.create_dataset(name, shape=self.shape, dtype=complex)
            self.sensitivity[name].attrs["units"] = units

    def write(self, part: slice, signal: np.ndarray, sensitivities: Mapping[str, np.ndarray]) -> None:
        """Store voxels ``part`` (flat indices): signal (v, n) and each sensitivity (v, n)."""
        if set(sensitivities) != set(SENSITIVITY_UNITS):
            raise ValueError(f"sensitivities must be exactly {sorted(SENSITIVITY_UNITS)}, got {sorted(sensitivities)}")
        rows = part.stop - part.start
        wrong = [name for name, array in sensitivities.items() if np.shape(array) != np.shape(signal)]
        if wrong or np.shape(signal) != (rows, self.shape[2]):
            raise ValueError(f"signal and sensitivities {', '.join(wrong)} must be ({rows}, {self.shape[2]})")
        targets = [(self.signal, signal)] + [(self.sensitivity[name], array)
                                             for name, array in sensitivities.items()]
        n_t2 = self.shape[1]
        start = part.start
        while start < part.stop:  # one run per T1 row the voxels touch
            row, first = divmod(start, n_t2)
            stop = min(part.stop, (row + 1) * n_t2)
            pieces = slice(start - part.start, stop - part.start)
            for dataset, array in targets:
                dataset[row, first: first + stop - start] = array[pieces]
            start = stop


@contextmanager
def simulation_writer(path: str | os.PathLike, shape: tuple, attrs: Mapping[str, Any]) -> Iterator[SimulationWriter]:
    """Open a simulation file of ``shape`` (n_t1, n_t2, n_readouts) for tile-wise writing;
    written under a temporary name and renamed when the block ends without error."""
    non_si = [name for name in attrs if name.endswith(("_ms", "_mm", "_us"))]
    if non_si:
        raise ValueError(f"simulation attributes are SI (e.g. tr_s), not {', '.join(non_si)}")
    header = files.output_header(SIMULATION_FORMAT, SIMULATION_VERSION, attrs)
    # streamed to disk tile by tile (not files.hdf5_output, which holds the file in memory: a
    # 64² × 1000-readout simulation took 503 MB instead of 183 MB)
    with files.atomic_output(path) as temporary, h5py.File(temporary, "w") as file:
        files.write_attributes(file, header)
        yield SimulationWriter(file, shape)


def read_simulation(path: str | os.PathLike) -> dict[str, Any]:
    """Read a simulation file: ``{"signal": …, "sensitivity": {"R1": …, …}, "attrs": {…}}``."""
    with files.open_hdf5(path) as file:
        files.check_format(file, SIMULATION_FORMAT, SIMULATION_VERSION)
        signal = files.dataset(file, "signal", "c", "complex")
        group = file.get("sensitivity")
        sensitivity = files.read_group(group)[0] if isinstance(group, h5py.Group) else {}
        attrs = files.root_attributes(file)
    missing = sorted(set(SENSITIVITY_UNITS) - set(sensitivity))
    if missing:
        raise InputError(f"{path}: the simulation file lacks {', '.join('/sensitivity/' + m for m in missing)}")
    return {"signal": signal, "sensitivity": sensitivity, "attrs": attrs}

