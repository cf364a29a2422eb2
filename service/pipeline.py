"""Reconstruction job: reconstruct every slice, then write the maps file (and quick-looks).

Shared by ``blochmap reconstruct``, ``blochmap demo`` and the watched-folder service.  Every
``idx.slice`` is its own 2D problem; several slices give (n_slices, ny, nx) maps in slice
order.  Under MPI with one slice the Bloch model and the Fourier normal FᴴF are distributed
(workers/); with several slices, whole slices are spread over the ranks (``slice_runner``).
"""
from __future__ import annotations

import json
import os
import time
from typing import NamedTuple

import numpy as np

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.service.reconstruct import Reconstruction, check_input, reconstruct, stderr_log


def stacked_maps(results: list[Reconstruction]) -> dict:
    """One slice: its maps; several: every map stacked along a new first (slice) axis."""
    if len(results) == 1:
        return results[0].maps
    return {name: np.stack([result.maps[name] for result in results]) for name in results[0].maps}


def result_attributes(results: list[Reconstruction], config, raw, seconds: float,
                      protocol_file=None, command: str | None = None, notes=()) -> dict:
    """The maps file's attributes: config, protocol used, residuals and timings per
    Gauss-Newton step ((n_slices, n_steps) for several slices), receiver phase, prewhitening,
    convergence, the wall time `seconds` of all slices (under MPI less than their sum) and the
    notes of the reading (the raw data's, then `notes`, e.g. how a measured map was placed)."""
    def per_step(name):
        values = [[getattr(report, name) for report in result.reports] for result in results]
        return values[0] if len(results) == 1 else values

    conventions = sorted({result.receiver_phase for result in results})
    return {"config": config.to_dict(), "residual": per_step("residual"),
            "time_per_step": per_step("seconds"), "source": raw.source,
            "seconds": float(seconds),
            "protocol": json.dumps({**raw.protocol.table(), "receiver_phase": ",".join(conventions)},
                                   sort_keys=True),
            "protocol_file": None if protocol_file is None else str(protocol_file),
            "receiver_phase": conventions[0] if len(conventions) == 1 else ",".join(conventions),
            "prewhitened": bool(all(result.prewhitened for result in results)),
            "converged": bool(all(result.converged for result in results)),
            "gauss_newton_steps": int(config.gauss_newton_steps),
            "preconditioner": config.inner_preconditioner,
            "n_slices": len(results), "slice_indices": np.asarray(raw.slice_indices, np.int64),
            "command": command, "working_directory": os.getcwd(),
            "notes": json.dumps([*raw.notes, *notes])}


class FixedMaps(NamedTuple):
    """Measured maps a slice is reconstructed with (None: not given): relative B1 [1] and the
    off-resonance Δf [Hz], each (ny, nx), or (n_slices, ny, nx) for multi-slice data."""

    b1: np.ndarray | None = None
    b0: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    """How the maps were read (a NIfTI map placed by its affine), logged and stored as notes."""

    def of_slice(self, position: int, n_slices: int) -> "FixedMaps":
        """The maps of the slice at `position` of `n_slices`: a 2D map serves every slice."""
        def one(values, name):
            if values is None or np.ndim(values) == 2:
                return values
            if len(values) != n_slices:
                raise InputError(f"the {name} map has {len(values)} slices, the data {n_slices}")
            return values[position]
        return FixedMaps(one(self.b1, "B1"), one(self.b0, "B0"))


def labelled(log, source: str):
    """``log`` with every line that does not begin with ``source`` (a slice's "FILE (slice k)")
    prefixed by it: the progress lines of several slices, which interleave under MPI, say
    whose they are."""
    return lambda line: log(line if line.startswith(source) else f"{source}: {line}")


def reconstruct_one_slice(raw, config, fixed=FixedMaps()) -> Reconstruction | InputError:
    """The serial reconstruction of one slice (the job every MPI rank runs for multi-slice
    data, workers/slices.py), its lines labelled with the slice (:func:`labelled`). A problem
    with the user's input is returned, not raised, so that rank 0 reports it as one line with
    exit status 2, as without MPI."""
    try:
        return reconstruct(raw, config, log=labelled(stderr_log, raw.source), b1_map=fixed.b1,
                           b0_map=fixed.b0)
    except InputError as error:
        return error


def reconstruct_slices(raw, config, log, fixed=FixedMaps(), bloch_factory=None,
                       normal_factory=None, slice_runner=None) -> list[Reconstruction]:
    """A Reconstruction per slice (ascending idx.slice), with the measured maps `fixed`.

    ``slice_runner(slices, config, fixed_maps)``, if given and there are several slices, runs
    them (e.g. spread over MPI ranks); default: one after the other in this process.
    """
    for note in (*raw.notes, *fixed.notes):
        log(f"{raw.source}: note: {note}")
    indices = raw.slice_indices
    kwargs = {} if bloch_factory is None else {"bloch_factory": bloch_factory}
    if len(indices) == 1:
        one = fixed.of_slice(0, 1)
        return [reconstruct(raw, config, log=log, b1_map=one.b1, b0_map=one.b0,
                            normal_factory=normal_factory, **kwargs)]
    per_slice = [fixed.of_slice(position, len(indices)) for position in range(len(indices))]
    slices = [raw.slice_data(index) for index in indices]
    for data in slices:  # a bad slice is refused before the others are reconstructed
        check_input(data, config)
    log(f"{raw.source}: {len(indices)} slices ({', '.join(map(str, indices))}), each its own 2D problem")
    if slice_runner is not None:
        results = slice_runner(slices, config, per_slice)
        for result in results:
            if isinstance(result, InputError):
                raise result
        return results
    return [reconstruct(data, config, log=labelled(log, data.source), b1_map=maps.b1,
                        b0_map=maps.b0, normal_factory=normal_factory, **kwargs)
            for data, maps in zip(slices, per_slice)]


def run_reconstruction(raw, config, output, b1_map=None, png=None, log=None, bloch_factory=None,
                       normal_factory=None, slice_runner=None, nifti=None, protocol_file=None,
                       command=None, b0_map=None, map_notes=()):
    """Reconstruct ``raw`` and write ``output`` (and a PNG quick-look and NIfTI maps when asked).

    ``bloch_factory`` / ``normal_factory``: see :func:`blochmap.service.reconstruct.reconstruct`
    (None: the single-process defaults); ``slice_runner``: see :func:`reconstruct_slices`;
    ``map_notes``: how the measured maps were read, logged and stored with the raw data's notes.
    Returns the list of per-slice Reconstructions.
    """
    log = log or stderr_log
    start = time.perf_counter()
    results = reconstruct_slices(raw, config, log, FixedMaps(b1_map, b0_map, tuple(map_notes)),
                                 bloch_factory, normal_factory, slice_runner)
    maps = stacked_maps(results)
    attrs = result_attributes(results, config, raw, time.perf_counter() - start, protocol_file,
                              command, map_notes)
    io.write_maps(output, maps, attrs)
    log(f"wrote {output} ({attrs['seconds']:.1f} s)")
    if not attrs["converged"]:  # the cause was logged per slice (service/reconstruct.py)
        log(f"blochmap: warning: {output}: not converged (stored as converged = false)")
    if png:
        from blochmap.service.quicklook import write_quicklook

        (fov_y, fov_x), (ny, nx) = raw.fov, raw.image_shape
        write_quicklook(png, maps, pixel_aspect=(fov_y / ny) / (fov_x / nx))
        log(f"wrote {png}")
    if nifti:
        from blochmap.service.io import nifti as nifti_io

        for path in nifti_io.write_maps_nifti(nifti, maps, raw, log):
            log(f"wrote {path}")
    return results
