"""The C allocator's thresholds (service/allocator.py): `blochmap reconstruct` with them and with
glibc's own (``BLOCHMAP_ALLOCATOR=system``), side by side.

Writes a tube phantom of the thesis's single-shot protocol (1122 TRs, 6 coils, 1 % noise, as
bench/scale.py) and times the whole command line per rank count, the two allocator settings
interleaved, ``--repeat`` runs each.  Printed per run: wall time, the CPU time in user and in
kernel mode and the minor page faults of all processes of the command (``os.wait4``, the MPI
ranks included), and the largest resident memory of any of them; then, per
rank count, the fastest wall time of each setting and their ratio.

Run: python bench/allocator.py [--size 192] [--steps 6] [--ranks 1 2] [--repeat 2]
(192², 6 steps: about 1 minute per 2-rank run and 1.5 per 1-rank run on 2 cores)
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scale import phantom  # noqa: E402  (bench/scale.py: the thesis protocol's phantom)

BIN = Path(sys.executable).parent
SETTINGS = {"blochmap": {}, "system": {"BLOCHMAP_ALLOCATOR": "system"}}


def run(command: list[str], environment: dict) -> dict:
    """Wall time and the rusage of one command (``os.wait4``: the process and the descendants
    it waited for, e.g. mpiexec's ranks; ``ru_maxrss`` the largest of them)."""
    start = time.perf_counter()
    child = subprocess.Popen(command, env=environment, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: {' '.join(command)}\n{child.stderr.read().decode()}")
    return {"wall": wall, "user": usage.ru_utime, "sys": usage.ru_stime,
            "faults": usage.ru_minflt, "rss": usage.ru_maxrss / 1024}  # [MB]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=192, help="image size N [192]")
    parser.add_argument("--steps", type=int, default=6, help="Gauss-Newton steps (0: default) [6]")
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2], help="rank counts [1 2]")
    parser.add_argument("--repeat", type=int, default=2, help="runs per setting, interleaved [2]")
    args = parser.parse_args()
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as folder:
        raw = phantom(Path(folder), args.size, 1122, 6)
        command = [str(BIN / "blochmap"), "reconstruct", raw, "-o", str(Path(folder) / "maps.h5")]
        if args.steps:
            command += ["--steps", str(args.steps)]
        print(f"{args.size}², thesis protocol, {args.steps or 'default'} steps, one thread per "
              f"rank; blochmap reconstruct end to end (peak: the largest process of the run)")
        print(f"{'ranks':>5} {'allocator':>9} {'wall [s]':>9} {'user [s]':>9} {'sys [s]':>8} "
              f"{'faults':>9} {'peak [MB]':>10}")
        best = {}
        for ranks in args.ranks:
            line = command if ranks == 1 else [str(BIN / "mpiexec"), "-n", str(ranks), *command]
            for _ in range(args.repeat):
                for name, extra in SETTINGS.items():
                    figures = run(line, {**environment, **extra})
                    best[ranks, name] = min(best.get((ranks, name), float("inf")),
                                            figures["wall"])
                    print(f"{ranks:>5} {name:>9} {figures['wall']:>9.1f} {figures['user']:>9.1f} "
                          f"{figures['sys']:>8.1f} {figures['faults']:>9d} {figures['rss']:>10.0f}",
                          flush=True)
        for ranks in args.ranks:
            ours, system = best[ranks, "blochmap"], best[ranks, "system"]
            print(f"{ranks} rank(s): fastest {ours:.1f} s with blochmap's thresholds, {system:.1f} s "
                  f"with glibc's: {system / ours:.2f}×")
    return 0


if __name__ == "__main__":
    sys.exit(main())
