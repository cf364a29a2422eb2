"""Which parameters does a sequence encode? Cramér–Rao bounds of T1, T2, M0 (and B1) per voxel.

For every voxel (T1, T2 pairs, or all combinations with --grid) the sequence is simulated with
its sensitivities and the Fisher information of θ = (T1, T2, M0[, B1]) is computed for complex
Gaussian noise: every readout carries noise of standard deviation σ (--noise) in its real AND
in its imaginary part, F = (2/σ²)·Re(JᴴJ) with J = ∂signal/∂θ. Printed per voxel: the
Cramér–Rao bound sqrt(diag F⁻¹) of each parameter [s for T1, T2; M0's unit; 1 for B1] and
relative to its value, and the smallest singular value of the normalised Jacobian (each
column divided by its norm; independent of σ and M0): about 0.3–0.5 for well-separated
sensitivities, below 1e-3 when some parameter combination is (nearly) not encoded; the
direction it names is then listed as relative parameter changes. A bound shown as
"not encoded" has a component along an exactly null direction (infinite bound).

Without --b1, B1 is known (--b1-value) and not estimated. --frame N bins N consecutive
readouts into one frame (their mean after RF-phase demodulation, noise σ/√N), as the
reconstruction's frame model does; docs/reconstruction.md's identifiability table is on frames
of 20. Sequence: SEQ-FILE (TOML/JSON, the format of blochmap simulate --seq-file) or the
built-in --seq options (the file defines the sequence: --seq, --tr, … are refused with it).
Before the work --csv is checked (not the sequence file, not a directory) and the memory the
bounds need is compared with what the machine has. Units: seconds; flip angles in degrees.

Example:
  blochmap crb --seq ir-bssfp --repetitions 600 --hard-pulses --fa 45 --fa-sine 25,300,1 \\
      --t1 0.819,1.131,1.428 --t2 0.054,0.131,0.226 --b1 --noise 0.01 --csv crb.csv
"""
from __future__ import annotations

import argparse
import csv
import io as text_io
import math
import sys
from pathlib import Path

import numpy as np

from blochmap.service import atomic
from blochmap.service.errors import InputError
from blochmap.service.simulate_command import (COMPLEX_BYTES, SENSITIVITY_BYTES, Workload,
                                               add_profile_arguments, add_sequence_arguments,
                                               builtin_workload, check_memory,
                                               check_profile_args, check_sequence_args,
                                               out_of_memory, profile_from_args,
                                               sequence_arguments, sequence_from_args,
                                               value_range)
from blochmap.service.units import refuse_milliseconds, refuse_off_resonance
from blochmap.solver import crb
from blochmap.solver.bloch_model import binning_matrix
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.protocols import encoded_rates
from blochmap.solver.simulate import DEFAULT_TILE, simulate

UNITS = {crb.Estimated.T1: " [s]", crb.Estimated.T2: " [s]", crb.Estimated.M0: "",
         crb.Estimated.B1: ""}
CSV_UNITS = {crb.Estimated.T1: "_s", crb.Estimated.T2: "_s", crb.Estimated.M0: "",
             crb.Estimated.B1: ""}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap crb``."""
    parser.add_argument("seq_file", nargs="?", default=None, metavar="SEQ-FILE",
                        help="TOML/JSON sequence file (docs/physics.md); default: the --seq options")
    parser.add_argument("--seq-file", dest="seq_file_option", metavar="SEQ-FILE",
                        help="the same, as simulate and reconstruct take it")
    tissue = parser.add_argument_group("tissue (seconds)")
    tissue.add_argument("--t1", required=True, metavar="T1[,T1...]",
                        help="T1 values [s], comma-separated or min:max:N as in simulate")
    tissue.add_argument("--t2", required=True, metavar="T2[,T2...]",
                        help="T2 values [s], comma-separated or min:max:N")
    tissue.add_argument("--grid", action="store_true",
                        help="every T1 with every T2 (default: pairs; one value goes with all)")
    tissue.add_argument("--m0", type=float, default=1.0,
                        help="M0 [a.u., the unit of --noise] (default 1)")
    tissue.add_argument("--b1-value", type=float, default=1.0, metavar="B1",
                        help="relative B1 of the voxels (flip-angle scale; default 1)")
    tissue.add_argument("--off-resonance-hz", type=float, default=0.0, metavar="HZ",
                        help="off-resonance Δf of the voxels [Hz], known as with reconstruct "
                             "--b0-map (default 0)")
    tissue.add_argument("--b1", "--estimate-b1", dest="b1", action="store_true",
                        help="estimate B1 too (default: B1 known, not estimated; --estimate-b1 "
                             "as in reconstruct; B1's value is --b1-value)")
    parser.add_argument("--noise", type=float, default=0.01, metavar="SIGMA",
                        help="noise standard deviation per readout in the real and in the "
                             "imaginary part each, in M0's unit (default 0.01)")
    parser.add_argument("--frame", type=int, default=1, metavar="N",
                        help="readouts averaged per frame (RF-phase demodulated; default 1)")
    parser.add_argument("--csv", metavar="FILE", help="also write the results as CSV")
    add_sequence_arguments(parser, seq_file_option=False)
    add_profile_arguments(parser)


def times_list(text: str, option: str) -> np.ndarray:
    """'0.8,1.1' → [0.8, 1.1] [s], or 'min:max:N' → N values, endpoints included (as
    simulate's); InputError unless every value is a positive number."""
    try:
        if ":" in text:  # simulate's form, read by simulate's parser
            values = value_range(text).values()
        else:
            values = np.array([float(part) for part in text.split(",")])
    except argparse.ArgumentTypeError as error:
        raise InputError(f"{option} {error}") from None
    except ValueError:
        raise InputError(f"{option} takes comma-separated seconds, e.g. 0.8,1.1, or "
                         f"min:max:N, got {text!r}") from None
    if not np.all(np.isfinite(values) & (values > 0)):
        raise InputError(f"{option} must be positive seconds, got {text}")
    refuse_milliseconds(option, float(values.max()), option[2:].upper())
    return values


def voxel_lists(args) -> tuple[np.ndarray, np.ndarray, int]:
    """(--t1 values, --t2 values [s], number of voxels); InputError unless they pair up."""
    t1, t2 = times_list(args.t1, "--t1"), times_list(args.t2, "--t2")
    if args.grid:
        return t1, t2, t1.size * t2.size
    if t1.size != t2.size and 1 not in (t1.size, t2.size):
        raise InputError(f"--t1 has {t1.size} values and --t2 {t2.size}; give lists of equal "
                         "length (pairs), one value for all, or --grid for every combination")
    return t1, t2, max(t1.size, t2.size)


def voxel_times(t1: np.ndarray, t2: np.ndarray, grid: bool) -> tuple[np.ndarray, np.ndarray]:
    """(T1, T2) [s] of every voxel: pairs (a single value goes with all) or, with ``grid``, all
    combinations (T1 slowest)."""
    if grid:
        t1, t2 = np.meshgrid(t1, t2, indexing="ij")
        return t1.ravel(), t2.ravel()
    return np.broadcast_arrays(t1, t2)


def _check(args) -> None:
    for option, value in (("--noise", args.noise), ("--m0", args.m0),
                          ("--b1-value", args.b1_value)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{option} must be a positive number, got {value:g}")
    if not math.isfinite(args.off_resonance_hz):
        raise InputError(f"--off-resonance-hz must be a finite frequency in Hz, got "
                         f"{args.off_resonance_hz:g}")
    refuse_off_resonance("--off-resonance-hz", args.off_resonance_hz)
    if args.frame < 1:
        raise InputError(f"--frame must be a whole number of readouts >= 1, got {args.frame}")
    if args.seq_file is None:
        check_sequence_args(args)
    check_profile_args(args)


ADVICE = "give fewer voxels, repetitions or --spins, or a larger --frame"


def memory(workload: Workload, n_parameters: int, frame: int) -> int:
    """Bytes of the bounds: the simulation (its whole (4, V, n) sensitivities and a tile of
    DEFAULT_TILE isochromats), the Jacobian (V, n, P) complex with its T1/T2 columns; with
    frames F, the binning (F, n) twice and the frame Jacobian (V, F, P); the stacked real
    Jacobian (V, 2·samples, P), its normalised copy and the SVD's factor."""
    voxels, readouts = workload.voxels, workload.readouts
    frames = math.ceil(readouts / frame) if frame > 1 else 0
    binned = (2 * COMPLEX_BYTES * frames * readouts
              + COMPLEX_BYTES * voxels * frames * n_parameters)
    samples = frames or readouts
    return (workload.memory(max(1, DEFAULT_TILE // workload.spins))
            + SENSITIVITY_BYTES * voxels * readouts
            + COMPLEX_BYTES * voxels * readouts * (n_parameters + 2) + binned
            + 3 * 8 * voxels * 2 * samples * n_parameters)


def _binning(sequence, frame: int) -> np.ndarray | None:
    """Frames of ``frame`` consecutive readouts (the last may be shorter), or None for 1."""
    if frame == 1:
        return None
    if frame > sequence.n_readouts:
        raise InputError(f"--frame {frame} is more than the sequence's {sequence.n_readouts} "
                         "readouts")
    frame_of_readout = np.arange(sequence.n_readouts) // frame
    return binning_matrix(frame_of_readout, int(frame_of_readout[-1]) + 1,
                          sequence.receiver_phases())


def compute(args):
    """(sequence, CramerRao) of the command-line options; InputError for bad input, for sizes
    beyond the available memory (checked before the work) and for running out of it."""
    _one_sequence_file(args)
    args = sequence_arguments(args, args.seq_file)
    _check(args)
    t1, t2, voxels = voxel_lists(args)
    parameters = crb.parameters_for(args.b1)
    what = f"the bounds of {voxels} voxel{'s' if voxels > 1 else ''}"
    if args.seq_file is None:
        check_memory(memory(builtin_workload(args, voxels), len(parameters), args.frame),
                     f"{what} × {args.repetitions} TRs", ADVICE)
    times = voxel_times(t1, t2, args.grid)
    try:
        return _compute(args, *times, parameters, what)
    except MemoryError:
        raise out_of_memory(what, ADVICE) from None


def _compute(args, t1, t2, parameters, what):
    try:
        sequence = sequence_from_args(args, args.seq_file)
        profile = profile_from_args(args, sequence)
    except ValueError as error:
        raise InputError(str(error)) from None
    if Param.R2 not in encoded_rates(sequence):  # spoiled: reconstruct fixes T2, so do the bounds
        parameters = tuple(p for p in parameters if p != crb.Estimated.T2)
        print("blochmap: note: this spoiled sequence does not encode T2 (exp(−TE/T2) is one factor "
              "in every readout, which M0 absorbs); T2 is held fixed, as blochmap reconstruct "
              "does", file=sys.stderr)
    elif longer := int(np.count_nonzero(t2 > t1)):  # computed as asked: a study of the model
        print(f"blochmap: note: T2 > T1 in {longer} of the {t1.size} voxels, which no tissue "
              "has (T2 ≤ T1); check --t1 and --t2", file=sys.stderr)
    check_memory(memory(Workload.of(sequence, t1.size, profile), len(parameters), args.frame),
                 f"{what} × {sequence.n_readouts} readouts", ADVICE)
    binning = _binning(sequence, args.frame)
    tissue = Tissue.from_times(t1, t2, args.m0, args.b1_value, 2 * math.pi * args.off_resonance_hz)
    result = simulate(sequence, tissue, profile=profile)
    jacobian = crb.time_jacobian(result.sensitivity, tissue, parameters)
    if binning is not None:
        jacobian = crb.frame_jacobian(jacobian, binning)
    bounds = crb.cramer_rao(jacobian, crb.parameter_values(tissue, parameters), args.noise,
                            parameters)
    return sequence, bounds


def _bound_text(bound: float, relative: float) -> str:
    if not np.isfinite(bound):
        return "not encoded"
    return f"{bound:.3g} ({100 * relative:.3g} %)"


def _direction_text(direction: np.ndarray, parameters: tuple) -> str:
    """'+1 % T2, -0.52 % M0, …': the relative changes along ``direction`` (largest = +1 %)."""
    return ", ".join(f"{value:+.2g} % {p.name}" for p, value in zip(parameters, direction)
                     if abs(value) >= 0.005)


def tissue_times(args) -> tuple[np.ndarray, np.ndarray]:
    """(T1, T2) [s] of every voxel of the command line (also where T2 is not estimated)."""
    t1, t2, _ = voxel_lists(args)
    return voxel_times(t1, t2, args.grid)


def table(sequence, bounds: crb.CramerRao, args) -> str:
    """The readable table (one row per voxel) and the notes on weakly encoded voxels."""
    samples = "readouts" if args.frame == 1 else f"frames of {args.frame} readouts"
    count = bounds.values.shape[0]
    n_samples = math.ceil(sequence.n_readouts / args.frame)
    lines = [f"{sequence.name}: {n_samples} {samples}, {sequence.duration:.3g} s; noise σ = "
             f"{args.noise:g} per real/imaginary part of each readout; M0 = {args.m0:g}; "
             + (f"B1 = {args.b1_value:g} estimated" if args.b1 else
                f"B1 = {args.b1_value:g} known")
             + (f"; Δf = {args.off_resonance_hz:g} Hz known" if args.off_resonance_hz else "")
             + ("" if crb.Estimated.T2 in bounds.parameters else "; T2 known (not encoded)"),
             "CRB = Cramér–Rao bound (std of an unbiased estimate), absolute and relative; "
             "s_min = smallest singular value of the normalised Jacobian"]
    header = ["T1 [s]", "T2 [s]"] + [f"CRB {p.name}{UNITS[p]}" for p in bounds.parameters] \
        + ["s_min"]
    t1, t2 = tissue_times(args)
    rows = [[f"{t1[v]:g}", f"{t2[v]:g}"]
            + [_bound_text(bounds.bounds[v, k], bounds.relative[v, k])
               for k in range(len(bounds.parameters))]
            + [f"{bounds.smallest_singular_value[v]:.2g}"] for v in range(count)]
    widths = [max(len(row[c]) for row in [header, *rows]) for c in range(len(header))]
    lines += ["  ".join(cell.rjust(width) for cell, width in zip(row, widths))
              for row in [header, *rows]]
    for v in np.flatnonzero(bounds.smallest_singular_value < crb.WEAKLY_ENCODED):
        lines.append(f"voxel {v + 1} (T1 {t1[v]:g} s, T2 {t2[v]:g} s)"
                     f": (nearly) not encoded, s_min {bounds.smallest_singular_value[v]:.2g} < "
                     f"{crb.WEAKLY_ENCODED:g}; the signal barely changes along "
                     + _direction_text(bounds.weakest_direction[v], bounds.parameters))
    return "\n".join(lines) + "\n"


def csv_text(sequence, bounds: crb.CramerRao, args) -> str:
    """One CSV row per voxel: values, bounds, relative bounds, efficiency, s_min, direction."""
    names = [f"{p.name.lower()}{CSV_UNITS[p]}" for p in bounds.parameters]
    efficiency = bounds.efficiency(args.noise, sequence.duration)
    t1, t2 = tissue_times(args)
    columns = {"t1_s": t1, "t2_s": t2,
               "m0": np.full(len(bounds.values), args.m0),
               "b1": np.full(len(bounds.values), args.b1_value),
               "off_resonance_hz": np.full(len(bounds.values), args.off_resonance_hz)}
    for k, (p, name) in enumerate(zip(bounds.parameters, names)):
        columns[f"crb_{name}"] = bounds.bounds[:, k]
        columns[f"relative_crb_{p.name.lower()}"] = bounds.relative[:, k]
        columns[f"efficiency_{p.name.lower()}_per_sqrt_s"] = efficiency[:, k]
    columns["smallest_singular_value"] = bounds.smallest_singular_value
    for k, p in enumerate(bounds.parameters):
        columns[f"weakest_direction_{p.name.lower()}"] = bounds.weakest_direction[:, k]
    buffer = text_io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(zip(*(values.tolist() for values in columns.values())))
    return buffer.getvalue()


def _one_sequence_file(args) -> None:
    """The sequence file as SEQ-FILE or ``--seq-file`` (as simulate and reconstruct take it)
    in ``args.seq_file``; both at once is refused."""
    option = getattr(args, "seq_file_option", None)
    if option is None:
        return
    from blochmap.service.io import files

    if args.seq_file is not None and files.resolved(args.seq_file) != files.resolved(option):
        raise InputError(f"two sequence files: {args.seq_file} and --seq-file {option}; give "
                         "one")
    args.seq_file, args.seq_file_option = option, None


def run(args) -> int:
    """Check the CSV path, compute the bounds, print the table, write the CSV if asked."""
    from blochmap.service.io import files

    _one_sequence_file(args)
    files.check_outputs({"--csv": args.csv}, [args.seq_file])
    sequence, bounds = compute(args)
    print(table(sequence, bounds, args), end="")
    if args.csv:
        try:
            atomic.write_text(args.csv, csv_text(sequence, bounds, args))
        except OSError as error:
            raise InputError(f"{args.csv}: cannot write the CSV file ({error.strerror})") from None
    return 0
