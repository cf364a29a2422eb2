"""Simulate a sequence for a grid of T1 × T2 and write signals and sensitivities to HDF5.

Output (HDF5): /signal complex (nT1, nT2, repetitions) = Mx + i·My at each readout with M0 = 1;
/sensitivity/R1, /sensitivity/R2 [s] (derivatives with respect to R1 = 1/T1, R2 = 1/T2 in 1/s),
/sensitivity/M0, /sensitivity/B1 (relative B1), same shape; the sequence parameters as
attributes in SI units (tr_s, te_s, rf_duration_s, ..., flip_angle_deg).

Example:
  blochmap simulate --seq ir-bssfp --tr 0.0045 --te 0.00225 --fa 45 --rf-duration 0.0009 \\
      --bwtp 3.5 --repetitions 500 --t1 0.5:2:4 --t2 0.1 -o out.h5
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.flip_angles import DEFAULT_HOLD, fa_sine_angles
from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import PATHS, simulate_tiles
from blochmap.solver.slice_profile import SliceProfile

SEQUENCES = ("ir-bssfp", "bssfp", "flash", "ir-flash", "phase-cycled-bssfp")


def value_range(text: str) -> np.ndarray:
    """'1.0' → [1.0]; 'min:max:N' → N values from min to max, endpoints included."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            return np.array([float(parts[0])])
        if len(parts) == 3:
            low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
            if count < 1:
                raise ValueError
            return np.linspace(low, high, count)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor min:max:N")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap simulate``."""
    add_sequence_arguments(parser, seq_file_option=True)
    tissue = parser.add_argument_group("tissue (one value or min:max:N)")
    tissue.add_argument("--t1", type=value_range, default=value_range("1.0"), help="T1 [s]")
    tissue.add_argument("--t2", type=value_range, default=value_range("0.1"), help="T2 [s]")
    tissue.add_argument("--b1", type=float, default=1.0, help="relative B1 (flip-angle scale)")
    tissue.add_argument("--off-resonance", type=float, default=0.0, metavar="RAD_PER_S",
                        help="off-resonance Δω [rad/s]")
    add_profile_arguments(parser)
    parser.add_argument("--path", choices=PATHS, default="reuse",
                        help="reuse: block propagators (fast); direct: integrate every block")
    parser.add_argument("-o", "--output", required=True, help="output HDF5 file")


def add_sequence_arguments(parser: argparse.ArgumentParser, seq_file_option: bool) -> None:
    """The sequence options (shared with ``blochmap crb``); ``--seq-file`` if `seq_file_option`."""
    seq = parser.add_argument_group("sequence (times in seconds, flip angle in degrees)")
    seq.add_argument("--seq", choices=SEQUENCES, default="ir-bssfp", help="sequence type")
    if seq_file_option:
        seq.add_argument("--seq-file",
                         help="TOML/JSON sequence file instead of --seq (docs/physics.md)")
    seq.add_argument("--tr", type=float, default=0.0045, help="repetition time TR [s]")
    seq.add_argument("--te", type=float, default=0.00225, help="echo time TE from TR start [s]")
    seq.add_argument("--fa", type=float, default=45.0, help="flip angle [deg]")
    seq.add_argument("--fa-sine", metavar="AMPLITUDE,PERIOD[,HOLD]", default=None,
                     help="variable flip angles of --seq ir-bssfp/bssfp as in blochmap phantom: "
                          "fa + AMPLITUDE*sin(2 pi n/PERIOD) [deg], each held for HOLD TRs "
                          f"(default {DEFAULT_HOLD}); default: constant fa")
    seq.add_argument("--rf-duration", type=float, default=0.0009, help="RF pulse duration [s]")
    seq.add_argument("--bwtp", type=float, default=3.5, help="time-bandwidth product of the sinc")
    seq.add_argument("--rf-window", type=float, default=0.46, help="Hamming window parameter a")
    seq.add_argument("--repetitions", type=int, default=500, help="number of TRs")
    seq.add_argument("--hard-pulses", action="store_true",
                     help="make every pulse instantaneous (same TR/TE timing)")


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    """The slice-profile options (shared with ``blochmap crb``)."""
    profile = parser.add_argument_group("slice profile")
    profile.add_argument("--spins", type=int, default=1,
                         help="isochromats across the slice (flip angle from the pulse profile)")
    profile.add_argument("--slice-thickness", type=float, default=0.005, metavar="M",
                         help="nominal slice thickness [m] (isochromats span ±thickness)")
    profile.add_argument("--kss", type=float, default=None,
                         help="constant slice-profile flip-angle factor k_ss instead of --spins")


def sequence_from_args(args):
    """The sequence of ``args.seq_file`` or of the built-in ``--seq`` options (degrees → rad)."""
    if args.seq_file:
        if args.fa_sine is not None:
            raise InputError("--fa-sine applies to a built-in --seq, not to a sequence file")
        from blochmap.service import io

        sequence = io.read_sequence_file(args.seq_file)
    else:
        pulse = PulseShape("sinc", args.rf_duration, args.bwtp, args.rf_window)
        builder = protocols.BUILDERS[args.seq]
        sequence = builder(args.tr, args.te, _flip_angles(args), args.repetitions, pulse)
    return sequence.with_hard_pulses() if args.hard_pulses else sequence


def _flip_angles(args):
    """The flip angle [rad] of ``--fa``, or the per-TR train of ``--fa-sine``."""
    if args.fa_sine is None:
        return np.radians(args.fa)
    if args.seq not in ("ir-bssfp", "bssfp"):
        raise InputError(f"--fa-sine needs --seq ir-bssfp or bssfp, not {args.seq}")
    return np.radians(fa_sine_angles(args.fa_sine, args.fa, args.repetitions))


def profile_from_args(args, sequence):
    """The slice profile of ``--kss`` or ``--spins`` (None: one isochromat at the nominal angle)."""
    if args.kss is not None:
        if args.spins != 1:
            raise InputError("--kss and --spins are alternatives; give only one")
        return SliceProfile.constant(args.kss)
    if args.spins == 1:
        return None
    pulses = [b.shape for b in sequence.blocks if hasattr(b, "shape")]
    if not pulses:
        raise InputError("--spins needs a sequence with RF pulses")
    return SliceProfile.from_pulse(pulses[-1], args.spins, args.slice_thickness)


def _check(args) -> None:
    for name in ("t1", "t2"):
        values = getattr(args, name)
        if np.any(values <= 0):
            raise InputError(f"--{name} must be positive seconds, got {values.min()}")
    check_sequence_args(args)
    if args.b1 <= 0:
        raise InputError(f"--b1 must be positive, got {args.b1}")


def check_sequence_args(args) -> None:
    """InputError for a flip angle outside (0, 360) degrees or fewer than one repetition."""
    if not np.isfinite(args.fa) or not 0 < args.fa < 360:
        raise InputError(f"--fa must be a flip angle in degrees in (0, 360), got {args.fa}")
    if args.repetitions < 1:
        raise InputError(f"--repetitions must be >= 1, got {args.repetitions}")


TILE_BYTES = 64 * 2 ** 20  #: one tile's signals and sensitivities in memory (written, then reused)


def _tile_size(n_readouts: int) -> int:
    """Voxels per tile: bounded memory for any grid, and large enough CVODE systems."""
    return max(64, TILE_BYTES // (4 * 16 * n_readouts))


def run(args) -> int:
    """Run the simulation and write the output file."""
    _check(args)
    try:
        sequence = sequence_from_args(args)
        profile = profile_from_args(args, sequence)
    except ValueError as error:
        raise InputError(str(error)) from None
    t1, t2 = np.meshgrid(args.t1, args.t2, indexing="ij")
    tissue = Tissue.from_times(t1.ravel(), t2.ravel(), 1.0, args.b1, args.off_resonance)
    shape = (args.t1.size, args.t2.size, sequence.n_readouts)
    attrs = dict(sequence.meta(), sequence=sequence.name, t1_s=args.t1, t2_s=args.t2,
                 b1=args.b1, off_resonance_rad_per_s=args.off_resonance,
                 hard_pulses=bool(args.hard_pulses), spins=profile.size if profile else 1,
                 slice_thickness_m=args.slice_thickness, kss=args.kss or 1.0, path=args.path)
    from blochmap.service.io.simulation import simulation_writer

    start = time.perf_counter()
    with simulation_writer(args.output, shape, attrs) as writer:  # a bad path fails first
        for part, result in simulate_tiles(sequence, tissue, path=args.path, profile=profile,
                                           tile_size=_tile_size(sequence.n_readouts)):
            writer.write(part, result.signal, result.sensitivities())
            print(f"simulate: {part.stop}/{tissue.size} voxels, "
                  f"{time.perf_counter() - start:.1f} s", file=sys.stderr)
    print(f"simulate: wrote {args.output} ({shape[0]}×{shape[1]} tissues × {shape[2]} readouts)"
          f" in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0
