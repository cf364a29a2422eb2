"""Simulate a sequence for a grid of T1 × T2 and write signals and sensitivities to HDF5.

Output (HDF5): /signal complex (nT1, nT2, readouts) = Mx + i·My at each readout with M0 = 1;
/sensitivity/R1, /sensitivity/R2 [s] (derivatives with respect to R1 = 1/T1, R2 = 1/T2 in 1/s),
/sensitivity/M0, /sensitivity/B1 (relative B1), same shape; the sequence parameters as
attributes in SI units (tr_s, te_s, rf_duration_s, ..., flip_angle_deg).

The sequence is the built-in --seq with its options, or --seq-file (TOML/JSON, docs/physics.md),
which defines TR, TE, the flip angles, the pulse and the repetitions: those options are refused
with it. Before the work the output path is checked (not an input, not a directory) and the
memory and disk space the grid needs are compared with what the machine has.

Example:
  blochmap simulate --seq ir-bssfp --tr 0.0045 --te 0.00225 --fa 45 --rf-duration 0.0009 \\
      --bwtp 3.5 --repetitions 500 --t1 0.5:2:4 --t2 0.1 -o out.h5
"""
from __future__ import annotations

import argparse
import math
import os
import resource
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.flip_angles import DEFAULT_HOLD, fa_sine_angles
from blochmap.service.units import PLAUSIBLE_FLIP_ANGLE, refuse_milliseconds, refuse_off_resonance
from blochmap.solver import protocols
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import DEFAULT_BWTP, DEFAULT_WINDOW, MAX_BWTP, PulseShape
from blochmap.solver.simulate import PATHS, simulate_tiles
from blochmap.solver.slice_profile import SliceProfile

SEQUENCES = ("ir-bssfp", "bssfp", "flash", "ir-flash", "phase-cycled-bssfp")
SEQUENCE_DEFAULTS = {"seq": "ir-bssfp", "tr": 0.0045, "te": 0.00225, "fa": 45.0,
                     "rf_duration": 0.0009, "bwtp": DEFAULT_BWTP, "rf_window": DEFAULT_WINDOW,
                     "repetitions": 500}
"""The built-in sequence's values [s, deg, 1] of the options not given."""
SEQUENCE_OPTIONS = {"seq": "--seq", "tr": "--tr", "te": "--te", "fa": "--fa",
                    "fa_sine": "--fa-sine", "rf_duration": "--rf-duration", "bwtp": "--bwtp",
                    "rf_window": "--rf-window", "repetitions": "--repetitions"}
"""The options (argparse dest → name) a sequence file defines; refused together with it."""


@dataclass(frozen=True)
class ValueRange:
    """``--t1``/``--t2``: one value, or ``count`` values from ``low`` to ``high`` [s],
    endpoints included; kept as three numbers until the sizes are checked."""

    low: float
    high: float
    count: int = 1

    def values(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.count)


def value_range(text: str) -> ValueRange:
    """'1.0' → one value; 'min:max:N' → N values from min to max, endpoints included (a
    descending grid when min > max, as the help says)."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            return ValueRange(float(parts[0]), float(parts[0]))
        if len(parts) == 3:
            low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
            if count < 1:
                raise argparse.ArgumentTypeError(f"{text!r}: N (the number of values) must be "
                                                 f"at least 1, got {count}")
            return ValueRange(low, high, count)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor min:max:N")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap simulate``."""
    add_sequence_arguments(parser, seq_file_option=True)
    tissue = parser.add_argument_group(
        "tissue (one value or min:max:N: N values, both ends included; min > max runs the grid "
        "downwards)")
    tissue.add_argument("--t1", type=value_range, default=ValueRange(1.0, 1.0),
                        help="T1 [s] (default 1.0)")
    tissue.add_argument("--t2", type=value_range, default=ValueRange(0.1, 0.1),
                        help="T2 [s] (default 0.1)")
    tissue.add_argument("--b1", type=float, default=1.0,
                        help="relative B1 (flip-angle scale) (default %(default)s)")
    tissue.add_argument("--off-resonance", type=float, default=0.0, metavar="RAD_PER_S",
                        help="off-resonance Δω [rad/s] (default %(default)s); Δω = 2π·Δf, "
                             "where phantom, crb (--off-resonance-hz) and B0 maps take Δf in Hz")
    add_profile_arguments(parser)
    parser.add_argument("--path", choices=PATHS, default="reuse",
                        help="reuse: block propagators (fast); direct: integrate every block "
                             "(default %(default)s)")
    parser.add_argument("-o", "--output", required=True, help="output HDF5 file")


def add_sequence_arguments(parser: argparse.ArgumentParser, seq_file_option: bool) -> None:
    """The sequence options (shared with ``blochmap crb``); ``--seq-file`` if `seq_file_option`.

    Their argparse default is None (so that a sequence file can refuse them); the built-in
    values are :data:`SEQUENCE_DEFAULTS` (:func:`sequence_arguments`)."""
    seq = parser.add_argument_group("sequence (times in seconds, flip angle in degrees)")
    default = SEQUENCE_DEFAULTS
    seq.add_argument("--seq", choices=SEQUENCES,
                     help=f"sequence type (default {default['seq']})")
    if seq_file_option:
        seq.add_argument("--seq-file", help="TOML/JSON sequence file instead of --seq and the "
                                            "options below (docs/physics.md)")
    seq.add_argument("--tr", type=float, help=f"repetition time TR [s] (default {default['tr']})")
    seq.add_argument("--te", type=float,
                     help=f"echo time TE from TR start [s] (default {default['te']})")
    seq.add_argument("--fa", type=float, help=f"flip angle [deg] (default {default['fa']:g})")
    seq.add_argument("--fa-sine", metavar="AMPLITUDE,PERIOD[,HOLD]", default=None,
                     help="variable flip angles of --seq ir-bssfp/bssfp as in blochmap phantom: "
                          "fa + AMPLITUDE*sin(2 pi n/PERIOD) [deg], each held for HOLD TRs "
                          f"(default {DEFAULT_HOLD}); default: constant fa")
    seq.add_argument("--rf-duration", type=float,
                     help=f"RF pulse duration [s] (default {default['rf_duration']})")
    seq.add_argument("--bwtp", type=float,
                     help=f"time-bandwidth product of the sinc (default {default['bwtp']})")
    seq.add_argument("--rf-window", type=float,
                     help=f"Hamming window parameter a (default {default['rf_window']})")
    seq.add_argument("--repetitions", type=int,
                     help=f"number of TRs (default {default['repetitions']}); phase-cycled-bssfp: "
                          "TRs per train, 4 trains with RF phase increments pi, 0, pi/2, 3pi/2, "
                          "10 s of free recovery between them (4 x repetitions readouts)")
    seq.add_argument("--hard-pulses", action="store_true",
                     help="make every pulse instantaneous (same TR/TE timing; also with a "
                          "sequence file)")


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    """The slice-profile options (shared with ``blochmap crb``)."""
    profile = parser.add_argument_group("slice profile")
    profile.add_argument("--spins", type=int, default=1,
                         help="isochromats across the slice (flip angle from the pulse profile) "
                              "(default %(default)s)")
    profile.add_argument("--slice-thickness", type=float, default=0.005, metavar="M",
                         help="nominal slice thickness [m] (isochromats span ±thickness; "
                              "the profile depends on z/thickness only, so this labels the "
                              "positions recorded and does not change the signals) "
                              "(default %(default)s)")
    profile.add_argument("--kss", type=float, default=None,
                         help="constant slice-profile flip-angle factor k_ss instead of --spins "
                              "(default: none, i.e. 1 with one spin; the file records 1)")


def sequence_arguments(args, seq_file) -> argparse.Namespace:
    """A copy of ``args`` with :data:`SEQUENCE_DEFAULTS` for the sequence options not given;
    with a sequence file ``seq_file``, InputError naming every sequence option given."""
    given = [option for dest, option in SEQUENCE_OPTIONS.items() if getattr(args, dest) is not None]
    if seq_file is not None and given:
        several = len(given) > 1
        raise InputError(f"{seq_file}: the sequence file defines the sequence; {', '.join(given)} "
                         f"{'apply' if several else 'applies'} to a built-in --seq only, "
                         f"remove {'them' if several else 'it'}")
    defaults = {dest: value for dest, value in SEQUENCE_DEFAULTS.items()
                if getattr(args, dest) is None}
    return argparse.Namespace(**{**vars(args), **defaults})


def sequence_from_args(args, seq_file=None):
    """The sequence of ``seq_file`` or of the built-in ``--seq`` options (degrees → rad);
    ``args`` as returned by :func:`sequence_arguments`."""
    if seq_file is not None:
        from blochmap.service import io

        sequence = io.read_sequence_file(seq_file)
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
        for value in (values.low, values.high):
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"--{name} must be positive seconds, got {value}")
        refuse_milliseconds(f"--{name}", max(values.low, values.high), name.upper())
    if not (math.isfinite(args.b1) and args.b1 > 0):
        raise InputError(f"--b1 must be positive, got {args.b1}")
    if not math.isfinite(args.off_resonance):
        raise InputError(f"--off-resonance must be a finite number of rad/s, "
                         f"got {args.off_resonance}")
    refuse_off_resonance(f"--off-resonance {args.off_resonance:g} rad/s",
                         args.off_resonance / (2 * math.pi))
    if args.seq_file is None:
        check_sequence_args(args)
    check_profile_args(args)


def check_sequence_args(args) -> None:
    """InputError for a built-in sequence option out of its range (finite numbers; a flip angle
    in (0, 360) degrees; at least one repetition); ``args`` with the defaults filled in."""
    if not np.isfinite(args.fa) or not 0 < args.fa < 360:
        raise InputError(f"--fa must be a flip angle in degrees in (0, 360), got {args.fa}")
    if args.repetitions < 1:
        raise InputError(f"--repetitions must be >= 1, got {args.repetitions}")
    for option, value, zero, what in (("--tr", args.tr, False, "positive seconds"),
                                      ("--te", args.te, True, "seconds >= 0"),
                                      ("--rf-duration", args.rf_duration, True, "seconds >= 0"),
                                      ("--bwtp", args.bwtp, False, "a positive number")):
        if not (math.isfinite(value) and (value > 0 or (zero and value == 0))):
            raise InputError(f"{option} must be {what}, got {value}")
    if not (math.isfinite(args.rf_window) and 0 <= args.rf_window < 1):
        raise InputError(f"--rf-window must lie in [0, 1), got {args.rf_window}")
    if args.bwtp > MAX_BWTP:
        raise InputError(f"--bwtp must be at most {MAX_BWTP:g}, got {args.bwtp:g}")
    if args.fa < PLAUSIBLE_FLIP_ANGLE:  # likely radians
        print(f"blochmap: warning: --fa {args.fa:g}° is tiny; flip angles are in degrees, not "
              "radians", file=sys.stderr)
    if "bssfp" in args.seq and args.tr > protocols.LONGEST_BSSFP_TR:  # likely milliseconds
        print(f"blochmap: warning: --tr {args.tr:g} s is long for {args.seq} (TRs of a few ms); "
              "--tr and --te are in seconds, not milliseconds", file=sys.stderr)


def check_profile_args(args) -> None:
    """InputError for a slice-profile option out of its range."""
    if args.spins < 1:
        raise InputError(f"--spins must be a whole number >= 1, got {args.spins}")
    if not (math.isfinite(args.slice_thickness) and args.slice_thickness > 0):
        raise InputError(f"--slice-thickness must be positive metres, got {args.slice_thickness}")
    if args.kss is not None and not (math.isfinite(args.kss) and args.kss > 0):
        raise InputError(f"--kss must be a positive factor, got {args.kss}")


# --- sizes: checked before the work -----------------------------------------------------------

COMPLEX_BYTES = 16
SENSITIVITY_BYTES = len(Param) * COMPLEX_BYTES
"""Per voxel and readout: the (4, V, n) complex sensitivities (the signal is the M0 row)."""
OUTPUT_BYTES = (1 + len(Param)) * COMPLEX_BYTES
"""Per voxel and readout in the simulation file: the signal and the 4 sensitivities."""
GRID_BYTES_PER_VOXEL = 80  #: the T1 × T2 grid and the tissue arrays (measured: 73)
BLOCK_BYTES = 150  #: one sequence block in memory, with the simulation plan (measured: 115–125)
BLOCKS_PER_REPETITION = 5  #: pulse, free precession, readout, free precession (, spoiler)
PROPAGATOR_BYTES = 4 * 13 * 13 * 8
"""Per voxel (isochromat) and distinct block: its cached propagators (full and (y, z) plane
forms, the phase-0 pulse it is rotated from, its composed segment), float64."""


@dataclass(frozen=True)
class Workload:
    """The sizes that decide the memory of a simulation."""

    voxels: int
    readouts: int
    blocks: int
    distinct_blocks: int = 0
    """Distinct blocks that occur more than once (their propagators are cached; a block used
    once, e.g. each pulse of a variable flip-angle train, is integrated directly); 0 before
    the sequence is built (unknown)."""
    spins: int = 1  #: isochromats per voxel

    @classmethod
    def of(cls, sequence, voxels: int, profile: SliceProfile | None) -> "Workload":
        repeated = sum(1 for count in Counter(sequence.blocks).values() if count > 1)
        return cls(voxels, sequence.n_readouts, len(sequence.blocks), repeated,
                   profile.size if profile is not None else 1)

    def memory(self, tile_voxels: int) -> int:
        """Bytes of the grid, the sequence, and one tile of ``tile_voxels`` voxels (simulated
        into a (4, tile, n) buffer, with isochromat records when spins > 1, and the cached
        propagators of its distinct blocks)."""
        tile = min(tile_voxels, self.voxels)
        isochromats = self.spins * tile
        records = isochromats if self.spins > 1 else 0
        return (GRID_BYTES_PER_VOXEL * self.voxels + BLOCK_BYTES * self.blocks
                + SENSITIVITY_BYTES * self.readouts * (tile + records)
                + PROPAGATOR_BYTES * isochromats * self.distinct_blocks)


def builtin_workload(args, voxels: int) -> Workload:
    """The workload of the built-in ``--seq`` options, before the sequence is built."""
    trains = 4 if args.seq == "phase-cycled-bssfp" else 1
    readouts = trains * args.repetitions
    spins = args.spins if args.kss is None else 1
    return Workload(voxels, readouts, BLOCKS_PER_REPETITION * readouts, 0, spins)


def size_text(size: float) -> str:
    """'745 GiB', '2.97 GiB', '1.2 TiB': bytes for a message."""
    for unit, power in (("TiB", 40), ("GiB", 30)):
        if size >= 2 ** power:
            return f"{size / 2 ** power:.3g} {unit}"
    return f"{size / 2 ** 20:.3g} MiB"


def available_memory() -> int:
    """Bytes this process may still allocate: MemAvailable of /proc/meminfo (else the physical
    memory), at most what the address-space limit (``ulimit -v``) leaves."""
    available = _meminfo_available()
    if available is None:
        available = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    limit = resource.getrlimit(resource.RLIMIT_AS)[0]
    if limit != resource.RLIM_INFINITY:
        available = min(available, limit - _address_space())
    return max(0, available)


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _address_space() -> int:
    """Bytes of address space the process uses now (what ``ulimit -v`` counts)."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def check_memory(needed: int, what: str, advice: str) -> None:
    """InputError unless ``needed`` bytes are available (:func:`available_memory`)."""
    available = available_memory()
    if needed > available:
        raise InputError(f"{what} needs about {size_text(needed)} of memory but "
                         f"{size_text(available)} are available; {advice}")


def out_of_memory(what: str, advice: str) -> InputError:
    """The one line for a MemoryError during the work."""
    return InputError(f"{what}: out of memory ({size_text(available_memory())} available now); "
                      f"{advice}")


# --- the command ------------------------------------------------------------------------------

TILE_BYTES = 64 * 2 ** 20  #: one tile's signals and sensitivities in memory (written, then reused)
ADVICE = "simulate fewer T1/T2 values, repetitions or --spins"


def _tile_size(n_readouts: int) -> int:
    """Voxels per tile: bounded memory for any grid, and large enough CVODE systems."""
    return max(64, TILE_BYTES // (4 * 16 * n_readouts))


def _check_sizes(workload: Workload, what: str, output=None) -> None:
    """Memory of the simulation and, with ``output``, the disk space of its file."""
    per_tile = max(1, _tile_size(workload.readouts) // workload.spins)
    check_memory(workload.memory(per_tile), what, ADVICE)
    if output is not None:
        needed = OUTPUT_BYTES * workload.voxels * workload.readouts
        folder = Path(output).resolve().parent
        free = shutil.disk_usage(folder).free
        if needed > free:
            raise InputError(f"{output}: {what} writes about {size_text(needed)} but {folder} has "
                             f"{size_text(free)} free; {ADVICE}")


def run(args) -> int:
    """Check the output path, the options and the sizes; run the simulation; write the file."""
    from blochmap.service.io import files

    files.check_outputs({"-o": args.output}, [args.seq_file])
    args = sequence_arguments(args, args.seq_file)
    _check(args)
    voxels = args.t1.count * args.t2.count
    what = f"simulating {args.t1.count}×{args.t2.count} tissues"
    if args.seq_file is None:
        _check_sizes(builtin_workload(args, voxels), f"{what} × {args.repetitions} TRs")
    try:
        try:
            sequence = sequence_from_args(args, args.seq_file)
            profile = profile_from_args(args, sequence)
        except ValueError as error:
            raise InputError(str(error)) from None
        what += f" × {sequence.n_readouts} readouts"
        _check_sizes(Workload.of(sequence, voxels, profile), what, args.output)
        return _simulate(args, sequence, profile)
    except MemoryError:
        raise out_of_memory(what, ADVICE) from None


def _simulate(args, sequence, profile) -> int:
    t1, t2 = np.meshgrid(args.t1.values(), args.t2.values(), indexing="ij")
    tissue = Tissue.from_times(t1.ravel(), t2.ravel(), 1.0, args.b1, args.off_resonance)
    shape = (args.t1.count, args.t2.count, sequence.n_readouts)
    attrs = dict(sequence.meta(), sequence=sequence.name, t1_s=args.t1.values(),
                 t2_s=args.t2.values(), b1=args.b1, off_resonance_rad_per_s=args.off_resonance,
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
