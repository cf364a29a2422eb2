"""Run the main job on the built-in tube phantom: phantom → reconstruct → errors vs truth.

Writes a 32×32 tube phantom (the thesis's 9 T1/T2 tubes, 4 smooth coils, 1 % noise, analytic
k-space), reconstructs it with the defaults, prints a table of per-tube median errors on the
tube interiors, and writes to --out the phantom (phantom.ismrmrd.h5, its truth phantom.truth.h5),
the maps (maps.h5), PNG quick-looks (maps.png) and the table (errors.txt); the same errors,
as means: blochmap analyze OUT/maps.h5 --roi OUT/phantom.truth.h5 --interior --reference
OUT/phantom.truth.h5 -o OUT/report.

With --sequence ir-flash (or bssfp, flash) the phantom is of that sequence with its default
timing (service/phantom.py SEQUENCE_DEFAULTS; IR-FLASH: TR 3 ms, TE 1.5 ms, 6°, 1000 TRs);
FLASH encodes no T2, so the table then shows T1 only.

Example:
  blochmap demo --out blochmap-demo
  blochmap demo --sequence ir-flash
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from blochmap.service import atomic, io
from blochmap.service.config import load_config
from blochmap.service.errors import InputError
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.phantom_command import SEQUENCES, write_truth

KINDS = ("radial-single-shot", "radial-multi-inversion", "cartesian")


MIN_REPETITIONS = 100
"""Fewest TRs the demo runs (five frames of 20 spokes)."""
OUTPUTS = ("phantom.ismrmrd.h5", "phantom.truth.h5", "maps.h5", "maps.png", "errors.txt")
"""What the demo writes into its --out folder."""
MIN_SIZE, MAX_SIZE = 22, 512
"""Image sizes the demo takes (below 22 pixels some tubes have no interior pixels to measure;
512² is minutes)."""


def add_arguments(parser) -> None:
    """Options of ``blochmap demo``."""
    parser.add_argument("--out", default="blochmap-demo",
                        help="output directory (created; its parent must exist; default "
                             "%(default)s)")
    parser.add_argument("--trajectory", choices=KINDS, default="radial-single-shot",
                        help="phantom acquisition (default: single shot, 20 spokes per frame)")
    parser.add_argument("--size", type=int, default=32,
                        help=f"image size N ({MIN_SIZE}–{MAX_SIZE}, default %(default)s)")
    parser.add_argument("--sequence", choices=SEQUENCES, default="ir-bssfp",
                        help="phantom sequence (default %(default)s)")
    parser.add_argument("--repetitions", type=int, default=None,
                        help="TRs after the inversion (at least 100; default 600, FLASH family "
                             "1000)")
    parser.add_argument("--config", help="TOML reconstruction config (defaults otherwise)")


def error_table(maps: dict, truth) -> tuple[str, np.ndarray]:
    """Text table of per-tube median T1/T2 on interior pixels, and the relative errors (T2
    columns only when the maps have T2: FLASH does not estimate it)."""
    has_t2 = "T2" in maps
    lines = ["tube  T1 true [s]  T1 median [s]  error" +
             ("   T2 true [s]  T2 median [s]  error" if has_t2 else "")]
    errors = []
    for label in range(1, int(truth.label.max()) + 1):
        inside = (truth.label == label) & (truth.interior > 0)
        if not inside.any():
            continue
        t1, t2 = truth.t1[inside][0], truth.t2[inside][0]
        m1 = np.median(maps["T1"][inside])
        m2 = np.median(maps["T2"][inside]) if has_t2 else np.nan
        errors.append((m1 / t1 - 1, m2 / t2 - 1))
        line = f"{label:4d}  {t1:11.3f}  {m1:13.3f}  {100 * (m1 / t1 - 1):+5.1f}%"
        if has_t2:
            line += f"  {t2:11.3f}  {m2:13.3f}  {100 * (m2 / t2 - 1):+5.1f}%"
        lines.append(line)
    errors = np.array(errors).reshape(-1, 2)
    if not len(errors):  # tubes too small to have interior pixels (the demo refuses < 22 px)
        lines.append("no tube has interior pixels (1.5 px inside its edge) at this image size: "
                     "no errors to show (--size 22 or more has them for every tube)")
        return "\n".join(lines), errors
    summary = f"max |error|: T1 {100 * np.abs(errors[:, 0]).max():.1f}%"
    if has_t2:
        summary += f", T2 {100 * np.abs(errors[:, 1]).max():.1f}%"
    lines.append(summary)
    return "\n".join(lines), errors


def run(args) -> int:
    """Make the phantom, reconstruct, report."""
    from blochmap.service.pipeline import run_reconstruction

    out = Path(args.out)
    sequence_type = SEQUENCES[args.sequence]
    repetitions = args.repetitions if args.repetitions is not None else (
        1000 if sequence_type.endswith("FLASH") else 600)
    if repetitions < MIN_REPETITIONS:
        raise InputError(f"--repetitions: the demo needs at least {MIN_REPETITIONS} TRs, "
                         f"got {repetitions}")
    if not MIN_SIZE <= args.size <= MAX_SIZE:
        raise InputError(f"--size: the demo's images are {MIN_SIZE} to {MAX_SIZE} pixels wide "
                         f"(smaller tubes have no interior pixels to measure), got {args.size}")
    config = load_config(args.config)  # before the folder: a bad config leaves nothing behind
    io.files.make_directory(out, "the output directory (--out)")
    io.files.check_outputs({f"--out ({name})": out / name for name in OUTPUTS})
    start = time.perf_counter()
    spec = PhantomSpec(image_size=args.size, trajectory=args.trajectory,
                       sequence=SequenceSpec.for_type(sequence_type, repetitions=repetitions))
    raw, truth_maps = make_phantom(spec, np.random.default_rng(0))
    raw_path = out / "phantom.ismrmrd.h5"
    io.write_ismrmrd(raw_path, raw)
    write_truth(str(out / "phantom.truth.h5"), truth_maps, spec)  # for analyze --roi/--reference
    print(f"demo: phantom {args.size}×{args.size}, {raw.n_coils} coils, {sequence_type}, "
          f"{args.trajectory}, {repetitions} TRs → {raw_path}", file=sys.stderr)
    raw = io.read_raw(raw_path)
    result, = run_reconstruction(raw, config, out / "maps.h5", png=out / "maps.png",
                                 command=getattr(args, "command_line", None))
    truth = _truth(truth_maps)
    table, _ = error_table(result.maps, truth)
    print(table)
    atomic.write_text(out / "errors.txt", table + "\n")
    print(f"demo: done in {time.perf_counter() - start:.0f} s; maps, PNG and errors in {out}/",
          file=sys.stderr)
    return 0


class _truth:
    """Truth maps with the attribute names of io.read_truth."""

    def __init__(self, maps: dict):
        self.t1, self.t2 = maps["T1"], maps["T2"]
        self.label, self.interior = maps["label"], maps["interior"]
