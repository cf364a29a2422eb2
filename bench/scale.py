"""How the reconstruction grows with the image: the thesis's single-shot protocol at 64², 128²,
192² (issue #12, part 2), 1 and 2 ranks.

For every size a tube phantom of the thesis protocol is written with ``blochmap phantom``
(radial single shot, tiny golden angle, 2× oversampled readout, 1122 TRs binned to frames of
20 spokes, 6 coils, 1 % noise, analytic k-space) and reconstructed with the defaults, serially
and under ``mpiexec -n 2`` (the per-run mode of bench/mpi.py, which times the parts).  Printed
per run: wall time of the reconstruction, the Bloch simulation (linearize), the inner solves
(all CG iterations: JᴴJ and the CG arithmetic; on 2 ranks the CG both ranks run together), the
rest, the inner iterations done and the coordinator's peak
resident memory; then the exponent p of wall ∝ pixels^p fitted over the sizes (log-log least
squares) and a log-log plot of wall time against pixels written next to the table
(``--plot``, default scale.png).

Usage: python bench/scale.py [--sizes 64 128 192] [--ranks 1 2] [--repetitions 1122]
       [--coils 6] [--steps 0] [--plot scale.png]
A 192² run takes about 5 minutes on 2 ranks and 8 on 1 (issue #12; 46 minutes before the
temporal-subspace JᴴJ); ``--sizes 64 96`` is a quick check.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mpi  # noqa: E402  (bench/mpi.py: one timed run per process count)


def phantom(folder: Path, size: int, repetitions: int, coils: int) -> str:
    """The thesis single-shot protocol at ``size``² (blochmap phantom), its raw file."""
    base = folder / f"thesis{size}"
    subprocess.run([str(mpi.BIN / "blochmap"), "phantom", "-o", str(base), "--size", str(size),
                    "--coils", str(coils), "--noise", "0.01", "--repetitions", str(repetitions),
                    "--trajectory", "radial-single-shot"], check=True, capture_output=True)
    return f"{base}.ismrmrd.h5"


def parts(figures: dict) -> dict:
    """Wall, Bloch, the inner solves (JᴴJ and CG arithmetic), the rest [s], inner iterations
    and peak memory [MB] of one run."""
    stats = figures["stats"]
    bloch = stats["linearize"]["seconds"]
    inner = stats["inner"]["seconds"]
    return {"wall": figures["seconds"], "bloch": bloch, "inner": inner,
            "rest": figures["seconds"] - bloch - inner,
            "iterations": figures["inner_iterations"], "memory": figures["peak_rss_mb"]}


def exponent(pixels, seconds) -> float:
    """p of seconds ∝ pixels^p, least squares in log-log (nan with fewer than two sizes)."""
    if len(pixels) < 2:
        return float("nan")
    return float(np.polyfit(np.log(pixels), np.log(seconds), 1)[0])


def plot(path: Path, rows: list, ranks: list) -> None:
    """Log-log wall time against pixels, one line per rank count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 4))
    for count in ranks:
        points = [(size ** 2, run["wall"]) for size, n, run in rows if n == count]
        axis.loglog(*zip(*points), "o-", label=f"{count} rank{'s' if count > 1 else ''}")
    axis.set_xlabel("pixels")
    axis.set_ylabel("reconstruction wall time [s]")
    axis.set_title("blochmap reconstruct, thesis single shot")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend()
    figure.tight_layout()
    temporary = path.with_name(path.name + ".part.png")
    figure.savefig(temporary, dpi=120)
    os.replace(temporary, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 192])
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repetitions", type=int, default=1122, help="TRs (thesis: 1122)")
    parser.add_argument("--coils", type=int, default=6)
    parser.add_argument("--steps", type=int, default=0, help="Gauss-Newton steps (0: default)")
    parser.add_argument("--plot", type=Path, default=Path("scale.png"))
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        folder = Path(directory)
        for size in args.sizes:
            raw = phantom(folder, size, args.repetitions, args.coils)
            for count in args.ranks:
                figures = mpi.measure_once(raw, count, args.steps, folder)
                rows.append((size, count, parts(figures)))
                run = rows[-1][2]
                print(f"  {size}² on {count} rank(s): {run['wall']:.1f} s", flush=True)
    print(f"\nthesis single shot ({args.repetitions} TRs, {args.coils} coils), defaults, "
          f"{os.cpu_count()} cores, one thread per rank")
    print(f"{'size':>6} {'ranks':>5} {'wall [s]':>9} {'Bloch':>7} {'inner CG':>8} {'rest':>7} "
          f"{'inner it.':>9} {'peak MB':>8}")
    for size, count, run in rows:
        print(f"{size:>5}² {count:>5} {run['wall']:9.1f} {run['bloch']:7.1f} {run['inner']:8.1f} "
              f"{run['rest']:7.1f} {run['iterations']:9d} {run['memory']:8.0f}")
    for count in args.ranks:
        mine = [(size ** 2, run["wall"]) for size, n, run in rows if n == count]
        print(f"wall ∝ pixels^p with {count} rank(s): p = "
              f"{exponent(*zip(*mine)):.2f}" if len(mine) > 1 else "")
    plot(args.plot, rows, args.ranks)
    print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
