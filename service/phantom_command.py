"""Write a numerical tube phantom: raw multi-coil k-space and its truth (docs/phantom.md).

Nine tubes on a 3×3 grid with the thesis's gold-standard T1/T2 (or --t1/--t2), smooth analytic
coils, IR-bSSFP (or --sequence bssfp, ir-flash, flash) signals from blochmap's Bloch engine (or
--signals exact: matrix exponentials, independent of the engine); k-space computed analytically
from the discs (no inverse crime), complex Gaussian noise relative to the data RMS. The header
carries the protocol: sequence_type, TI, TR, TE, flip angle, RF pulse. Timing defaults per
family: bSSFP TR 4.5 ms, TE 2.25 ms, 45°, 0.9 ms sinc bwtp 3.5; FLASH TR 3 ms, TE 1.5 ms, 6°,
0.6 ms sinc bwtp 2.

Output: OUT.ismrmrd.h5 (ISMRMRD) and/or OUT.raw.h5 (blochmap native raw), and OUT.truth.h5 with
T1, T2 [s], M0, label, interior, coils, signals, B1 (the layout of the shared tubes24 truth).

With --fa-sine AMPLITUDE,PERIOD[,HOLD] the flip angle varies along the train,
alpha_n = fa + AMPLITUDE * sin(2 pi m / PERIOD) [deg], m = HOLD*floor(n/HOLD), n = 0 ...
repetitions-1: plateaus of HOLD TRs (default 50; each distinct angle costs one more pulse
integration in the reconstruction). Variable flip angles make B1 identifiable
(reconstruct --estimate-b1); the raw data carry the per-TR angles in their protocol.

Example:
  blochmap phantom -o tubes32 --size 32 --coils 4 --noise 0.01 \\
      --trajectory radial-multi-inversion --repetitions 300 --format both
  blochmap phantom -o vfa32 --trajectory radial-single-shot --repetitions 600 \\
      --fa 45 --fa-sine 25,300 --b1-gradient 2
  blochmap phantom -o flash32 --sequence ir-flash --trajectory radial-single-shot \\
      --repetitions 1000 --signals exact
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.service.flip_angles import DEFAULT_HOLD, fa_sine_angles
from blochmap.service.phantom import (SIGNAL_PATHS, THESIS_T1, THESIS_T2, TRAJECTORIES, LinearB1,
                                      PhantomSpec, SequenceSpec, make_phantom, make_slices)
from blochmap.service.units import refuse_milliseconds, refuse_off_resonance

FORMATS = ("ismrmrd", "native", "both")
SEQUENCES = {"ir-bssfp": "IR-bSSFP", "bssfp": "bSSFP", "ir-flash": "IR-FLASH", "flash": "FLASH"}
"""--sequence choices → the protocol's sequence_type."""
TRUTH_DESCRIPTION = ("Truth of a blochmap phantom: T1/T2 [s], M0, tube labels, interior (>=1.5 px "
                     "from the edge) labels, coil images, per-tube signal Mx+iMy at each TR (M0=1), "
                     "relative B1, off-resonance B0 [Hz].")
TRUTH_UNITS = {"label": "1", "interior": "1", "signals": io.SIGNAL_UNITS, "B0": "Hz"}
"""Units of the truth datasets that a maps file does not have."""


def seconds_list(text: str) -> tuple[float, ...]:
    """'0.8,1.1,1.4' → (0.8, 1.1, 1.4) [s]."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of seconds") from None
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap phantom``."""
    parser.add_argument("-o", "--output", required=True, metavar="OUT",
                        help="output base name: writes OUT.ismrmrd.h5 / OUT.raw.h5 and OUT.truth.h5")
    parser.add_argument("--format", choices=FORMATS, default="ismrmrd", help="raw-data format (default %(default)s)")
    parser.add_argument("--slices", type=int, default=1,
                        help="number of slices (idx.slice 0 … N-1, 5 mm apart, each with its own "
                             "noise; the truth is the same for every slice; at most 256) (default %(default)s)")
    geometry = parser.add_argument_group("object and coils")
    geometry.add_argument("--size", type=int, default=32, help="image size N (N × N pixels) (default %(default)s)")
    geometry.add_argument("--fov", type=float, default=0.2,
                          help="field of view [m] (default %(default)s)")
    geometry.add_argument("--t1", type=seconds_list, default=THESIS_T1,
                          help="tube T1 values [s], comma-separated (default: the thesis's 9 tubes)")
    geometry.add_argument("--t2", type=seconds_list, default=THESIS_T2, help="tube T2 values [s], comma-separated (default: the thesis's 9 tubes)")
    geometry.add_argument("--coils", type=int, default=4, help="number of receive coils (default %(default)s)")
    geometry.add_argument("--b1-gradient", type=float, default=None, metavar="G",
                          help="relative B1 = 1 + G*x (x [m], G [1/m]); default: B1 = 1")
    geometry.add_argument("--off-resonance-hz", metavar="HZ", default=None,
                          help="off-resonance Δf of the tubes [Hz]: one value, one per tube "
                               "(comma-separated) or LOW:HIGH spread over the tubes (default 0); "
                               "the truth's /B0 map holds it, for reconstruct --b0-map")
    geometry.add_argument("--noise", type=float, default=0.01,
                          help="noise standard deviation relative to the data RMS (default %(default)s)")
    geometry.add_argument("--seed", type=int, default=0, help="seed of the noise (default %(default)s)")
    acquisition = parser.add_argument_group("acquisition (times in seconds, flip angle in degrees)")
    acquisition.add_argument("--sequence", choices=SEQUENCES, default="ir-bssfp",
                             help="sequence (default %(default)s); sets the timing defaults below")
    acquisition.add_argument("--ti", type=float, default=0.0,
                             help="ir-flash: inversion time, inversion to the first TR [s] (default %(default)s)")
    acquisition.add_argument("--signals", choices=SIGNAL_PATHS, default="engine",
                             help="tube signals from blochmap's Bloch engine or from exact matrix "
                                  "exponentials (independent of the engine) (default %(default)s)")
    acquisition.add_argument("--trajectory", choices=TRAJECTORIES, default="radial-multi-inversion",
                             help="radial-multi-inversion: --spokes inversion experiments, each "
                                  "acquiring its own spoke in every TR; radial-single-shot: one "
                                  "inversion, a new spoke every TR; cartesian: as multi-inversion "
                                  "with phase-encode lines (default %(default)s)")
    acquisition.add_argument("--repetitions", type=int, default=300, help="TRs after each inversion (default %(default)s)")
    acquisition.add_argument("--spokes", type=int, default=None,
                             help="inversion experiments = spokes (or lines) per TR (default N)")
    acquisition.add_argument("--samples", type=int, default=None,
                             help="samples per readout (default 2N radial, N Cartesian)")
    acquisition.add_argument("--tr", type=float, help="repetition time TR [s] (bSSFP 4.5e-3, FLASH 3e-3)")
    acquisition.add_argument("--te", type=float,
                             help="echo time from TR start [s] (bSSFP 2.25e-3, FLASH 1.5e-3)")
    acquisition.add_argument("--fa", type=float, help="flip angle [deg] (bSSFP 45, FLASH 6)")
    acquisition.add_argument("--fa-sine", metavar="AMPLITUDE,PERIOD[,HOLD]", default=None,
                             help="variable flip angles: fa + AMPLITUDE*sin(2 pi n/PERIOD), held "
                                  "for HOLD TRs (AMPLITUDE [deg], PERIOD and HOLD [TRs], HOLD "
                                  f"default {DEFAULT_HOLD}); default: constant fa")
    acquisition.add_argument("--rf-duration", type=float,
                             help="sinc pulse duration [s] (bSSFP 0.9e-3, FLASH 0.6e-3)")
    acquisition.add_argument("--bwtp", type=float,
                             help="bandwidth-time product of the sinc (bSSFP 3.5, FLASH 2)")
    acquisition.add_argument("--rf-window", type=float, default=io.HAMMING_WINDOW,
                             help="window parameter of the sinc (default %(default)s: Hamming)")


MAX_SLICES = 256
"""Most slices of one phantom (each is a whole single-slice phantom: 65537 slices of a 4² image
ran for minutes and 70000 ran out of memory before ISMRMRD's 16-bit idx.slice was checked)."""


def check_command_options(args) -> None:
    """InputError for options that PhantomSpec does not see: --slices, --seed, and --t1/--t2
    that look like milliseconds (above :data:`SECONDS_LIMITS`, as analyze refuses them)."""
    if not 1 <= args.slices <= MAX_SLICES:
        raise InputError(f"--slices must lie in 1 … {MAX_SLICES}, got {args.slices}")
    if args.seed < 0:
        raise InputError(f"--seed must be a whole number >= 0, got {args.seed}")
    for option, name in (("--t1", "T1"), ("--t2", "T2")):
        values = getattr(args, name.lower())
        if values:
            refuse_milliseconds(option, max(values), name)


def spec_from_args(args) -> PhantomSpec:
    """The PhantomSpec of the command-line options (degrees → rad here); InputError if bad."""
    check_command_options(args)
    if args.fa is not None and not math.isfinite(args.fa):
        raise InputError(f"--fa must be a finite flip angle in degrees, got {args.fa}")
    given = {"tr": args.tr, "te": args.te, "rf_duration": args.rf_duration, "bwtp": args.bwtp,
             "flip_angle": None if args.fa is None else math.radians(args.fa)}
    if args.ti and args.sequence != "ir-flash":
        raise InputError(f"--ti is the inversion time of ir-flash; --sequence {args.sequence} has none")
    sequence = SequenceSpec.for_type(
        SEQUENCES[args.sequence], rf_window=args.rf_window, repetitions=args.repetitions, ti=args.ti,
        **{name: value for name, value in given.items() if value is not None})
    if args.fa_sine is not None:
        fa = math.degrees(sequence.flip_angle) if args.fa is None else args.fa
        angles = fa_sine_angles(args.fa_sine, fa, args.repetitions)
        sequence = dataclasses.replace(sequence, flip_angles=tuple(math.radians(a) for a in angles))
    b1 = None
    if args.b1_gradient is not None:
        edge = abs(args.b1_gradient) * args.fov / 2
        if not (math.isfinite(args.b1_gradient) and 1 - edge >= 0.1 and 1 + edge <= 3):
            raise InputError(f"--b1-gradient {args.b1_gradient:g} /m gives B1 from {1 - edge:g} to "
                             f"{1 + edge:g} over the {args.fov:g} m FOV; it must stay within [0.1, 3]")
        b1 = LinearB1(args.b1_gradient)
    return PhantomSpec(image_size=args.size, fov=args.fov, t1=args.t1, t2=args.t2, n_coils=args.coils,
                       noise=args.noise, trajectory=args.trajectory, sequence=sequence,
                       spokes=args.spokes, samples=args.samples, seed=args.seed, b1=b1,
                       off_resonance=_off_resonance(args.off_resonance_hz, len(args.t1)))


def _off_resonance(text: str | None, n_tubes: int) -> float | tuple[float, ...]:
    """``--off-resonance-hz`` [Hz]: one value for every tube, one per tube (comma-separated;
    PhantomSpec checks the count) or LOW:HIGH, the tubes evenly from LOW to HIGH."""
    if text is None:
        return 0.0
    try:
        if ":" in text:
            low, high = (float(part) for part in text.split(":"))
            step = (high - low) / max(n_tubes - 1, 1)
            values = tuple(low + step * tube for tube in range(n_tubes))
        else:
            values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"--off-resonance-hz {text!r}: give Hz as one number, one per tube "
                         "(comma-separated) or LOW:HIGH") from None
    refuse_off_resonance("--off-resonance-hz", max(map(abs, values)))
    return values[0] if len(values) == 1 and ":" not in text else values


#: TRs each flip angle of ``--fa-sine`` is held (few distinct pulses keep block reuse cheap).


def write_truth(path: str, truth: dict, spec: PhantomSpec) -> None:
    """Write the truth through io.write_maps (io has no truth writer yet); io.read_truth reads it.

    The file is a maps file (format "blochmap-maps", no Gauss-Newton steps) whose datasets are
    those of the shared truth files, plus B1; M0 is stored complex with zero imaginary part.
    """
    attrs = {"config": spec.summary(), "residual": [], "time_per_step": [], "units": TRUTH_UNITS,
             "description": TRUTH_DESCRIPTION, "content": "phantom-truth"}
    io.write_maps(path, truth, attrs)


def _spokes(spec) -> str:
    """'1 spoke', '32 spokes', '16 lines' per TR, for the log line."""
    kind = "line" if spec.trajectory == "cartesian" else "spoke"
    return f"{spec.n_spokes} {kind}{'' if spec.n_spokes == 1 else 's'}"


def run(args) -> int:
    """Build the phantom and write raw data and truth."""
    if args.coils < 1:
        raise InputError(f"--coils must be at least 1, got {args.coils}")
    if not args.output.strip():
        raise InputError("-o is empty: give a base name (OUT.ismrmrd.h5, OUT.truth.h5 are "
                         "written)")
    if args.output.endswith(("/", os.sep)) or Path(args.output).is_dir():
        raise InputError(f"{args.output}: -o is a base name (OUT.ismrmrd.h5, OUT.truth.h5 are "
                         f"written), not a directory: e.g. -o "
                         f"{Path(args.output) / 'phantom'}")
    written_suffix = next((suffix for suffix in (".ismrmrd.h5", ".raw.h5", ".truth.h5", ".h5")
                           if args.output.lower().endswith(suffix)), None)
    if written_suffix:  # -o p.ismrmrd.h5 wrote p.ismrmrd.h5.ismrmrd.h5 and p.ismrmrd.h5.truth.h5
        base = args.output[: -len(written_suffix)]
        raise InputError(f"{args.output}: -o is a base name, the suffixes are added "
                         f"(OUT.ismrmrd.h5, OUT.truth.h5): e.g. -o {base or 'phantom'}")
    outputs = [f"{args.output}.{suffix}" for suffix, formats in
               (("ismrmrd.h5", ("ismrmrd", "both")), ("raw.h5", ("native", "both")),
                ("truth.h5", (args.format,))) if args.format in formats]
    io.files.check_outputs({f"-o ({Path(path).name})": path for path in outputs})
    spec = spec_from_args(args)
    from blochmap.service.reconstruct import plausibility_warnings  # heavy: only when run

    for line in plausibility_warnings(spec.sequence.protocol("radial")):
        if line.startswith("warning:"):  # unit mistakes (a TR in ms, a flip angle in rad)
            print(f"phantom: {line}", file=sys.stderr)
    start = time.perf_counter()
    coils = f"{spec.n_coils} coil{'' if spec.n_coils == 1 else 's'}"
    print(f"phantom: {spec.n_tubes} tubes, {spec.image_size}×{spec.image_size} px, {coils}, "
          f"{spec.sequence.sequence_type} ({args.signals} signals), {spec.trajectory}, "
          f"{spec.sequence.repetitions} TRs × {_spokes(spec)}, "
          f"noise {spec.noise:g} × RMS", file=sys.stderr)
    signal_fn = SIGNAL_PATHS[args.signals](spec.sequence)
    raw, truth = (make_slices(spec, args.slices, signal_fn) if args.slices > 1
                  else make_phantom(spec, signal_fn=signal_fn))
    print(f"phantom: {raw.n_acquisitions} acquisitions × {raw.n_coils} coils × {raw.n_samples} samples "
          f"in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    written = []
    if args.format in ("ismrmrd", "both"):
        written.append(f"{args.output}.ismrmrd.h5")
        io.write_ismrmrd(written[-1], raw)
    if args.format in ("native", "both"):
        written.append(f"{args.output}.raw.h5")
        io.write_native(written[-1], raw)
    written.append(f"{args.output}.truth.h5")
    write_truth(written[-1], truth, spec)
    print(f"phantom: wrote {', '.join(written)} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0
