"""Benchmark of the FFTs in every CG iteration (issue #12, "a faster FFT library"): scipy.fft
(pocketfft) against ducc0 (solver/fft.py), side by side in one process, one thread, with the
allocator's thresholds of the CLI (service/allocator.py).

* conv: the pruned zero-padded FFT and the cropped inverse of the temporal-subspace
  convolution (solver/fourier.py ``subspace_convolve``) of K × B coefficient images on the
  convolution grid of the support's box: 32² phantoms (box 26, 2 or 4 coils), 192² (box
  119, 3 coils per rank or 6 on one);
* ortho2: the centred 2-D FFT pair of the coils' Sobolev weighting and the penalty
  (solver/coils.py, solver/moba.py) on whole images.

Prints the fastest of ``--repeat`` calls of each and the ratio scipy/ducc0.

Run: python bench/fft.py [--repeat 20]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import scipy.fft  # noqa: E402

from blochmap.service.allocator import keep_freed_memory  # noqa: E402
from blochmap.solver import fft  # noqa: E402
from blochmap.solver.fourier import convolution_grid  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from subspace_mix import seconds  # noqa: E402  (fastest of repeated calls)

CONVOLUTIONS = [(26, 2, 6), (26, 4, 6), (119, 3, 6), (119, 3, 7), (119, 6, 7)]
IMAGES = [(4, 32), (2, 32), (6, 192), (3, 192)]


def scipy_convolution_pair(images, grid):
    """The pruned pair as solver/fourier.py ran it with scipy.fft before ducc0."""
    ny, nx = images.shape[-2:]
    spectrum = scipy.fft.fft(scipy.fft.fft(images, n=grid[1], axis=-1), n=grid[0], axis=-2)
    rows = scipy.fft.ifft(spectrum, axis=-2)[..., :ny, :]
    return scipy.fft.ifft(rows, axis=-1)[..., :nx]


def ducc_convolution_pair(images, grid):
    """The same pair by solver/fft.py."""
    ny, nx = images.shape[-2:]
    return fft.cropped_ifft(fft.padded_fft(images, grid), ny, nx, overwrite=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args(argv)
    keep_freed_memory()
    rng = np.random.default_rng(0)
    print(f"{'kind':>6} {'shape':>22} {'scipy [ms]':>11} {'ducc0 [ms]':>11} {'scipy/ducc0':>12}")
    for box, coils, rank in CONVOLUTIONS:
        grid = convolution_grid((box, box))
        images = (rng.standard_normal((rank, coils, box, box))
                  + 1j * rng.standard_normal((rank, coils, box, box))).astype(np.complex64)
        error = np.abs(ducc_convolution_pair(images, grid) - images).max()
        assert error < 1e-5 * np.abs(images).max(), error
        old = seconds(lambda: scipy_convolution_pair(images, grid), args.repeat)
        new = seconds(lambda: ducc_convolution_pair(images, grid), args.repeat)
        shape = f"K{rank} B{coils} box {box} ({grid[0]}²)"
        print(f"{'conv':>6} {shape:>22} {1e3 * old:11.2f} {1e3 * new:11.2f} {old / new:12.2f}")
    for coils, n in IMAGES:
        images = rng.standard_normal((coils, n, n)) + 1j * rng.standard_normal((coils, n, n))
        old = seconds(lambda: scipy.fft.ifft2(scipy.fft.fft2(images, norm="ortho"),
                                              norm="ortho"), args.repeat)
        new = seconds(lambda: fft.ifft2(fft.fft2(images, "ortho"), "ortho"), args.repeat)
        shape = f"{coils} × {n}²"
        print(f"{'ortho2':>6} {shape:>22} {1e3 * old:11.2f} {1e3 * new:11.2f} {old / new:12.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
