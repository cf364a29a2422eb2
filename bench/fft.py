"""Benchmark of the FFTs in every CG iteration (issue #12, "a faster FFT library"): scipy.fft
(pocketfft) against ducc0 (solver/fft.py), side by side in one process, one thread, with the
allocator's thresholds of the CLI (service/allocator.py).

* conv: the pruned zero-padded FFT and the cropped inverse of the temporal-subspace
  convolution (solver/fourier.py ``subspace_convolve``) of K × B coefficient images on the
  convolution grid of the support's box: 32² phantoms (box 26, 2 or 4 coils), 192² (box
  119, 3 coils per rank or 6 on one);
* ortho2: the centred 2-D FFT pair of the coils' Sobolev weighting and the penalty
  (solver/coils.py, solver/moba.py) on whole images;
* nufft: finufft's type 2 and type 1 of one frame of the thesis protocol at 192² (20 spokes ×
  384 samples, 6 coils, the reconstruction's tolerance 1e-7) with its default fine grid
  σ = 2 and with σ = 1.25 (solver/fourier.py ``UPSAMPLING``), and their largest difference
  relative to the largest value;
* dft: the relative l2 error of both grids against the exact DFT (64², 20 spokes × 128
  samples) at the tolerances 1e-7 (the reconstruction's) and 1e-9.

Prints the fastest of ``--repeat`` calls of each and the ratio old/new.

Run: python bench/fft.py [--repeat 20]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import finufft  # noqa: E402
import numpy as np  # noqa: E402
import scipy.fft  # noqa: E402

from blochmap.service.allocator import keep_freed_memory  # noqa: E402
from blochmap.service.frames import NUFFT_TOLERANCE  # noqa: E402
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
    nufft_rows(rng, args.repeat)
    dft_rows(rng)
    return 0


def radial_points(n: int, spokes: int, samples: int) -> list:
    """finufft's (y, x) points [rad] of golden-angle spokes on an n² image."""
    angles = np.arange(spokes) * np.pi * (np.sqrt(5) - 1) / 2
    radius = np.arange(samples) / samples * n - n / 2  # cycles per FOV
    return [2 * np.pi / n * (radius[None] * f(angles)[:, None]).ravel()
            for f in (np.sin, np.cos)]


def dft_rows(rng) -> None:
    """finufft's error against the exact DFT on a 64² image, σ = 2 and 1.25."""
    n = 64
    py, px = radial_points(n, 20, 2 * n)
    modes = np.arange(n) - n // 2  # finufft's mode indices
    matrix = np.exp(-1j * (py[:, None, None] * modes[None, :, None]
                           + px[:, None, None] * modes[None, None, :])).reshape(py.size, -1)
    image = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    data = rng.standard_normal(py.size) + 1j * rng.standard_normal(py.size)
    exact = {2: matrix @ image.ravel(), 1: (matrix.conj().T @ data).reshape(n, n)}
    print(f"{'kind':>6} {'tolerance':>22} {'σ 2 error':>11} {'σ 1.25 error':>12}")
    for tolerance in (NUFFT_TOLERANCE, 1e-9):
        for kind in (2, 1):
            errors = []
            for factor in (2.0, 1.25):
                if kind == 2:
                    value = finufft.nufft2d2(py, px, image, eps=tolerance, isign=-1,
                                             upsampfac=factor)
                else:
                    value = finufft.nufft2d1(py, px, data, n_modes=(n, n), eps=tolerance,
                                             isign=1, upsampfac=factor)
                errors.append(np.linalg.norm(value - exact[kind]) / np.linalg.norm(exact[kind]))
            print(f"{'dft':>6} {f'type {kind}, {tolerance:.0e}':>22} {errors[0]:11.1e} "
                  f"{errors[1]:12.1e}")


def nufft_rows(rng, repeat: int) -> None:
    """finufft at σ = 2 against σ = 1.25 on one 192² frame of the thesis protocol."""
    n, spokes, samples, coils = 192, 20, 384, 6
    points = radial_points(n, spokes, samples)
    inputs = {2: rng.standard_normal((coils, n, n)) + 1j * rng.standard_normal((coils, n, n)),
              1: (rng.standard_normal((coils, points[0].size))
                  + 1j * rng.standard_normal((coils, points[0].size)))}
    print(f"{'kind':>6} {'shape':>22} {'σ 2 [ms]':>11} {'σ 1.25 [ms]':>11} {'σ2/σ1.25':>12}"
          f"  difference")
    for kind in (2, 1):
        results, times = [], []
        for factor in (2.0, 1.25):
            plan = finufft.Plan(kind, (n, n), n_trans=coils, eps=NUFFT_TOLERANCE,
                                isign=-1 if kind == 2 else 1, nthreads=1, upsampfac=factor)
            plan.setpts(*points)
            results.append(plan.execute(inputs[kind]))
            times.append(seconds(lambda: plan.execute(inputs[kind]), repeat))
        difference = np.abs(results[1] - results[0]).max() / np.abs(results[0]).max()
        shape = f"type {kind}, {coils} × {n}²"
        print(f"{'nufft':>6} {shape:>22} {1e3 * times[0]:11.2f} {1e3 * times[1]:11.2f} "
              f"{times[0] / times[1]:12.2f}  {difference:.1e}")


if __name__ == "__main__":
    raise SystemExit(main())
