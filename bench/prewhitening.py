"""Noise prewhitening: accuracy with and without the noise-scan covariance, side by side.

A 32×32 single-shot tube phantom (600 TRs, analytic k-space, blochmap's defaults) with `--coils`
coils gets correlated complex noise, n = A·w (w white, A = diag(6, 1, …, 1)·(I + 0.4·L), L a
random strictly lower-triangular matrix: coil 0 six times noisier, neighbouring coils
correlated), scaled to `--noise` × the data RMS over all coils. The covariance Ψ = A·Aᴴ is
estimated from a separate "noise scan" of 1024 samples per coil, as a scanner's noise
acquisitions give it. The same data are reconstructed once with Ψ (prewhitened before the SVD
coil compression) and once without; per-tube median errors on interior pixels.

Run: python bench/prewhitening.py [--coils 12] [--noise 0.03] [--seed 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from blochmap.service.config import ReconConfig
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.reconstruct import reconstruct


def coloured(mixing: np.ndarray, shape: tuple, rng: np.random.Generator) -> np.ndarray:
    """A·w over the coil axis 1 of `shape`, w complex white with unit variance."""
    white = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)
    return np.einsum("dc,acs->ads", mixing, white)


def tube_errors(maps: dict, truth: dict, name: str) -> np.ndarray:
    interior = truth["interior"]
    return np.array([abs(np.median(maps[name][interior == tube]) / truth[name][interior == tube][0] - 1)
                     for tube in range(1, int(interior.max()) + 1)])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--coils", type=int, default=12, help="coils (more than 8: compressed) [12]")
    parser.add_argument("--noise", type=float, default=0.03, help="noise RMS / data RMS [0.03]")
    parser.add_argument("--seed", type=int, default=5, help="noise seed [5]")
    args = parser.parse_args()
    spec = PhantomSpec(image_size=32, n_coils=args.coils, noise=0.0, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=600))
    raw, truth = make_phantom(spec, np.random.default_rng(0))
    rng = np.random.default_rng(args.seed)
    gains = np.ones(args.coils)
    gains[0] = 6.0
    mixing = np.diag(gains) @ (np.eye(args.coils) + 0.4 * np.tril(rng.standard_normal((args.coils,) * 2), -1))
    noise = coloured(mixing, raw.kspace.shape, rng)
    noise *= args.noise * np.sqrt(np.mean(np.abs(raw.kspace) ** 2) / np.mean(np.abs(noise) ** 2))
    scan = np.moveaxis(coloured(mixing, (4, args.coils, 256), rng), 1, 0).reshape(args.coils, -1)
    noisy = dataclasses.replace(raw, kspace=raw.kspace + noise,
                                noise_covariance=scan @ scan.conj().T / scan.shape[1])
    print(f"{args.coils} coils, noise {args.noise:g} × data RMS, coil 0 six times noisier, correlated")
    print(f"{'':>16} {'T1 worst':>9} {'T1 mean':>8} {'T2 worst':>9} {'T2 mean':>8} {'time':>6}")
    for label, data in (("prewhitened", noisy), ("not prewhitened", dataclasses.replace(noisy, noise_covariance=None))):
        result = reconstruct(data, ReconConfig(), log=lambda message: None)
        t1, t2 = (100 * tube_errors(result.maps, truth, name) for name in ("T1", "T2"))
        print(f"{label:>16} {t1.max():>8.2f}% {t1.mean():>7.2f}% {t2.max():>8.2f}% {t2.mean():>7.2f}% "
              f"{result.seconds:>5.0f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
