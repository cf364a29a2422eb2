"""IR-FLASH T1 mapping side by side (issue #13 part 5): blochmap, its Look-Locker fit, BART.

The issue's target data: ``blochmap phantom --sequence ir-flash --signals exact`` (tube signals
by exact matrix exponentials, not the CVODE engine the reconstruction uses; analytic k-space of
the discs), radial single shot, 32², 4 coils, 1 % noise, TR 3 ms, TE 1.5 ms, FA 6°, 0.6 ms sinc
of bwtp 2, TI 0, 1000 TRs.  Three reconstructions of the same ISMRMRD file, one after the
other, each timed end to end (wall time, start-up included):

* (a) ``blochmap reconstruct`` with the defaults (20 spokes per frame);
* (b) ``blochmap fit --model look-locker`` (gridded frames of 20 TRs, three-parameter fit, the
  Deichmann & Haase correction);
* (c) ``bart moba -L`` (BART's model-based Look-Locker T1: S(t) = M_ss − (M_ss + M0)·e^{−t·R1*}
  per pixel, with NLINV coils).  The raw data are converted to BART's layout (misc/mri.h):
  k-space (1, samples, 20 spokes, coils, 1, 50 frames), trajectory (3, samples, 20, 1, 1, 50)
  in cycles per FOV (ours unchanged, kz row 0), TI (1, 1, 1, 1, 1, 50) [s]: the mean start
  time of each frame's TRs after the inversion (TI + TR·n, as blochmap's Look-Locker fit
  takes them).  BART's output (x, y, …, (M_ss, M0, R1*) in dim 6) becomes T1 with BART's own
  ``bart looklocker`` (T1 = M0 / (M_ss·R1*), the Look-Locker correction of BART's docs), the
  central 32² transposed to map[iy, ix].

Printed: per tube the true T1 and each method's error of the tube median on the truth's
interior pixels (``/label``, ``/interior`` of ``OUT.truth.h5``), worst and mean |error|, wall
times.  Usage (shared machine: nice it)::

    nice -n 19 python bench/flash.py [--folder DIR] [--moba-option=-i12 …] [--no-bart]
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bart_data import Bart, blochmap_command
from blochmap.service.io import read_cfl, read_maps, read_raw, read_truth, write_cfl

SPOKES_PER_FRAME = 20
PHANTOM = ("--sequence", "ir-flash", "--trajectory", "radial-single-shot", "--size", "32",
           "--coils", "4", "--noise", "0.01", "--tr", "0.003", "--te", "0.0015", "--fa", "6",
           "--rf-duration", "0.0006", "--bwtp", "2", "--ti", "0", "--repetitions", "1000",
           "--signals", "exact", "--seed", "0")
#: ``moba -L`` settings of BART's IR-FLASH T1 tutorials: 10 Gauss-Newton steps, 300 inner
#: iterations, step size 0.95, R1* bound 0.3, reduction 3, α_min 0.001, l1-wavelet.
MOBA_OPTIONS = ("-L", "-l1", "-i10", "-C300", "-s0.95", "-B0.3", "-R3", "-j0.001", "-o1.0")


def run_timed(command: list, log: Path) -> tuple[float, str]:
    """Run `command` (one thread), write its output to `log`; (seconds, failure or "")."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    start = time.perf_counter()
    process = subprocess.run(command, env=env, text=True, capture_output=True)
    seconds = time.perf_counter() - start
    log.write_text(shlex.join(command) + "\n" + process.stdout + process.stderr)
    if process.returncode != 0:
        return seconds, (process.stderr.strip().splitlines() or ["no output"])[-1]
    return seconds, ""


def bart_input(raw, folder: Path) -> int:
    """Write ``ksp``, ``traj``, ``TI`` .cfl/.hdr for moba -L; returns the number of frames."""
    order = np.argsort(raw.repetition, kind="stable")
    protocol = raw.protocol
    frames = protocol.n_repetitions // SPOKES_PER_FRAME
    used = order[:frames * SPOKES_PER_FRAME]
    n_samples, n_coils = raw.n_samples, raw.n_coils
    # (acq, coils, samples) → (1, samples, spokes, coils, 1, frames)
    kspace = raw.kspace[used].reshape(frames, SPOKES_PER_FRAME, n_coils, n_samples)
    write_cfl(folder / "ksp", np.transpose(kspace, (3, 1, 2, 0))[None, :, :, :, None, :])
    trajectory = np.zeros((3, n_samples, SPOKES_PER_FRAME, 1, 1, frames), np.complex64)
    spokes = raw.trajectory[used].reshape(frames, SPOKES_PER_FRAME, n_samples, 2)
    trajectory[:2, :, :, 0, 0, :] = np.transpose(spokes, (3, 2, 1, 0))
    write_cfl(folder / "traj", trajectory)
    starts = protocol.ti + protocol.tr * np.arange(frames * SPOKES_PER_FRAME)
    times = starts.reshape(frames, SPOKES_PER_FRAME).mean(axis=1)
    write_cfl(folder / "TI", times.reshape(1, 1, 1, 1, 1, frames).astype(np.complex64))
    return frames


def run_moba(raw, folder: Path, size: int, options: tuple) -> tuple[float, str, np.ndarray | None]:
    """``bart moba -L`` and ``bart looklocker``; (seconds, failure, T1 map[iy, ix] or None)."""
    bart = Bart(folder, "1")
    bart_input(raw, folder)
    command = ("moba", *options, "-d4", "--img_dims", f"{size}:{size}:1", "-t", "traj", "ksp",
               "TI", "reco", "sens")
    start = time.perf_counter()
    try:
        bart(*command, output=folder / "moba.log")
        seconds = time.perf_counter() - start
        bart("looklocker", "-t", "0", "-D", f"{raw.protocol.ti:g}", "reco", "T1")
    except RuntimeError as error:
        return time.perf_counter() - start, str(error), None
    t1 = read_cfl(folder / "T1").real
    t1 = t1.reshape(t1.shape[0], t1.shape[1])
    x0, y0 = (t1.shape[0] - size) // 2, (t1.shape[1] - size) // 2
    return seconds, "", t1[x0:x0 + size, y0:y0 + size].T


def tube_errors(t1: np.ndarray, truth) -> np.ndarray:
    """Per tube: median T1 on the interior pixels / true T1 − 1."""
    errors = []
    for tube in range(1, int(truth.label.max()) + 1):
        inside = (truth.label == tube) & (truth.interior > 0)
        errors.append(np.median(t1[inside]) / truth.t1[inside][0] - 1)
    return np.array(errors)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", help="work folder (default: a new temporary one)")
    parser.add_argument("--moba-option", action="append", default=None,
                        help="replace BART's moba -L settings (repeat per option)")
    parser.add_argument("--no-bart", action="store_true", help="skip bart moba -L")
    args = parser.parse_args(argv)
    folder = Path(args.folder or tempfile.mkdtemp(prefix="bench-flash-"))
    folder.mkdir(parents=True, exist_ok=True)
    blochmap = blochmap_command()
    base = folder / "flash32"
    subprocess.run([*blochmap, "phantom", "-o", str(base), *PHANTOM], check=True,
                   capture_output=True)
    data, truth_path = f"{base}.ismrmrd.h5", f"{base}.truth.h5"
    truth, raw = read_truth(truth_path), read_raw(data)
    rows = []
    seconds, failure = run_timed([*blochmap, "reconstruct", data, "-o", str(folder / "maps.h5")],
                                 folder / "reconstruct.log")
    rows.append(("blochmap reconstruct, defaults", seconds, failure,
                 None if failure else read_maps(folder / "maps.h5")["T1"]))
    seconds, failure = run_timed([*blochmap, "fit", "--model", "look-locker", data, "-o",
                                  str(folder / "look-locker.h5")], folder / "look-locker.log")
    rows.append(("blochmap fit --model look-locker", seconds, failure,
                 None if failure else read_maps(folder / "look-locker.h5")["T1"]))
    if not args.no_bart:
        options = tuple(args.moba_option) if args.moba_option else MOBA_OPTIONS
        seconds, failure, t1 = run_moba(raw, folder, raw.image_shape[0], options)
        rows.append((f"bart moba {' '.join(options)}", seconds, failure, t1))
    print(f"data: blochmap phantom -o flash32 {shlex.join(PHANTOM)}\nfolder: {folder}")
    tubes = range(1, int(truth.label.max()) + 1)
    true_t1 = [truth.t1[truth.label == tube][0] for tube in tubes]
    print("tube      " + " ".join(f"{tube:>7d}" for tube in tubes) + "   worst    mean    time")
    print("T1 [s]    " + " ".join(f"{value:7.3f}" for value in true_t1))
    for name, seconds, failure, t1 in rows:
        if failure:
            print(f"{name}: failed after {seconds:.1f} s: {failure}")
            continue
        errors = 100 * tube_errors(t1, truth)
        print(f"{name}\n          " + " ".join(f"{value:+6.2f}%" for value in errors)
              + f" {np.abs(errors).max():6.2f}% {np.abs(errors).mean():6.2f}% {seconds:6.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
