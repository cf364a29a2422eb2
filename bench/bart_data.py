"""A test set made entirely by BART, reconstructed by blochmap and by ``bart moba --bloch``.

Everything the reconstructions see is made by BART commands (v0.8, Debian package ``bart``),
run with subprocess in the output folder; their command lines are kept in ``commands.sh``:

* ``bart traj -x 32 -y 32 -r -o 2``: 32 radial spokes of 64 samples, 2× oversampled for 32²,
  −15.75 … 15.75 cycles per FOV in steps of 0.5 (symmetric, no sample at k = 0; ``-x 64``
  without ``-o 2`` runs to 31.5, twice too far for 32²); angles 90°, 84.4°, … (180°/32 steps).
* ``bart phantom -x 32 -T -b -s 4 -k -t traj``: the analytic (continuous, no inverse crime)
  k-space of BART's tubes phantom, one geometry basis per compartment (dim 6: basis 0 the
  background, 1…10 the tubes) times BART's 4 analytic coil sensitivities (dim 3).  Its scale
  is the pixel-sum DFT / N² (irrelevant: the noise is relative, blochmap normalises the data).
  ``bart phantom -x 32 -T -b`` gives the rasterised basis images for the truth.
* ``bart sim --ODE`` per compartment: IR-bSSFP, TR 4.5 ms, TE 2.25 ms, FA 45°, Hamming-windowed
  sinc of 0.9 ms, BWTP 3.5, perfect inversion, α/2 preparation with ``ppl = TR/2`` (the
  thesis timing, bench/reconstruct.py), 300 TRs, ``--other ode-tol=1e-6``.  BART's default
  1e-5 is 1.1e-4 off blochmap's signal; 1e-7 made BART's solver wrong by 3e-2 and 1e-8 did not
  finish in minutes.  The signals are demodulated (no sign change from TR to TR) and used as
  BART makes them; ``bart join 6`` and ``bart transpose 5 10``: basis in dim 6, TR in dim 10.
* ``bart fmac -s 64`` (sum over dim 6): k-space (1, 64, 32, 4, 1, …, 300 in dim 10); spoke j
  has the same angle in every TR (multi-inversion "aligned": spoke j = inversion experiment j).
* ``bart noise -s SEED -n VAR``, VAR = (0.01 · RMS)², RMS = √mean|y|² of the noiseless data
  (BART's ``-n`` is E|n|²: measured 4.00 for -n 4).

Compartments: tubes 1…9 carry the thesis's gold-standard T1/T2 (service/phantom.py
THESIS_T1/THESIS_T2), tube 10 T1 0.3 s / T2 0.04 s, the background T1 2 s / T2 0.25 s (the
ends of the spread 0.3–2 s / 0.04–0.25 s).  At 32² BART's tubes have 10–14 pixels (radius
≈ 2 px; blochmap's own tubes 21–23), 2–4 of them eroded, and a 1-pixel wall of nothing
separates each from the background.

blochmap input (docs/formats.md "BART"): ``ksp`` (``ksp_alt`` with ``--flip-alternate``) and
``traj`` .cfl/.hdr, ``blochmap.toml`` (the protocol without receiver_phase, FOV 0.2 m, the file
bases) and ``truth.npz``: T1, T2 [s], label (1…10 tubes, 11 background, 0 nothing) and eroded
(the label where the 4 neighbours share it), map[iy, ix] (BART images are img[x, y]).
``blochmap reconstruct DIR/blochmap.toml -o DIR/maps.h5`` runs with the defaults as a
subprocess, timed end to end; /T1, /T2, /M0, /coils are read with h5py.  blochmap detects the
receiver phase: BART's data as "rf" (lag-one correlation +0.99 as read).  ``--flip-alternate``
multiplies every other TR by −1 for blochmap (the data of a fixed receiver phase, detected as
"fixed" and demodulated; the emulation used before the option landed): the same maps.

``bart moba --bloch`` (unless --no-bart-moba) with bench/reconstruct.py's settings (BART's
tutorial values, 14 steps) on BART's data, with the 4 coils and compressed to one
(``bart cc -A -S -p 1``); the repeated acquisitions of each spoke in 5 consecutive TRs are
averaged (``bart reshape``, ``bart avg``; blochmap's trs_per_frame = 5 does the same) to 60
frames of 32 spokes, and ``--seq …,av-spokes=5`` averages moba's model alike.

Checks printed before the table: bart sim against ``blochmap simulate`` (same protocol; its
signal alternates and is demodulated by (−1)^n); BART's analytic k-space against blochmap's
NUFFT of BART's image taken as map[iy, ix] = img[ix, iy] and three wrong ways; max |k| against
N/2; pixels and eroded pixels per tube; the noise level; after the runs |M0| against the
phantom (both orientations), blochmap's coil maps against BART's, and the support.
Table: per tube the true T1/T2 and the error of the tube's median T1 / T2 on the eroded
pixels per method (|median estimate / true − 1|, the metric of docs/reconstruction.md), the
worst tube's median |pixel error| (scatter included), the worst and mean over tubes 1…10 (the
background row apart), the worst of the thesis tubes, and the wall times.  Exit status 0 (a failed method is reported in the table).

Measured (seed 0, 2 cores, 1 thread each; worst tube T1 / T2, mean over tubes):

* blochmap defaults 5.2 / 7.6 % (tubes 8 / 1), mean 2.7 / 3.3 %, median |pixel error| of the
  worst tube 7.2 / 9.3 %, 47 s: the target met (seed 1: 4.4 / 9.8 %).  It took the
  edge-preserving weights of the high-frequency R1/R2 penalty (``edge_threshold``,
  docs/reconstruction.md); with the quadratic penalty of before (``--edge-threshold 0``)
  17.2 / 24.1 %, every tube low in both maps (signed mean −7.3 / −13.4 %): the penalty took the
  high frequencies of the jump at each tube edge, 1 px from the contrasting background.
  With --flip-alternate the same maps.
* "blochmap wav" (``--regularization wavelet --smoothing 0``: the thesis's joint l1-wavelet
  regularization with FISTA) 7.2 / 11.1 %, mean 3.7 / 4.8 %, but with pixel scatter (median
  |pixel error| of the worst tube 10.3 / 30.5 %), 69 s.
* moba 4 coils 85.4 / 34.5 %, 273 s; moba 1 coil 40.4 / 4.5 %, 61 s.
  The whole run takes 7–9 minutes on a shared machine (--no-bart-moba: 2).
* Diagnosis options, with the defaults: ``--no-background`` 1.0 / 0.6 %; ``--size 64`` 1.1 /
  1.1 % (δ 0.001).  With the quadratic penalty (measured before the weights): not the cause
  were the signals (bart sim vs blochmap simulate ≤ 4e-5 of 0.38), noise (``--noise 0``: the
  same to 0.1 %), sub-pixel edges (``--raster``: 21.8 / 28.9 %), the coil model (blochmap's coils
  correlate 1.000 with BART's), orientation and trajectory scaling (checks above), time binning
  and convergence (``--steps 20`` 15.7 / 22.7 %).

Run: python bench/bart_data.py [--out DIR] [--seed 0] [--more-seeds N] [--steps N] [--flip-alternate]
     [--no-bart-moba] [--blochmap-option=--smoothing=0 …] [--threads 1]
     diagnosis: [--size 64] [--noise 0] [--raster] [--no-background]
"""
from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from blochmap.service.io import read_cfl, write_cfl
from blochmap.service.phantom import THESIS_T1, THESIS_T2

IMAGE_SIZE = 32
COILS = 4
REPETITIONS = 300
NOISE = 0.01  #: noise std relative to the RMS of the noiseless data
FOV_M = 0.2
TR, TE, FLIP_ANGLE_DEG, RF_DURATION, BWTP = 4.5e-3, 2.25e-3, 45.0, 0.9e-3, 3.5
RF_WINDOW = 0.46  #: Hamming, BART's sinc window
ODE_TOLERANCE = 1e-6
#: T1, T2 [s] of BART's basis images 1…10 (tubes): the thesis's gold standard (labels 1…9 of
#: blochmap's phantom) for tubes 1…9, then the ends of the spread for tube 10 and (basis 0)
#: the background.
TUBE_T1 = THESIS_T1 + (0.3,)
TUBE_T2 = THESIS_T2 + (0.04,)
BACKGROUND_T1, BACKGROUND_T2 = 2.0, 0.25
N_BASIS = 1 + len(TUBE_T1)
BACKGROUND = N_BASIS  #: label of the background in the truth (tubes are 1…10)
#: moba's settings of bench/reconstruct.py (BART's Bloch tutorial values): BART_OPTIONS,
#: BART_STEPS, BART_ALPHA_MIN there.
MOBA_OPTIONS = ("--other", "pinit=3:1:1:1,pscale=1:1:3:0", "--scale_data=5000.",
                "--scale_psf=1000.", "--normalize_scaling", "-C250", "-s0.95", "-B0.001",
                "-o1", "-R3", "-N")
MOBA_STEPS = 14
MOBA_ALPHA_MIN = 0.0005
MOBA_TRS_PER_FRAME = 5
#: blochmap's second run: joint l1-wavelet regularization (FISTA, the thesis's) without the
#: fixed high-frequency R1/R2 penalty, which on these small tubes biases both maps low.
THESIS_REGULARIZATION = ("--regularization", "wavelet", "--smoothing", "0")


# -- BART files and commands -------------------------------------------------------------------
class Bart:
    """Runs ``bart`` commands in one folder and records them in ``commands.sh``."""

    def __init__(self, folder: Path, threads: str):
        self.folder = folder
        self.env = dict(os.environ, OMP_NUM_THREADS=threads)
        self.log = folder / "commands.sh"
        self.log.write_text("#!/bin/sh\n# BART commands of bench/bart_data.py, run in this "
                            "folder\n")

    def __call__(self, *arguments, timeout: float | None = None, output: Path | None = None):
        command = ["bart", *map(str, arguments)]
        with self.log.open("a") as log:
            log.write(shlex.join(command) + "\n")
        stdout = output.open("w") if output else subprocess.PIPE
        try:
            process = subprocess.run(command, cwd=self.folder, env=self.env, text=True,
                                     stdout=stdout, stderr=subprocess.STDOUT, timeout=timeout)
        finally:
            if output:
                stdout.close()
        if process.returncode != 0:
            text = output.read_text() if output else process.stdout
            last = (text.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"{shlex.join(command)}: exit status {process.returncode}: "
                               f"{last}")
        return process.stdout


def bart_sequence(repetitions: int = REPETITIONS) -> str:
    """BART's --seq string (as bench/reconstruct.py: ppl = TR/2 is the thesis's α/2 – TR/2)."""
    return (f"IR-BSSFP,TR={TR:g},TE={TE:g},Nrep={repetitions},pinv,ppl={TR / 2:g},"
            f"Trf={RF_DURATION:g},FA={FLIP_ANGLE_DEG:g},BWTP={BWTP:g}")


@dataclass
class DataSet:
    """What make_dataset wrote and measured."""

    folder: Path
    truth: dict
    signals: np.ndarray  #: (N_BASIS, REPETITIONS) complex, BART's, basis 0 = background
    k_max: float
    rms: float
    noise_rms: float  #: measured √mean|noise|²
    phantom: np.ndarray  #: `bart phantom -T` image as map[iy, ix]
    seconds: float
    size: int  #: image edge N [px]; N spokes of 2N samples
    noise: float
    raster: bool  #: k-space by `bart nufft` of the rasterised images instead of `phantom -k`
    background: bool  #: False: the background compartment carries no signal


def make_dataset(folder: Path, seed: int, bart: Bart, size: int = IMAGE_SIZE,
                 noise: float = NOISE, raster: bool = False,
                 background: bool = True) -> DataSet:
    """The BART test set in ``folder``: traj, basis k-space, signals, ksp (noisy), truth.

    For diagnosis only: ``raster``: the basis k-space is ``bart nufft`` of BART's rasterised
    coil × basis images (a pixel-exact object, no sub-pixel edges) instead of the analytic
    ``bart phantom -k``; ``background=False``: the background's signal is scaled by 0 (isolated
    tubes, like blochmap's own phantoms)."""
    start = time.perf_counter()
    n = size
    bart("traj", "-x", n, "-y", n, "-r", "-o", 2, "traj")
    if raster:
        bart("phantom", "-x", n, "-T", "-b", "-s", COILS, "coil_basis")
        bart("nufft", "traj", "coil_basis", "kbasis")
    else:
        bart("phantom", "-x", n, "-T", "-b", "-s", COILS, "-k", "-t", "traj", "kbasis")
    bart("phantom", "-x", n, "-T", "-b", "basis")
    bart("phantom", "-x", n, "-T", "tubes")  # for the checks: image, its k-space, the coils
    bart("phantom", "-x", n, "-T", "-k", "-t", "traj", "tubes_k")
    bart("phantom", "-x", n, "-S", COILS, "sens")
    t1 = (BACKGROUND_T1,) + TUBE_T1
    t2 = (BACKGROUND_T2,) + TUBE_T2
    names = []
    for index, (a, b) in enumerate(zip(t1, t2)):
        names.append(f"signal_{index:02d}")
        bart("sim", "--ODE", "--other", f"ode-tol={ODE_TOLERANCE:g}", "--seq", bart_sequence(),
             "-1", f"{a:g}:{a:g}:1", "-2", f"{b:g}:{b:g}:1", names[-1])
        if index == 0 and not background:
            bart("scale", 0, names[-1], "signal_00_off")
            names[-1] = "signal_00_off"
    bart("join", 6, *names, "signals_te")
    bart("transpose", 5, 10, "signals_te", "signals")
    bart("fmac", "-s", 1 << 6, "kbasis", "signals", "ksp_clean")
    clean = read_cfl(folder / "ksp_clean")
    rms = float(np.sqrt(np.mean(np.abs(clean) ** 2)))
    add_noise(bart, seed, noise * rms, "ksp")
    noisy = read_cfl(folder / "ksp")
    noise_rms = float(np.sqrt(np.mean(np.abs(noisy - clean) ** 2)))
    trajectory = read_cfl(folder / "traj")
    signals = np.stack([read_cfl(folder / f"signal_{index:02d}").reshape(-1)
                        for index in range(N_BASIS)])  # as simulated (before --no-background)
    truth = make_truth(read_cfl(folder / "basis"), t1, t2, background)
    np.savez(folder / "truth.npz", **truth)
    phantom = np.abs(read_cfl(folder / "tubes").reshape(n, n)).T
    if not background:
        phantom = (truth["label"] > 0).astype(float)
    return DataSet(folder, truth, signals, float(np.abs(trajectory).max()), rms, noise_rms,
                   phantom, time.perf_counter() - start, size, noise, raster, background)


def add_noise(bart: Bart, seed: int, sigma: float, output: str) -> None:
    """``output`` = ksp_clean plus BART's complex Gaussian noise of E|n|² = sigma² (seed)."""
    bart("noise", "-s", seed, "-n", f"{sigma ** 2:.9g}", "ksp_clean", output)


def make_truth(basis: np.ndarray, t1, t2, background: bool = True) -> dict:
    """Per-pixel T1, T2 [s], label and 4-neighbour-eroded label, map[iy, ix].

    BART images are img[x, y] (dim 0 = x), so each basis image is transposed.  Label k = 1…10 is
    basis image k (a tube), the background (basis 0) is BACKGROUND (0 when it has no signal);
    0 nothing.
    """
    n = basis.shape[0]
    images = np.abs(basis.reshape(n, n, N_BASIS)).transpose(1, 0, 2)
    label = np.zeros((n, n), np.int16)
    maps = {"T1": np.zeros((n, n), np.float32), "T2": np.zeros((n, n), np.float32)}
    for index in range(0 if background else 1, N_BASIS):
        inside = images[..., index] > 0.5
        if np.any(label[inside]):
            raise RuntimeError("BART's basis images overlap")
        label[inside] = BACKGROUND if index == 0 else index
        maps["T1"][inside], maps["T2"][inside] = t1[index], t2[index]
    padded = np.pad(label, 1)
    centre = padded[1:-1, 1:-1]
    same = ((centre == padded[:-2, 1:-1]) & (centre == padded[2:, 1:-1])
            & (centre == padded[1:-1, :-2]) & (centre == padded[1:-1, 2:]))
    return {**maps, "label": label, "eroded": np.where(same, label, 0).astype(np.int16)}


# -- blochmap ------------------------------------------------------------------------------------
def blochmap_command() -> list:
    """The blochmap CLI of this interpreter's environment."""
    beside = Path(sys.executable).parent / "blochmap"
    return [str(beside)] if beside.exists() else [shutil.which("blochmap") or "blochmap"]


def write_blochmap_input(data: DataSet, flip_alternate: bool, source: str = "ksp",
                         name: str = "blochmap.toml") -> Path:
    """The protocol TOML ``name`` naming the k-space ``source`` (BART's, or its (−1)^TR copy)
    and the trajectory."""
    kspace = source
    if flip_alternate:
        kspace = f"{source}_alt"
        k = read_cfl(data.folder / source)
        shape = [1] * k.ndim
        shape[10] = REPETITIONS  # BART's TIME dimension
        signs = ((-1.0) ** np.arange(REPETITIONS)).reshape(shape)
        write_cfl(data.folder / kspace, k * signs)
    protocol = data.folder / name
    protocol.write_text(
        f'# blochmap protocol of the BART test set (bench/bart_data.py)\n'
        f'kspace = "{kspace}"\ntrajectory = "traj"\n'
        f"tr_s = {TR!r}\nte_s = {TE!r}\nflip_angle_deg = {FLIP_ANGLE_DEG!r}\n"
        f"rf_duration_s = {RF_DURATION!r}\nbwtp = {BWTP!r}\nimage_size = {data.size}\n"
        f'fov_m = {FOV_M!r}\nrf_window = {RF_WINDOW!r}\ninversion = "ideal"\n'
        f'sequence_type = "IR-bSSFP"\n')
    return protocol


@dataclass
class Result:
    """One reconstruction: wall seconds, maps (map[iy, ix]) or the reason it failed."""

    name: str
    seconds: float = float("nan")
    maps: dict = field(default_factory=dict)
    failure: str = ""
    note: str = ""


def run_blochmap(protocol: Path, options: list, threads: str, name: str = "blochmap") -> Result:
    """``blochmap reconstruct protocol -o maps.h5`` timed end to end; /T1 /T2 /M0 via h5py."""
    import h5py

    output = protocol.parent / f"maps-{name.replace(' ', '-')}.h5"
    command = [*blochmap_command(), "reconstruct", str(protocol), "-o", str(output), *options]
    env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads,
               MKL_NUM_THREADS=threads)
    start = time.perf_counter()
    process = subprocess.run(command, env=env, text=True, capture_output=True)
    seconds = time.perf_counter() - start
    (protocol.parent / f"{name}.log").write_text(process.stdout + process.stderr)
    if process.returncode != 0:
        last = (process.stderr.strip().splitlines() or ["no output"])[-1]
        return Result(name, seconds, failure=f"exit status {process.returncode}: {last}")
    with h5py.File(output, "r") as file:
        maps = {key: file[key][...] for key in ("T1", "T2", "M0", "coils")}
        residual = file.attrs["residual"]
    note = (f"{shlex.join(command[1:])}\n    {len(residual)} Gauss-Newton steps, residual "
            f"{residual[0]:.4g} → {residual[-1]:.4g}")
    return Result(name, seconds, maps, note=note)


# -- BART moba ---------------------------------------------------------------------------------
def run_moba(data: DataSet, bart: Bart, coils: int, steps: int, timeout: float) -> Result:
    """``bart moba --bloch`` on BART's (demodulated) data, 5 TRs per spoke averaged."""
    name = f"moba {coils}c"
    per = MOBA_TRS_PER_FRAME
    frames = REPETITIONS // per
    suffix = f"_{coils}c"
    try:
        # TR t = a + per·f → dims 10 (a) and 11 (f); mean over a; frames to dim 5 (moba's TE dim)
        bart("reshape", (1 << 10) | (1 << 11), per, frames, "ksp", "moba_reshaped")
        bart("avg", 1 << 10, "moba_reshaped", "moba_averaged")
        bart("transpose", 5, 11, "moba_averaged", "moba_ksp_4c")
        kspace = "moba_ksp_4c"
        if coils != COILS:
            kspace = f"moba_ksp{suffix}"
            bart("cc", "-A", "-S", "-p", coils, "moba_ksp_4c", kspace)
        bart("repmat", 5, frames, "traj", "moba_traj")
        bart("index", 5, frames, "moba_TI")
        size = f"{data.size}:{data.size}:1"
        arguments = ("moba", "--bloch", "--sim", "STM", "--img_dims", size,
                     "--seq", f"{bart_sequence()},av-spokes={per}", *MOBA_OPTIONS,
                     f"-i{steps}", f"-j{MOBA_ALPHA_MIN:g}", "-d4", "-t", "moba_traj", kspace,
                     "moba_TI", f"moba_reco{suffix}", f"moba_sens{suffix}")
        start = time.perf_counter()
        bart(*arguments, timeout=timeout, output=data.folder / f"moba{suffix}.log")
        seconds = time.perf_counter() - start
    except subprocess.TimeoutExpired:
        return Result(name, timeout, failure=f"timed out after {timeout:g} s")
    except RuntimeError as error:
        return Result(name, failure=str(error))
    reco = read_cfl(data.folder / f"moba_reco{suffix}")
    maps = moba_maps(reco, data.size)
    return Result(name, seconds, maps, note=f"bart {shlex.join(map(str, arguments[:-5]))} …")


def moba_maps(reco: np.ndarray, n: int) -> dict:
    """T1, T2 [s], M0 map[iy, ix] from moba's (x, y, …, R1/M0/R2/B1 in dim 6) output (the
    central N×N of a larger grid, transposed: BART's dim 0 is x)."""
    maps = reco.reshape(reco.shape[0], reco.shape[1], -1)
    x0, y0 = (maps.shape[0] - n) // 2, (maps.shape[1] - n) // 2
    central = np.transpose(maps[x0:x0 + n, y0:y0 + n], (1, 0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"T1": 1.0 / central[..., 0].real, "T2": 1.0 / central[..., 2].real,
                "M0": central[..., 1]}


# -- checks ---------------------------------------------------------------------------------------
def compare_signals(data: DataSet) -> str:
    """Largest |bart sim − demodulated blochmap simulate| over TRs, per compartment."""
    import h5py

    t1 = (BACKGROUND_T1,) + TUBE_T1
    t2 = (BACKGROUND_T2,) + TUBE_T2
    output = data.folder / "blochmap-simulate.h5"
    worst = []
    for index, (a, b) in enumerate(zip(t1, t2)):
        command = [*blochmap_command(), "simulate", "--seq", "ir-bssfp", "--tr", f"{TR!r}",
                   "--te", f"{TE!r}", "--fa", f"{FLIP_ANGLE_DEG!r}",
                   "--rf-duration", f"{RF_DURATION!r}", "--bwtp", f"{BWTP!r}",
                   "--repetitions", str(REPETITIONS), "--t1", f"{a!r}", "--t2", f"{b!r}",
                   "-o", str(output)]
        process = subprocess.run(command, text=True, capture_output=True)
        if process.returncode != 0:
            last = (process.stderr.strip().splitlines() or ["no output"])[-1]
            return f"blochmap simulate failed: {last}"
        with h5py.File(output, "r") as file:
            ours = file["signal"][...].reshape(-1) * (-1.0) ** np.arange(REPETITIONS)
        worst.append(float(np.max(np.abs(data.signals[index] - ours))))
    peak = float(np.max(np.abs(data.signals)))
    return (f"bart sim (--ODE, ode-tol {ODE_TOLERANCE:g}) vs blochmap simulate (demodulated): "
            f"max |Δ| per compartment {' '.join(f'{w:.1e}' for w in worst)} "
            f"(largest {max(worst):.1e}, |signal| ≤ {peak:.3f})")


def kspace_orientation(data: DataSet) -> str:
    """Relative residual of BART's analytic k-space of the tubes image (``phantom -T -k -t``)
    against blochmap's NUFFT (solver.fourier, docs/operators.md) of BART's rasterised image
    taken as map[iy, ix] = img[ix, iy] and as the three wrong alternatives (best complex scale
    each; the residual left at the right orientation is the rasterisation's partial volume)."""
    from blochmap.solver.fourier import NUFFT

    n = data.size
    trajectory = read_cfl(data.folder / "traj").real.reshape(3, 2 * n, n)
    points = np.stack([trajectory[0].T, trajectory[1].T], axis=-1).reshape(1, -1, 2)
    target = read_cfl(data.folder / "tubes_k").reshape(2 * n, n).T.reshape(-1)
    image = np.abs(read_cfl(data.folder / "tubes").reshape(n, n))
    residuals = {}
    for name, candidate in (("map[iy,ix]=img[ix,iy]", image.T), ("untransposed", image),
                            ("x flipped", image.T[:, ::-1]), ("y flipped", image.T[::-1])):
        model = NUFFT(points, (1, n, n))(candidate[None].astype(complex)).reshape(-1)
        scale = np.vdot(model, target) / np.vdot(model, model)
        residuals[name] = np.linalg.norm(target - scale * model) / np.linalg.norm(target)
        if name.startswith("map"):
            found = scale
    return ("k-space orientation: ‖bart phantom -k − c·NUFFT(image)‖/‖·‖ "
            + ", ".join(f"{name} {value:.3f}" for name, value in residuals.items())
            + f" (c = {found.real:.3g}{found.imag:+.1g}i: BART's k-space is the pixel-sum "
            "DFT / N²)")


def orientation(result: Result, data: DataSet) -> str:
    """Correlation of |M0| with the phantom image as map[iy, ix] and transposed; for blochmap
    also of its estimated coil maps with BART's (``phantom -S``), each normalised by its
    root-sum-of-squares, over the object; and the support."""
    if not result.maps:
        return f"{result.name}: no maps"
    m0 = np.abs(result.maps["M0"])
    m0 = np.where(np.isfinite(m0), m0, 0.0)
    as_is = np.corrcoef(m0.ravel(), data.phantom.ravel())[0, 1]
    swapped = np.corrcoef(m0.ravel(), data.phantom.T.ravel())[0, 1]
    inside = data.truth["label"] > 0
    support = m0 > 0
    text = (f"{result.name}: corr(|M0|, phantom map[iy, ix]) {as_is:.3f}, transposed "
            f"{swapped:.3f}; support {int(support.sum())} px ({int((support & inside).sum())} "
            f"of the {int(inside.sum())} object px)")
    if "coils" in result.maps:
        sens = read_cfl(data.folder / "sens").reshape(data.size, data.size, COILS)
        relative = []
        for maps in (result.maps["coils"], sens.transpose(2, 1, 0), sens.transpose(2, 0, 1)):
            rss = np.sqrt(np.sum(np.abs(maps) ** 2, axis=0))
            relative.append(np.abs(maps) / np.where(rss > 0, rss, 1.0))
        for name, truth in (("map[iy, ix]", relative[1]), ("transposed", relative[2])):
            values = [np.corrcoef(relative[0][j][inside], truth[j][inside])[0, 1]
                      for j in range(COILS)]
            text += f"; coils corr {name} " + " ".join(f"{v:.3f}" for v in values)
    return text


# -- report ---------------------------------------------------------------------------------------
def worst_tube(errors: dict) -> tuple:
    """(worst T1, worst T2, its tube for T1, for T2, mean T1, mean T2) over tubes 1…10."""
    labels = [label for label in range(1, BACKGROUND) if not np.isnan(errors[label][0])]
    worst = [max(labels, key=lambda k: errors[k][i]) for i in (0, 1)]
    return (errors[worst[0]][0], errors[worst[1]][1], worst[0], worst[1],
            float(np.mean([errors[k][0] for k in labels])),
            float(np.mean([errors[k][1] for k in labels])))


def print_seed_spread(data: DataSet, results: dict) -> None:
    """The default reconstruction's worst tube per noise seed, and its spread over the seeds:
    a tube of 2–4 eroded pixels moves by several percent with the noise alone."""
    print("\nblochmap defaults over noise seeds (the same BART set, other `bart noise -s`): "
          "worst tube T1 / T2 [%] (which tube), mean over tubes, wall time")
    rows = []
    for seed, result in results.items():
        if not result.maps:
            print(f"  seed {seed:3d}: FAILED ({result.failure})")
            continue
        row = worst_tube(tube_errors(result.maps, data.truth))
        rows.append(row)
        print(f"  seed {seed:3d}: {100 * row[0]:5.1f} / {100 * row[1]:5.1f}  ({row[2]} / {row[3]})"
              f"   mean {100 * row[4]:4.1f} / {100 * row[5]:4.1f}   {result.seconds:5.1f} s")
    if not rows:
        return
    values = np.array([row[:2] for row in rows]) * 100
    met = sum(t1 <= 10 and t2 <= 15 for t1, t2 in values)
    print(f"  worst tube over {len(rows)} seeds: median {np.median(values[:, 0]):.1f} / "
          f"{np.median(values[:, 1]):.1f} %, largest {values[:, 0].max():.1f} / "
          f"{values[:, 1].max():.1f} %; target ≤ 10 % / ≤ 15 % met on {met} of {len(rows)}")


def tube_errors(maps: dict, truth: dict, pixelwise: bool = False) -> dict:
    """Per label (tubes 1…10 and the background), T1 and T2 on the eroded pixels: |median
    estimate / true − 1| (the per-tube median error of every table in docs/reconstruction.md),
    or with `pixelwise` the median of the pixels' |estimate / true − 1| (also counts scatter)."""
    errors = {}
    for label in range(1, N_BASIS + 1):
        pixels = truth["eroded"] == label
        if not pixels.any():
            errors[label] = (float("nan"), float("nan"))
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            ratios = [maps[name][pixels] / truth[name][pixels] for name in ("T1", "T2")]
        errors[label] = tuple(float(np.median(np.abs(r - 1)) if pixelwise else abs(np.median(r) - 1))
                              for r in ratios)
    return errors


def print_table(data: DataSet, results: list) -> None:
    truth = data.truth
    done = [r for r in results if r.maps]
    errors = {r.name: tube_errors(r.maps, truth) for r in done}
    scatter = {r.name: tube_errors(r.maps, truth, pixelwise=True) for r in done}
    print("\nper-tube median relative error on eroded pixels [%] (T1 / T2): |median/true − 1|")
    header = "  tube  px  er  true T1  true T2" + "".join(f" {r.name:>16}" for r in done)
    print(header)
    for label in range(1, N_BASIS + 1):
        if label == BACKGROUND and not data.background:
            continue
        name = "bg" if label == BACKGROUND else str(label)
        pixels = truth["label"] == label
        line = (f"  {name:>4} {int(pixels.sum()):3d} {int((truth['eroded'] == label).sum()):3d} "
                f"{np.median(truth['T1'][pixels]):6.3f} s {np.median(truth['T2'][pixels]):6.3f} s")
        for r in done:
            t1, t2 = errors[r.name][label]
            line += f"  {100 * t1:6.1f} / {100 * t2:5.1f}"
        if label == BACKGROUND:
            print("  " + "-" * (len(header) - 2))
        print(line)
    tubes, thesis = range(1, BACKGROUND), range(1, len(THESIS_T1) + 1)
    for statistic, reduce, labels in (("worst tube", np.nanmax, tubes),
                                      ("mean over tubes", np.nanmean, tubes),
                                      ("worst of the thesis tubes 1-9", np.nanmax, thesis)):
        line = f"  {statistic:>32}"
        for r in done:
            values = [errors[r.name][label] for label in labels]
            t1, t2 = (reduce([v[i] for v in values]) for i in (0, 1))
            line += f"  {100 * t1:6.1f} / {100 * t2:5.1f}"
        print(line)
    line = f"  {'worst tube, median |pixel error|':>32}"
    for r in done:
        values = [scatter[r.name][label] for label in tubes]
        line += f"  {100 * np.nanmax([v[0] for v in values]):6.1f} / {100 * np.nanmax([v[1] for v in values]):5.1f}"
    print(line)
    line = f"  {'which worst tube (T1, T2)':>32}"
    for r in done:
        values = {label: errors[r.name][label] for label in range(1, BACKGROUND)}
        worst = [max(values, key=lambda k: np.nan_to_num(values[k][i], nan=-1.0))
                 for i in (0, 1)]
        line += f"  {worst[0]:>6} / {worst[1]:>5}"
    print(line)
    line = f"  {'wall time [s]':>32}"
    for r in done:
        line += f"  {r.seconds:14.1f}"
    print(line)
    empty = [label for label in tubes if not (truth["eroded"] == label).any()]
    if empty:
        print(f"  tubes without an eroded pixel (nan above; left out of the worst and the "
              f"mean): {', '.join(map(str, empty))}")
    for r in results:
        if r.failure:
            print(f"  {r.name}: FAILED ({r.failure}), {r.seconds:.1f} s")
    for target in (r for r in done if r.name.startswith("blochmap")):
        values = [errors[target.name][label] for label in range(1, BACKGROUND)]
        t1, t2 = (np.nanmax([v[i] for v in values]) for i in (0, 1))
        verdict = "met" if t1 <= 0.10 and t2 <= 0.15 else "NOT met"
        print(f"  target ({target.name}) worst tube ≤ 10 % T1 / ≤ 15 % T2: {verdict} "
              f"({100 * t1:.1f} % / {100 * t2:.1f} %)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="BART-made test set (tubes phantom, analytic radial k-space, bart sim "
                    "IR-bSSFP signals) reconstructed by blochmap and bart moba --bloch; "
                    "module docstring for details.")
    parser.add_argument("--out", type=Path, help="output folder (default: a new temporary one, "
                        "kept)")
    parser.add_argument("--seed", type=int, default=0, help="bart noise seed (0)")
    parser.add_argument("--more-seeds", type=int, default=0, metavar="N",
                        help="also reconstruct the set with the N next noise seeds (blochmap "
                        "defaults only) and print the worst tube's spread over the seeds (0)")
    parser.add_argument("--flip-alternate", action="store_true",
                        help="multiply every other TR by -1 for blochmap: data of a fixed "
                        "receiver phase (the emulation from before blochmap detected it)")
    parser.add_argument("--steps", type=int, help="blochmap Gauss-Newton steps (default: "
                        "blochmap's)")
    parser.add_argument("--blochmap-option", action="append", default=[], metavar="OPTION",
                        help="extra blochmap reconstruct option, repeatable, e.g. "
                        "--blochmap-option=--trs-per-frame=1 (diagnosis; none)")
    parser.add_argument("--no-bart-moba", action="store_true", help="skip bart moba")
    parser.add_argument("--bart-steps", type=int, default=MOBA_STEPS,
                        help=f"moba Gauss-Newton steps -i ({MOBA_STEPS})")
    parser.add_argument("--bart-timeout", type=float, default=600.0,
                        help="seconds before one moba run is stopped (600)")
    parser.add_argument("--threads", default="1",
                        help="OMP/OPENBLAS/MKL threads for blochmap and BART (1)")
    diagnosis = parser.add_argument_group("diagnosis (change the test set)")
    diagnosis.add_argument("--size", type=int, default=IMAGE_SIZE,
                           help=f"image edge N: N spokes of 2N samples; BART's tubes scale "
                           f"with the FOV ({IMAGE_SIZE})")
    diagnosis.add_argument("--noise", type=float, default=NOISE,
                           help=f"noise std relative to the data RMS ({NOISE:g})")
    diagnosis.add_argument("--no-background", action="store_true",
                           help="no signal from the background compartment (isolated tubes)")
    diagnosis.add_argument("--raster", action="store_true",
                           help="k-space by bart nufft of the rasterised images (pixel-exact "
                           "object) instead of the analytic bart phantom -k")
    args = parser.parse_args(argv)
    if args.size < 8 or args.noise < 0 or args.more_seeds < 0:
        parser.error("--size must be >= 8, --noise and --more-seeds >= 0")
    if shutil.which("bart") is None:
        parser.error("bart is not installed (apt-get install bart)")
    folder = args.out or Path(tempfile.mkdtemp(prefix="bart-data-"))
    folder.mkdir(parents=True, exist_ok=True)
    bart = Bart(folder, args.threads)
    version = bart("version").strip()

    data = make_dataset(folder, args.seed, bart, args.size, args.noise, args.raster,
                        not args.no_background)
    protocol = write_blochmap_input(data, args.flip_alternate)
    eroded = [int((data.truth["eroded"] == k).sum()) for k in range(1, BACKGROUND)]
    print(f"BART {version}; test set in {folder} ({data.seconds:.1f} s); "
          f"{os.cpu_count()} cores, threads {args.threads}")
    n = data.size
    kind = "bart nufft of the rasterised images" if data.raster else "analytic"
    kind += "" if data.background else ", background without signal"
    print(f"{n}² tubes phantom (bart phantom -T -b), {COILS} coils, {n} aligned spokes × "
          f"{REPETITIONS} TRs, {2 * n} samples, {kind} k-space; max |k| {data.k_max:.3f} "
          f"(N/2 = {n / 2:g}); noise rms {data.noise_rms:.3g} = "
          f"{100 * data.noise_rms / max(data.rms, 1e-30):.2f} % of the data rms {data.rms:.3g}")
    print(f"tube pixels {[int((data.truth['label'] == k).sum()) for k in range(1, BACKGROUND)]}, "
          f"eroded {eroded} (background {int((data.truth['eroded'] == BACKGROUND).sum())})")
    print(compare_signals(data))
    print(kspace_orientation(data))
    kspace = "(−1)^TR · BART's" if args.flip_alternate else "BART's, as made"
    print(f"blochmap input: {protocol} (k-space {kspace})")

    options = list(args.blochmap_option)
    if args.steps:
        options += ["--steps", str(args.steps)]
    results = [run_blochmap(protocol, options, args.threads)]
    if not args.blochmap_option:  # the thesis's regularization, without the high-frequency penalty
        results.append(run_blochmap(protocol, options + list(THESIS_REGULARIZATION), args.threads,
                                    "blochmap wav"))
    if not args.no_bart_moba:
        for coils in (COILS, 1):
            results.append(run_moba(data, bart, coils, args.bart_steps, args.bart_timeout))
    for result in results:
        if result.note:
            print(f"{result.name}: {result.note}")
    for result in results:
        print(orientation(result, data))
    print_table(data, results)
    if args.more_seeds:
        spread = {args.seed: results[0]}
        for seed in range(args.seed + 1, args.seed + 1 + args.more_seeds):
            add_noise(bart, seed, data.noise * data.rms, f"ksp_s{seed}")
            seeded = write_blochmap_input(data, args.flip_alternate, f"ksp_s{seed}",
                                          f"blochmap_s{seed}.toml")
            spread[seed] = run_blochmap(seeded, options, args.threads, f"blochmap s{seed}")
        print_seed_spread(data, spread)
    return 0


if __name__ == "__main__":
    sys.exit(main())
