"""Benchmark of the Bloch + sensitivity engine (issue #2).

IR-bSSFP, 1000 TRs, 1 ms sinc pulses (BWTP 3.5), all four sensitivities, one core.  Reports
ms per voxel for the block-reuse path (tiles of 1024–4096 voxels) and the direct path, and —
when ``bart`` is installed — ``bart sim --STM`` and ``bart sim --ODE`` on the same T1 × T2 grid,
run side by side in this process, with ratios and the signal difference to BART.

Run: OMP_NUM_THREADS=1 python bench/simulate.py [--quick]
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from blochmap.solver.parameters import Tissue  # noqa: E402
from blochmap.solver.protocols import ir_bssfp  # noqa: E402
from blochmap.solver.pulses import PulseShape  # noqa: E402
from blochmap.solver.simulate import simulate  # noqa: E402

TR, TE, FA_DEG, N_TR, TRF, BWTP = 0.0045, 0.00225, 45.0, 1000, 0.001, 3.5


def grid(n):
    """n × n grid of T1 in [0.5, 2] s and T2 in [0.03, 0.3] s (BART's -1/-2 ranges)."""
    t1, t2 = np.meshgrid(np.linspace(0.5, 2.0, n), np.linspace(0.03, 0.3, n), indexing="ij")
    return t1.ravel(), t2.ravel()


def ours(n_voxels_side, path, tile):
    sequence = ir_bssfp(TR, TE, np.radians(FA_DEG), N_TR, PulseShape("sinc", TRF, BWTP))
    t1, t2 = grid(n_voxels_side)
    tissue = Tissue.from_times(t1, t2)
    start = time.perf_counter()
    result = simulate(sequence, tissue, path=path, tile_size=tile)
    return (time.perf_counter() - start) / tissue.size * 1e3, result


def bart(n_side, method):
    """ms per voxel of `bart sim` and its signal (T1-major like ours), or None."""
    if shutil.which("bart") is None:
        return None
    with tempfile.TemporaryDirectory() as folder:
        seq = (f"IR-BSSFP,TR={TR},TE={TE},Nrep={N_TR},pinv,ppl={TR / 2},Trf={TRF},"
               f"FA={FA_DEG},BWTP={BWTP}")
        command = ["bart", "sim", f"--{method}", "--seq", seq, "-1", f"0.5:2:{n_side}",
                   "-2", f"0.03:0.3:{n_side}", f"{folder}/sig", f"{folder}/sens"]
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        elapsed = time.perf_counter() - start
        from blochmap.service.io import read_cfl

        signal = read_cfl(f"{folder}/sig").reshape(N_TR, n_side, n_side)
    return elapsed / n_side ** 2 * 1e3, np.moveaxis(signal, 0, -1).reshape(n_side ** 2, N_TR)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller tiles")
    args = parser.parse_args()
    sides = [16] if args.quick else [32, 45, 64]  # 1024, 2025, 4096 voxels
    print(f"IR-bSSFP {N_TR} TRs, {TRF * 1e3:g} ms sinc BWTP {BWTP}, FA {FA_DEG}°, 1 core")
    rows = []
    for side in sides:
        ms, result = ours(side, "reuse", side * side)
        rows.append(("reuse", side * side, ms))
        print(f"  blochmap reuse  tile {side * side:5d} voxels: {ms:7.3f} ms/voxel")
    direct_ms, _ = ours(4, "direct", 16)
    print(f"  blochmap direct tile    16 voxels: {direct_ms:7.3f} ms/voxel")
    best = min(ms for _, _, ms in rows)
    side = sides[0]
    _, reference = ours(side, "reuse", side * side)
    demodulated = reference.signal * (-1.0) ** np.arange(N_TR)  # BART demodulates the RF phase
    for method in ("STM", "ODE"):
        measured = bart(side if method == "STM" else 4, method)
        if measured is None:
            print("  bart not installed: no comparison")
            break
        ms, signal = measured
        ratio = ms / best
        line = f"  bart sim --{method}: {ms:7.3f} ms/voxel  → blochmap reuse is {ratio:.1f}× faster"
        if method == "STM":
            difference = np.abs(np.abs(signal) - np.abs(demodulated)).max()
            line += f"; max | |S_bart| − |S_blochmap| | = {difference:.2e}"
        print(line)
    print(f"  direct / reuse time ratio: {direct_ms / best:.1f}")


if __name__ == "__main__":
    main()
