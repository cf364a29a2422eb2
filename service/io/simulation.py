"""The simulation file of ``blochmap simulate``: signals and sensitivities (docs/formats.md)."""

from __future__ import annotations

import os
from typing import Any, Mapping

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

    signal: complex (n_t1, n_t2, n_repetitions) [1, M0 = 1]; sensitivities: exactly ``R1``,
    ``R2`` [s], ``M0``, ``B1`` [1] (dS/dp, same shape); attrs in SI units, named with their
    unit (``tr_s``, ``t1_s``, …; ``flip_angle_deg`` is the one degree value); None values are
    omitted.
    """
    signal = np.asarray(signal)
    if not np.iscomplexobj(signal) or signal.ndim != 3:
        raise ValueError(f"signal must be complex (n_t1, n_t2, n_repetitions), got {signal.dtype} {signal.shape}")
    if set(sensitivities) != set(SENSITIVITY_UNITS):
        raise ValueError(f"sensitivities must be exactly {sorted(SENSITIVITY_UNITS)}, got {sorted(sensitivities)}")
    arrays = {name: np.asarray(values) for name, values in sensitivities.items()}
    wrong = [name for name, array in arrays.items() if array.shape != signal.shape]
    if wrong:
        raise ValueError(f"sensitivities {', '.join(wrong)} do not have the signal's shape {signal.shape}")
    non_si = [name for name in attrs if name.endswith(("_ms", "_mm", "_us"))]
    if non_si:
        raise ValueError(f"simulation attributes are SI (e.g. tr_s), not {', '.join(non_si)}")
    header = files.output_header(SIMULATION_FORMAT, SIMULATION_VERSION, attrs)
    with files.atomic_output(path) as temporary, h5py.File(temporary, "w") as file:
        files.write_attributes(file, header)
        file.create_dataset("signal", data=signal).attrs["units"] = SIGNAL_UNITS
        group = file.create_group("sensitivity")
        for name, array in arrays.items():
            group.create_dataset(name, data=array).attrs["units"] = SENSITIVITY_UNITS[name]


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

