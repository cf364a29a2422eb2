"""Effect of a true slice profile and an inhomogeneous B1 on the maps (issue #6).

A 32×32 single-shot tube phantom (analytic k-space, 4 coils, 1 % noise, 600 TRs) is simulated
with 7 isochromats across the slice (flip scales from the 0.9 ms sinc's small-tip profile) and
a B1 gradient 1 + 2·x (x in metres: 0.91…1.09 over the tubes).  It is reconstructed with
the plain model, with the true B1 map given, with the slice profile modelled, and with both,
printing per-tube median errors (interior pixels) and the wall time of each.

Run: python bench/slice_b1.py [--spins 7]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from service.config import ReconConfig
from service.phantom import PhantomSpec, SequenceSpec, make_phantom
from service.reconstruct import reconstruct, sequence_of
from solver.parameters import Tissue
from solver.simulate import simulate
from solver.slice_profile import SliceProfile


def b1_gradient(x, y):
    """Relative B1 along x [m]."""
    return 1.0 + 2.0 * x


def phantom(spins: int):
    """Raw data and truth simulated with the slice profile and the B1 gradient."""
    sequence = SequenceSpec(repetitions=600)
    plain, _ = make_phantom(PhantomSpec(image_size=32, trajectory="radial-single-shot",
                                        sequence=sequence), np.random.default_rng(0))
    compiled = sequence_of(plain)
    pulse = next(block.shape for block in compiled.blocks if hasattr(block, "shape"))
    profile = SliceProfile.from_pulse(pulse, spins, 1.0)

    def signals(t1, t2, b1):
        return simulate(compiled, Tissue.from_times(t1, t2, 1.0, b1), profile=profile).signal

    spec = PhantomSpec(image_size=32, trajectory="radial-single-shot", sequence=sequence,
                       b1=b1_gradient)
    return make_phantom(spec, np.random.default_rng(0), signal_fn=signals)


def errors(maps, truth):
    """Per-tube median relative errors (T1, T2) on interior pixels."""
    rows = []
    for label in range(1, int(truth["label"].max()) + 1):
        inside = (truth["label"] == label) & (truth["interior"] > 0)
        rows.append((np.median(maps["T1"][inside]) / truth["T1"][inside][0] - 1,
                     np.median(maps["T2"][inside]) / truth["T2"][inside][0] - 1))
    return np.array(rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spins", type=int, default=7, help="isochromats in data and model")
    args = parser.parse_args()
    raw, truth = phantom(args.spins)
    b1_map = truth["B1"].astype(float)
    cases = [("plain model", {}, None), ("B1 map given", {}, b1_map),
             ("slice profile", {"slice_spins": args.spins}, None),
             ("B1 map + slice profile", {"slice_spins": args.spins}, b1_map)]
    print(f"phantom: slice profile ({args.spins} isochromats) + B1 0.91–1.09")
    print(f"{'model':24s} {'time':>6s}  {'max|T1 err|':>11s} {'max|T2 err|':>11s}  per-tube T2 err [%]")
    for name, options, b1 in cases:
        start = time.perf_counter()
        result = reconstruct(raw, ReconConfig(**options), log=lambda message: None, b1_map=b1)
        seconds = time.perf_counter() - start
        table = errors(result.maps, truth)
        print(f"{name:24s} {seconds:5.0f}s  {100 * np.abs(table[:, 0]).max():10.1f}% "
              f"{100 * np.abs(table[:, 1]).max():10.1f}%  {np.round(100 * table[:, 1], 1)}")


if __name__ == "__main__":
    main()
