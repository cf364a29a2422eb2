"""Reconstruction as users start it: `blochmap reconstruct` on 1 rank vs 2 ranks, end to end.

Writes an ISMRMRD tube phantom (``--slices 2``: the tube phantom twice, idx.slice 0 and 1,
each with its own noise; ``--slices 1`` one slice), then times the whole command line —
process start, reading, reconstruction, writing — as ``blochmap reconstruct`` (1 rank) and
``mpiexec -n N blochmap reconstruct``, interleaved, fastest of ``--repeat`` runs each.  Several
slices go to the ranks whole (workers/slices.py); one slice is split inside (Bloch voxels,
JᴴJ by coils or frames, docs/scaling.md).  ``--threads 1`` runs one thread per rank
(OMP/OpenBLAS); the default leaves the environment as a user has it.  Prints the wall times,
the speed-up over one rank and whether the maps of every rank count agree (identical, or the
largest relative difference).

Run: python bench/slices.py [--size 32] [--repetitions 600] [--slices 2] [--ranks 1,2]
     [--repeat 2] [--trajectory radial-single-shot] [--coils 4] [--threads 1]
Issue #12 goal 3 (32² multi-inversion, 300 TRs × 32 spokes, 4 coils):
     python bench/slices.py --slices 1 --trajectory radial-multi-inversion --repetitions 300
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
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def command_line(ranks: int, raw: Path, output: Path) -> list[str]:
    command = [str(BIN / "blochmap"), "reconstruct", str(raw), "-o", str(output)]
    return command if ranks == 1 else [str(BIN / "mpiexec"), "-n", str(ranks), *command]


def timed(command: list[str], environment: dict) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=environment)
    if done.returncode != 0:
        raise SystemExit(f"failed: {' '.join(command)}\n{done.stderr}")
    return time.perf_counter() - start


def _agreement(maps: dict, reference: dict) -> str:
    """'identical' or the largest relative difference of T1, T2, |M0| on the support."""
    worst = 0.0
    for name in ("T1", "T2", "M0"):
        if name not in maps:
            continue
        a, b = np.abs(np.asarray(maps[name])), np.abs(np.asarray(reference[name]))
        if not np.array_equal(a, b):
            worst = max(worst, float(np.max(np.abs(a - b)) / max(np.max(b), 1e-30)))
    return "identical" if worst == 0 else f"{worst:.1e}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=32, help="image size N [32]")
    parser.add_argument("--repetitions", type=int, default=600, help="TRs [600]")
    parser.add_argument("--slices", type=int, default=2, help="slices [2]")
    parser.add_argument("--ranks", default="1,2", help="rank counts to compare [1,2]")
    parser.add_argument("--repeat", type=int, default=2, help="runs per rank count, interleaved [2]")
    parser.add_argument("--trajectory", default="radial-single-shot",
                        choices=("radial-single-shot", "radial-multi-inversion"))
    parser.add_argument("--coils", type=int, default=4, help="receive coils [4]")
    parser.add_argument("--threads", choices=("user", "1"), default="user",
                        help="threads per rank: as the environment has them, or 1 [user]")
    args = parser.parse_args()
    environment = {**os.environ, **(ONE_THREAD if args.threads == "1" else {})}
    ranks = [int(value) for value in args.ranks.split(",")]
    with tempfile.TemporaryDirectory() as folder:
        base = Path(folder) / "slices"
        subprocess.run([str(BIN / "blochmap"), "phantom", "-o", str(base), "--size", str(args.size),
                        "--slices", str(args.slices), "--repetitions", str(args.repetitions),
                        "--trajectory", args.trajectory, "--coils", str(args.coils)],
                       check=True, env=environment, capture_output=True)
        raw = Path(f"{base}.ismrmrd.h5")
        times = {count: [] for count in ranks}
        for _ in range(args.repeat):
            for count in ranks:
                output = Path(folder) / f"maps{count}.h5"
                times[count].append(timed(command_line(count, raw, output), environment))
        reference = io.read_maps(Path(folder) / f"maps{ranks[0]}.h5")
        print(f"{args.slices} slice(s) of {args.size}², {args.repetitions} TRs {args.trajectory}, "
              f"{args.coils} coils, threads {args.threads}; blochmap reconstruct end to end, "
              f"fastest of {args.repeat} interleaved runs")
        print(f"{'ranks':>5} {'wall [s]':>9} {'speed-up':>9} {'runs [s]':>20} {'maps vs 1 rank':>15}")
        for count in ranks:
            maps = io.read_maps(Path(folder) / f"maps{count}.h5")
            best = min(times[count])
            print(f"{count:>5} {best:>9.1f} {min(times[ranks[0]]) / best:>8.2f}× "
                  f"{', '.join(f'{t:.1f}' for t in times[count]):>20} "
                  f"{_agreement(maps, reference):>15}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
