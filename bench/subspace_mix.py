"""Benchmark of the K × K mixing of the temporal-subspace JᴴJ (solver/fourier.py
``SubspaceMixing``, issue #12): per shape (box of the support, coils B, rank K) the two ways
of forming out_k = Σ_l T̃_kl z_l per spatial frequency, side by side in one process:

* passes: per output k one product over (K, B, chunk) and a sum over l (vectorised numpy);
* matmul: a K × K matrix product per frequency (``np.matmul``, BLAS),

and which one ``SubspaceMixing`` picks (``MATMUL_RANK``), with the
ratio.  Shapes: the 32² phantoms (box 26, 2 and 4 coils, K 6–26), 64² (box 52) and 192²
(box 119, 3 coils per rank).  One thread.

Run: python bench/subspace_mix.py [--repeat 20]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from blochmap.solver.fourier import SubspaceMixing, convolution_grid  # noqa: E402

SHAPES = [(26, 4, 6), (26, 2, 6), (26, 4, 10), (26, 4, 12), (26, 4, 13), (26, 4, 18), (26, 4, 24), (26, 2, 24),
          (52, 3, 8), (52, 3, 10), (52, 3, 12), (52, 3, 16), (119, 3, 7), (119, 3, 10), (119, 3, 12), (119, 3, 20)]


def seconds(function, repeat: int) -> float:
    """Fastest of ``repeat`` calls (after one warm-up)."""
    function()
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"{'box':>4} {'coils':>5} {'K':>3} {'passes [ms]':>12} {'matmul [ms]':>12} "
          f"{'passes/matmul':>14}  picked")
    for box, coils, rank in SHAPES:
        grid = convolution_grid((box, box))  # the box's embedding (solver/subspace.py)
        n = grid[0] * grid[1]
        kernels = (rng.standard_normal((rank, rank, n))
                   + 1j * rng.standard_normal((rank, rank, n))).astype(np.complex64)
        spectra = (rng.standard_normal((rank, coils, n))
                   + 1j * rng.standard_normal((rank, coils, n))).astype(np.complex64)
        picked = SubspaceMixing(kernels)
        passes = SubspaceMixing(kernels)
        passes.kernels, passes.by_frequency = kernels, None
        matrices = SubspaceMixing(kernels)
        matrices.kernels = None
        matrices.by_frequency = np.ascontiguousarray(kernels.transpose(2, 0, 1))
        repeat = args.repeat if n < 20000 else max(3, args.repeat // 5)
        a = seconds(lambda: passes(spectra), repeat)
        b = seconds(lambda: matrices(spectra), repeat)
        difference = np.abs(passes(spectra) - matrices(spectra)).max() / np.abs(
            passes(spectra)).max()
        assert difference < 1e-5, difference
        print(f"{box:>4} {coils:>5} {rank:>3} {1e3 * a:>12.2f} {1e3 * b:>12.2f} {a / b:>13.2f}×"
              f"  {'matmul' if picked.by_frequency is not None else 'passes'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
