"""End-to-end benchmark of ``blochmap simulate`` against ``bart sim --STM`` (issue #12, goal 4).

The commands as a user types them, process start-up, reading and writing included: a 64 × 64
T1 × T2 grid (T1 0.5–2 s, T2 0.03–0.3 s), IR-bSSFP, 1000 TRs, TR 4.5 ms, TE 2.25 ms, 45°,
1 ms sinc pulses BWTP 4, all sensitivities, pinned to one core (``taskset -c 0``, one thread).
The two tools run interleaved, ``--runs`` times each; the fastest run of each is compared.
Also printed: the largest difference of blochmap's signal to a tight-tolerance reference (rtol
1e-12) and of BART's, on a subset of the grid.

Run: python bench/simulate_cli.py [--runs 2] [--side 64]
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

TR, TE, FA_DEG, N_TR, TRF, BWTP = 0.0045, 0.00225, 45.0, 1000, 0.001, 4.0
ONE_CORE = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def pinned(command):
    return (["taskset", "-c", "0"] if shutil.which("taskset") else []) + command


def blochmap_command(side, output):
    return [sys.executable, "-m", "blochmap.service.cli", "simulate", "--seq", "ir-bssfp",
            "--tr", str(TR), "--te", str(TE), "--fa", str(FA_DEG), "--rf-duration", str(TRF),
            "--bwtp", str(BWTP), "--repetitions", str(N_TR), "--t1", f"0.5:2:{side}",
            "--t2", f"0.03:0.3:{side}", "-o", output]


def bart_command(side, base):
    seq = (f"IR-BSSFP,TR={TR},TE={TE},Nrep={N_TR},pinv,ppl={TR / 2},Trf={TRF},FA={FA_DEG},"
           f"BWTP={BWTP}")
    return ["bart", "sim", "--STM", "--seq", seq, "-1", f"0.5:2:{side}", "-2",
            f"0.03:0.3:{side}", f"{base}_sig", f"{base}_sens"]


def timed(command):
    environment = dict(os.environ, **ONE_CORE)
    start = time.perf_counter()
    subprocess.run(pinned(command), check=True, capture_output=True, env=environment)
    return time.perf_counter() - start


def accuracy(side, ours_path, bart_base):
    """Largest |S − S_ref| / max |S_ref| of both tools on every 97th grid point."""
    from blochmap.service.io import read_cfl, read_simulation
    from blochmap.solver.cvode import BlockIntegrator
    from blochmap.solver.parameters import Tissue
    from blochmap.solver.protocols import ir_bssfp
    from blochmap.solver.pulses import PulseShape
    from blochmap.solver.simulate import simulate

    t1, t2 = np.meshgrid(np.linspace(0.5, 2, side), np.linspace(0.03, 0.3, side), indexing="ij")
    picked = np.arange(0, side * side, 97)
    sequence = ir_bssfp(TR, TE, np.radians(FA_DEG), N_TR, PulseShape("sinc", TRF, BWTP))
    tight = BlockIntegrator(rtol=1e-12, atol=1e-14)
    reference = simulate(sequence, Tissue.from_times(t1.ravel()[picked], t2.ravel()[picked]),
                         integrator=tight).signal
    ours = read_simulation(ours_path)["signal"].reshape(side * side, N_TR)[picked]
    bart = read_cfl(f"{bart_base}_sig").reshape(N_TR, side * side).T[picked]
    demodulated = reference * (-1.0) ** np.arange(N_TR)  # BART's receiver follows the RF phase
    scale = np.abs(reference).max()
    return np.abs(ours - reference).max() / scale, np.abs(bart - demodulated).max() / scale


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2, help="runs of each tool (interleaved)")
    parser.add_argument("--side", type=int, default=64, help="grid side (side × side tissues)")
    args = parser.parse_args()
    if shutil.which("bart") is None:
        sys.exit("bart is not installed (apt-get install bart)")
    with tempfile.TemporaryDirectory() as folder:
        ours_path, bart_base = f"{folder}/sim.h5", f"{folder}/bart"
        times = {"blochmap simulate": [], "bart sim --STM": []}
        for run in range(args.runs):
            if os.path.exists(ours_path):
                os.remove(ours_path)
            times["blochmap simulate"].append(timed(blochmap_command(args.side, ours_path)))
            times["bart sim --STM"].append(timed(bart_command(args.side, bart_base)))
            print(f"run {run + 1}: " + ", ".join(f"{name} {values[-1]:.2f} s"
                                                 for name, values in times.items()), flush=True)
        ours_error, bart_error = accuracy(args.side, ours_path, bart_base)
    voxels = args.side ** 2
    best = {name: min(values) for name, values in times.items()}
    print(f"{args.side}×{args.side} grid, IR-bSSFP {N_TR} TRs, {TRF * 1e3:g} ms sinc BWTP {BWTP:g},"
          f" one core, end to end, fastest of {args.runs}:")
    for name, seconds in best.items():
        print(f"  {name:18s} {seconds:6.2f} s  ({seconds / voxels * 1e3:.3f} ms per voxel)")
    ratio = best["bart sim --STM"] / best["blochmap simulate"]
    print(f"  blochmap is {ratio:.2f}× faster (goal ≥ 3)")
    print(f"  signal vs rtol-1e-12 reference: blochmap {ours_error:.1e}, bart {bart_error:.1e}"
          " (of max |S|)")


if __name__ == "__main__":
    main()
