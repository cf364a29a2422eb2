"""Multi-slice reconstruction as users start it: `blochmap reconstruct` on 1 rank vs 2 ranks.

Writes a two-slice ISMRMRD phantom (``blochmap phantom --slices 2``: the tube phantom twice,
idx.slice 0 and 1, each with its own noise), then times the whole command line — process
start, reading, both slices, writing — with ``mpiexec -n 1`` … ``-n N`` interleaved, fastest of
``--repeat`` runs each, one thread per rank.  Under MPI whole slices go to the ranks
(workers/slices.py).  Prints the wall times, the speed-up over one rank and whether the maps
of every rank count are identical.

Run: python bench/slices.py [--size 32] [--repetitions 600] [--slices 2] [--ranks 1,2] [--repeat 2]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from blochmap.service import io

BIN = Path(sys.executable).parent
ENVIRONMENT = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def command_line(ranks: int, raw: Path, output: Path) -> list[str]:
    command = [str(BIN / "blochmap"), "reconstruct", str(raw), "-o", str(output)]
    return command if ranks == 1 else [str(BIN / "mpiexec"), "-n", str(ranks), *command]


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=ENVIRONMENT)
    if done.returncode != 0:
        raise SystemExit(f"failed: {' '.join(command)}\n{done.stderr}")
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=32, help="image size N [32]")
    parser.add_argument("--repetitions", type=int, default=600, help="TRs [600]")
    parser.add_argument("--slices", type=int, default=2, help="slices [2]")
    parser.add_argument("--ranks", default="1,2", help="rank counts to compare [1,2]")
    parser.add_argument("--repeat", type=int, default=2, help="runs per rank count, interleaved [2]")
    args = parser.parse_args()
    ranks = [int(value) for value in args.ranks.split(",")]
    with tempfile.TemporaryDirectory() as folder:
        base = Path(folder) / "slices"
        subprocess.run([str(BIN / "blochmap"), "phantom", "-o", str(base), "--size", str(args.size),
                        "--slices", str(args.slices), "--repetitions", str(args.repetitions),
                        "--trajectory", "radial-single-shot"], check=True, env=ENVIRONMENT,
                       capture_output=True)
        raw = Path(f"{base}.ismrmrd.h5")
        times = {count: [] for count in ranks}
        for _ in range(args.repeat):
            for count in ranks:
                times[count].append(timed(command_line(count, raw, Path(folder) / f"maps{count}.h5")))
        reference = io.read_maps(Path(folder) / f"maps{ranks[0]}.h5")
        print(f"{args.slices} slices of {args.size}², {args.repetitions} TRs single shot; "
              f"blochmap reconstruct end to end, fastest of {args.repeat} interleaved runs")
        print(f"{'ranks':>5} {'wall [s]':>9} {'speed-up':>9} {'runs [s]':>20} {'maps identical':>15}")
        for count in ranks:
            maps = io.read_maps(Path(folder) / f"maps{count}.h5")
            same = all(np.array_equal(maps[name], reference[name]) for name in ("T1", "T2", "M0"))
            best = min(times[count])
            print(f"{count:>5} {best:>9.1f} {min(times[ranks[0]]) / best:>8.2f}× "
                  f"{', '.join(f'{t:.1f}' for t in times[count]):>20} {str(same):>15}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
