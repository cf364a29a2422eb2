"""MPI benchmark: 1 vs 2 ranks on 32×32 and 64×64 tube phantoms, side by side.

For every size it writes a phantom with ``blochmap phantom`` (radial multi-inversion, or
``--trajectory radial-single-shot``), runs the reconstruction once serially
(``BlochSignalModel``, ``ToeplitzNormal``) and once under ``mpiexec -n 2``
(``DistributedBlochModel``, the frame-split JᴴJ of workers/frames.py), and prints per run: wall
time of the reconstruction, the Bloch simulation (linearize: ODE), the coordinator's own ODE
share, the normal operator JᴴJ = Dᴴ(c_F²FᴴF)D of the FISTA and power iterations and the
coordinator's own frames of it (local compute), communication and waiting (the rest of those
calls and of the per-step set-up), the rest (NUFFT, J and Jᴴ of each Gauss–Newton step, coils,
FISTA arithmetic on rank 0), and the array bytes moved per JᴴJ application and per set-up;
then the 1-rank/2-rank ratios.

Usage:  python bench/mpi.py [--sizes 32 64] [--repetitions 100] [--steps 2] [--ranks 2]
        [--repeat 2] [--trajectory radial-single-shot]
        (``--steps 0``: the configuration's default step count.)  The 32×32 single-shot
        figures of docs/scaling.md: ``--sizes 32 --trajectory radial-single-shot
        --repetitions 600 --steps 0 --repeat 1``.
(``--run RAW --json OUT`` is the internal per-run mode started under mpiexec.)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

BIN = Path(sys.executable).parent


class TimedSerialModel:
    """BlochSignalModel with the statistics layout of DistributedBlochModel (1 rank)."""

    def __init__(self, setup):
        from blochmap.solver.bloch_model import BlochSignalModel

        self.inner = BlochSignalModel(setup)
        self.n_frames = self.inner.n_frames
        self.stats = defaultdict(lambda: defaultdict(float))

    def __getattr__(self, kind):
        method = getattr(self.inner, kind)

        def timed(*args):
            start = time.perf_counter()
            value = method(*args)
            seconds = time.perf_counter() - start
            self.stats[kind]["calls"] += 1
            self.stats[kind]["seconds"] += seconds
            self.stats[kind]["local_seconds"] += seconds
            return value
        return timed

    def close(self):
        self.inner.close()


def timed_serial_normal(fourier):
    """The serial Toeplitz FᴴF itself (so the temporal subspace recognises it), with an empty
    statistics table of DistributedToeplitzNormal's layout (JᴴJ is timed by
    :func:`time_serial_normal`)."""
    normal = fourier.normal()
    normal.stats = defaultdict(lambda: defaultdict(float))
    return normal


def time_serial_normal(stats: dict) -> None:
    """Time the serial JᴴJ (solver/moba.py ``_Normal``, solver/subspace.py ``SubspaceNormal``)
    into ``stats`` (this process only)."""
    from blochmap.solver import moba, subspace

    for kind in (moba._Normal, subspace.SubspaceNormal):
        kind._apply = kind._adjoint = _timed(kind._apply, stats)


def time_inner_solver() -> dict:
    """Time every inner solve of the Gauss–Newton steps (JᴴJ and the solver's own arithmetic;
    on several ranks the CG they run together, workers/solve.py); its statistics table."""
    from blochmap.solver import optimize

    stats = defaultdict(float)
    for name, solver in list(optimize.INNER_SOLVERS.items()):
        def timed(*args, _solver=solver, **kwargs):
            start = time.perf_counter()
            value = _solver(*args, **kwargs)
            stats["calls"] += 1
            stats["seconds"] += time.perf_counter() - start
            return value
        optimize.INNER_SOLVERS[name] = timed
    return stats


def _timed(apply, stats: dict):
    def timed(self, dx):
        start = time.perf_counter()
        value = apply(self, dx)
        seconds = time.perf_counter() - start
        for key, amount in (("calls", 1), ("seconds", seconds), ("local_seconds", seconds)):
            stats[key] += amount
        return value
    return timed


def run_once(raw_path: str, steps: int, json_path: str) -> int:
    """One reconstruction (under mpiexec or not); rank 0 writes the figures as JSON."""
    from blochmap.service import allocator, io
    from blochmap.service.config import ReconConfig
    from blochmap.service.reconstruct import reconstruct
    from blochmap.workers import bloch_world

    allocator.keep_freed_memory()  # as the command line does (service/allocator.py)
    with bloch_world() as world:
        if world.is_worker:
            return world.serve()
        models, normals = [], []
        factory = world.bloch_factory if world.size > 1 else TimedSerialModel
        normal_factory = world.normal_factory or timed_serial_normal

        def recording(setup):
            models.append(factory(setup))
            return models[-1]

        def recording_normal(fourier):
            normals.append(normal_factory(fourier))
            return normals[-1]
        normal_stats = defaultdict(float)
        if world.size == 1:
            time_serial_normal(normal_stats)
        inner_stats = time_inner_solver()
        raw = io.read_raw(raw_path)
        config = ReconConfig(steps=steps) if steps else ReconConfig()
        result = reconstruct(raw, config, log=lambda message: None, bloch_factory=recording,
                             normal_factory=recording_normal)
        stats = {kind: dict(values) for kind, values in models[0].stats.items()}
        stats.update({kind: dict(values) for kind, values in normals[0].stats.items()})
        if world.size == 1:
            stats["normal"] = dict(normal_stats)
        stats["inner"] = dict(inner_stats)
        import resource

        figures = {"ranks": world.size, "seconds": result.seconds, "stats": stats,
                   "voxels": int(result.support.sum()), "frames": models[0].n_frames,
                   "inner_iterations": int(sum(r.inner_iterations for r in result.reports)),
                   # kB on Linux: the coordinator's peak resident memory
                   "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        Path(json_path).write_text(json.dumps(figures))
    return 0


def measure(raw_path: str, ranks: int, steps: int, workdir: Path, repeat: int) -> dict:
    """Fastest of ``repeat`` reconstructions with ``ranks`` processes (figures of that run)."""
    runs = [measure_once(raw_path, ranks, steps, workdir) for _ in range(repeat)]
    return min(runs, key=lambda figures: figures["seconds"])


def measure_once(raw_path: str, ranks: int, steps: int, workdir: Path) -> dict:
    """Run one reconstruction with ``ranks`` processes and return its figures."""
    out = workdir / f"figures-{Path(raw_path).stem}-{ranks}.json"
    command = [sys.executable, __file__, "--run", raw_path, "--steps", str(steps),
               "--json", str(out)]
    if ranks > 1:
        command = [str(BIN / "mpiexec"), "-n", str(ranks), *command]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    subprocess.run(command, check=True, env=env)
    return json.loads(out.read_text())


def summary(figures: dict) -> dict:
    """Seconds per part and bytes per FISTA iteration from one run's figures."""
    stats = defaultdict(lambda: defaultdict(float), figures["stats"])
    ode = stats["linearize"]["seconds"]
    normal, normal_local = stats["normal"]["seconds"], stats["normal"]["local_seconds"]
    normal_serial = stats["normal"].get("serial_seconds", 0.0)
    setup = stats["sensitivities"]["seconds"] + stats["load"]["seconds"]
    setup_local = stats["sensitivities"]["local_seconds"] + stats["load"]["seconds"]
    moved = sum(stats["normal"].get(k, 0) for k in ("bytes_sent", "bytes_received"))
    iterations = max(stats["normal"]["calls"], 1)
    load_bytes = sum(stats[kind].get(k, 0) for kind in ("sensitivities", "load")
                     for k in ("bytes_sent", "bytes_received"))
    return {"total": figures["seconds"], "ode": ode,
            "ode_local": stats["linearize"]["local_seconds"],
            "normal": normal, "normal_local": normal_local,
            "fourier_local": stats["toeplitz"]["local_seconds"],
            "normal_serial": normal_serial,
            "communication": normal - normal_local - normal_serial
            + ode - stats["linearize"]["local_seconds"]
            + setup - setup_local,
            "inner": stats["inner"]["seconds"],
            # the inner solves include JᴴJ and its per-step set-up
            "rest": figures["seconds"] - ode - stats["inner"]["seconds"],
            "bytes_per_iteration": moved / iterations, "iterations": int(iterations),
            "linearize_bytes": (stats["linearize"].get("bytes_sent", 0)
                                + stats["linearize"].get("bytes_received", 0))
            / max(stats["linearize"]["calls"], 1),
            "load_bytes": load_bytes / max(stats["load"]["calls"], 1)}


def report(size: int, voxels: int, frames: int, serial: dict, parallel: dict, ranks: int) -> None:
    """Print one size's figures side by side with the ratios."""
    print(f"\n{size}×{size} phantom: {voxels} support voxels, {frames} frames, "
          f"{serial['iterations']} J/FᴴF/Jᴴ (FISTA + power iterations)")
    print(f"{'':34}{'1 rank':>12}{f'{ranks} ranks':>12}{'ratio':>9}")
    rows = [("reconstruction wall [s]", "total"), ("ODE (linearize) wall [s]", "ode"),
            ("  rank-0 ODE share [s]", "ode_local"),
            ("inner solves (JᴴJ, set-up, arithmetic) [s]", "inner"),
            ("JᴴJ = DᴴFᴴFD wall [s]", "normal"), ("  rank-0 JᴴJ share [s]", "normal_local"),
            ("    of which its FᴴF (1 rank) [s]", "fourier_local"),
            ("  rank-0 W, Wᴴ, scaling (2 ranks) [s]", "normal_serial"),
            ("communication + waiting [s]", "communication"),
            ("NUFFT, J, Jᴴ, rest (rank 0) [s]", "rest")]
    for label, key in rows:
        a, b = serial[key], parallel[key]
        ratio = f"{a / b:8.2f}×" if b > 1e-9 else "        –"
        print(f"{label:34}{a:12.3f}{b:12.3f}{ratio}")
    print(f"{'bytes per FISTA iteration':34}{serial['bytes_per_iteration']:12.0f}"
          f"{parallel['bytes_per_iteration']:12.0f}")
    print(f"{'bytes per linearize':34}{serial['linearize_bytes']:12.0f}"
          f"{parallel['linearize_bytes']:12.0f}")
    print(f"{'bytes per JᴴJ set-up (GN step)':34}{serial['load_bytes']:12.0f}"
          f"{parallel['load_bytes']:12.0f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--repetitions", type=int, default=100, help="TRs per inversion")
    parser.add_argument("--steps", type=int, default=2, help="Gauss-Newton steps (0: default)")
    parser.add_argument("--trajectory", default="radial-multi-inversion",
                        help="phantom trajectory (blochmap phantom --trajectory)")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=2, help="runs per case (fastest kept)")
    parser.add_argument("--run", help=argparse.SUPPRESS)
    parser.add_argument("--json", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.run:
        return run_once(args.run, args.steps, args.json)
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as directory:
        workdir = Path(directory)
        results = []
        for size in args.sizes:
            base = workdir / f"tubes{size}"
            subprocess.run([str(BIN / "blochmap"), "phantom", "-o", str(base), "--size",
                            str(size), "--repetitions", str(args.repetitions),
                            "--trajectory", args.trajectory],
                           check=True, capture_output=True)
            raw = f"{base}.ismrmrd.h5"
            serial = measure(raw, 1, args.steps, workdir, args.repeat)
            parallel = measure(raw, args.ranks, args.steps, workdir, args.repeat)
            results.append((size, serial, parallel))
        steps = args.steps or "default"
        print(f"blochmap MPI benchmark: {args.trajectory}, {steps} Gauss-Newton steps, "
              f"{args.repetitions} "
              f"TRs per inversion, {os.cpu_count()} cores, fastest of {args.repeat} runs, "
              f"load average before {load:.1f}")
        for size, serial, parallel in results:
            report(size, serial["voxels"], serial["frames"], summary(serial),
                   summary(parallel), args.ranks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
