"""Effect of a true slice profile and an inhomogeneous B1 on the maps (issue #6).

A 32×32 single-shot tube phantom (analytic k-space, 4 coils, 1 % noise, 600 TRs) is simulated
with 7 isochromats across the slice (flip scales from the 0.9 ms sinc's small-tip profile) and
a B1 gradient 1 + 2·x (x in metres: 0.91…1.09 over the tubes).  It is reconstructed with
the plain model, with the true B1 map given, with the slice profile modelled, and with both,
printing per-tube median errors (interior pixels) and the wall time of each.

With ``--vfa`` a second phantom uses a variable flip-angle train (50-TR plateaus of
45° + 25°·sin(2π n/300)), with the same slice profile and B1 gradient, and is reconstructed with
the plain model, with the slice profile and B1 fixed at 1, and with the slice profile and B1
estimated as a smooth map (constant-FA IR-bSSFP cannot identify B1; see docs/reconstruction.md);
a third, without slice profile, has a dome-shaped B1 instead of the tilt, with B1 fixed at 1
and estimated.

Run: python bench/slice_b1.py [--spins 7] [--vfa]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from blochmap.service.config import ReconConfig
from blochmap.service.flip_angles import sine_flip_angles
from blochmap.service.phantom import LinearB1, PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.reconstruct import reconstruct
from blochmap.solver.parameters import Tissue
from blochmap.solver.simulate import simulate
from blochmap.solver.slice_profile import SliceProfile


def dome_b1(x, y):
    """A transmit field brighter in the centre: B1 = 1.15 − 20/m²·(x² + y²) (1.02 … 1.15 over
    the tubes)."""
    return 1.15 - 20.0 * (np.asarray(x, float) ** 2 + np.asarray(y, float) ** 2)


def phantom(spins: int, vfa: bool = False, b1=LinearB1(2.0)):
    """Raw data and truth simulated with the slice profile and B1 (default 1 + 2/m·x)."""
    angles = sine_flip_angles(np.radians(45), np.radians(25), 300, 600, hold=50) if vfa else None
    sequence = SequenceSpec(repetitions=600, flip_angles=angles)
    compiled = sequence.sequence()
    pulse = next(block.shape for block in compiled.blocks if hasattr(block, "shape"))
    profile = SliceProfile.from_pulse(pulse, spins, 1.0)

    def signals(t1, t2, b1):
        return simulate(compiled, Tissue.from_times(t1, t2, 1.0, b1), profile=profile).signal

    spec = PhantomSpec(image_size=32, trajectory="radial-single-shot", sequence=sequence, b1=b1)
    return make_phantom(spec, np.random.default_rng(0), signal_fn=signals)


def errors(maps, truth, names=("T1", "T2")):
    """Per-tube median relative errors of the maps ``names`` on interior pixels (tubes × names)."""
    rows = []
    for label in range(1, int(truth["label"].max()) + 1):
        inside = (truth["label"] == label) & (truth["interior"] > 0)
        rows.append([np.median(maps[name][inside] / truth[name][inside]) - 1 for name in names])
    return np.array(rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spins", type=int, default=7, help="isochromats in data and model")
    parser.add_argument("--vfa", action="store_true",
                        help="also the variable flip-angle phantom with B1 estimation")
    args = parser.parse_args()
    raw, truth = phantom(args.spins)
    b1_map = truth["B1"].astype(float)
    profile = {"slice_spins": args.spins}
    cases = [("plain model", {}, None), ("B1 map given", {}, b1_map),
             ("slice profile", profile, None), ("B1 map + slice profile", profile, b1_map)]
    print(f"phantom: slice profile ({args.spins} isochromats) + B1 0.91–1.09, constant 45°")
    run_cases(raw, truth, cases)
    if args.vfa:
        raw, truth = phantom(args.spins, vfa=True)
        print(f"\nphantom: slice profile ({args.spins} isochromats) + B1 0.91–1.09, "
              "45° + 25°·sin(2πn/300) in 50-TR plateaus")
        run_cases(raw, truth, [("plain model", {}, None), ("slice profile, B1 = 1", profile, None),
                               ("slice profile + B1 estimated", {**profile, "estimate_b1": True},
                                None)])
        raw, truth = phantom(1, vfa=True, b1=dome_b1)
        print("\nphantom: no slice profile, B1 dome 1.15 − 20/m²·r² (1.02–1.15 over the tubes), "
              "the same plateaus")
        run_cases(raw, truth, [("B1 = 1", {}, None), ("B1 estimated", {"estimate_b1": True}, None)])


def run_cases(raw, truth, cases):
    """Reconstruct with each (name, config options, B1 map) and print the errors."""
    print(f"{'model':28s} {'time':>6s}  {'max|T1 err|':>11s} {'max|T2 err|':>11s} "
          f"{'max|B1 err|':>11s}  per-tube T2 err [%]")
    for name, options, b1 in cases:
        start = time.perf_counter()
        result = reconstruct(raw, ReconConfig(**options), log=lambda message: None, b1_map=b1)
        seconds = time.perf_counter() - start
        table = errors(result.maps, truth)
        b1_error = "-"
        if "B1" in result.maps:
            b1_error = f"{100 * np.abs(errors(result.maps, truth, ('B1',))).max():.1f}%"
        print(f"{name:28s} {seconds:5.0f}s  {100 * np.abs(table[:, 0]).max():10.1f}% "
              f"{100 * np.abs(table[:, 1]).max():10.1f}% {b1_error:>11s}  "
              f"{np.round(100 * table[:, 1], 1)}")


if __name__ == "__main__":
    main()
