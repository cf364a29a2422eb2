"""Benchmark of the Bloch model-based reconstruction (issue #5), side by side with BART.

One 32×32 tube phantom (thesis tube values, 4 coils, 1% noise), single-shot radial IR-bSSFP,
600 TRs, 20 spokes per frame.  In the same run, one after the other, on one thread each:

* ``blochmap`` with the defaults (``ReconConfig()``): wall time of every Gauss–Newton step and
  its split into Bloch/ODE (``simulate_frames``), Fourier (NUFFT, its Toeplitz normal and
  PSF), the pointwise Bloch J/Jᴴ products and the rest (coils, CG/FISTA arithmetic).  The timers
  are wrappers installed by this script only and removed afterwards.
* ``bart moba --bloch`` on the same data exported to ``.cfl``: wall time of every Gauss–Newton
  step (from the arrival times of its ``-d4`` progress lines) and its Bloch forward
  simulation (its own ``Time = … s`` line after ``Started Forward Calculation``); moba runs
  on a pseudo-terminal so that its progress lines are flushed as they are printed.

Residuals are ‖y − F(x_k)‖ before each step in each tool's own data scaling (BART normalises
‖y‖ to 5000), so only their course is comparable.  Then the ratios and the per-tube median
relative errors of T1 and T2 on interior pixels (label == k and interior > 0) for both.

Conventions of the export (docs/physics.md): blochmap's phantom writes data as a scanner
does (receiver phase "rf": demodulated, no alternation from TR to TR), like BART's simulation;
data of receiver phase "fixed" (alternating with the bSSFP RF phase 0, π, …) would have every
spoke of TR n multiplied by (−1)^n.  BART dims (misc/mri.h): k-space
(1, samples, spokes per frame, coils, 1, frames), trajectory (3, samples, spokes per frame,
1, 1, frames) in cycles per FOV (ours unchanged, third row 0), a dummy TI file
(1, 1, 1, 1, 1, frames): moba's Bloch model takes its timing from ``--seq``, and moba asserts
that TI and k-space share the frame dimension 5.  ``ppl`` is BART's *preparation block
length*: the α/2 pulse (phase π) followed by free precession up to ``ppl``, after which the
first TR starts; the thesis/blochmap timing (first TR at TR/2) is ``ppl = TR/2``.  BART's sinc
is Hamming-windowed like ours (rf_window 0.46).  Outputs: (2N, 2N, …, 4 maps in dim 6) on the
2× grid in the order R1, M0, R2, B1, already multiplied back by ``pscale``; the central N × N
is taken and transposed (BART's dim 0 is x, ours is map[iy, ix]).

What BART needed (v0.8, CPU, this phantom; per-tube worst median error T1 / T2):

* manual parameter scaling: ``pscale=1:1:3:0`` (R2 scaled by 3, B1 fixed) as in BART's
  tutorial; with ``pscale=1:1:1:0`` three tubes run to the R1 bound (T1 = 1000 s) and
  ``pscale=1:1:10:0`` gives 36% / 27%;
* the data and PSF normalisation ``--scale_data=5000. --scale_psf=1000. --normalize_scaling``
  (hidden options, not listed by ``moba -h`` in v0.8) and ``-N``;
* ``pinit=3:1:1:1``; ``pinit=1:1:10:1`` (blochmap's T1 1 s, T2 0.1 s) gave 6.5% / 17%;
* l1-wavelet regularization: ``-l2`` gives 54% / 47%;
* Gauss–Newton steps and α_min: 8 steps 66% / 22% (residual rising in the last step),
  12 steps with -j 0.001 6.5% / 15%, with -j 0.0005 9.2% / 15%, 14 steps with -j 0.0001
  10% / 12%, with -j 0.0005 (the default here) 7.3% / 13%.  Its residual stops falling after
  about 10 steps; T2 of the long-T2 tubes stays 10–13% low.
* ``bart sim`` with the same ``--seq`` reproduces blochmap's demodulated signals of the
  tubes to 3e-5 (signal ≈ 0.38), so the export and the sequence description agree.

Run: python bench/reconstruct.py [--bart-steps 14] [--bart-timeout 600] [--no-bart]
"""
from __future__ import annotations

import argparse
import os
import pty
import re
import shutil
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

THREADS = "1"
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = THREADS  # before numpy/finufft load their thread pools

import numpy as np  # noqa: E402

import blochmap.service.reconstruct as pipeline  # noqa: E402
import blochmap.solver.bloch_model as bloch_model  # noqa: E402
from blochmap.service.config import ReconConfig  # noqa: E402
from blochmap.service.io import read_cfl, write_cfl  # noqa: E402
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom  # noqa: E402
from blochmap.solver.fourier import NUFFT, CartesianFFT, ToeplitzNormal  # noqa: E402

IMAGE_SIZE = 32
REPETITIONS = 600
#: Timer categories of the split, in print order.
PARTS = ("bloch_ode", "fourier", "bloch_products")
#: BART moba's documented/tutorial values (BART's Bloch moba tutorial, IR-bSSFP example):
#: initial values R1 = 3/s, M0 = 1, R2 = 1/s, B1 = 1; parameter scales R1 1, M0 1, R2 3, B1 0
#: (B1 fixed); data normalised to ‖y‖ = 5000 and PSF to 1000; FISTA step 0.95, R1 ≥ 0.001/s,
#: α reduction 3, l1-wavelet regularization (moba's default), α_min 0.0005; the same number
#: of Gauss–Newton steps as blochmap's default.  Tried on this phantom (module docstring).
BART_OPTIONS = ("--other", "pinit=3:1:1:1,pscale=1:1:3:0", "--scale_data=5000.",
                "--scale_psf=1000.", "--normalize_scaling", "-C250", "-s0.95", "-B0.001",
                "-o1", "-R3", "-N")
BART_STEPS = 14
BART_ALPHA_MIN = 0.0005


# -- blochmap, instrumented ------------------------------------------------------------------
class Stopwatch:
    """Seconds accumulated per category by wrappers around library callables."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self._busy = False
        self._originals = []

    def wrap(self, owner, name: str, category: str) -> None:
        """Replace ``owner.name`` by a timed wrapper (nested timed calls count once)."""
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            if self._busy:
                return original(*args, **kwargs)
            self._busy = True
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[category] += time.perf_counter() - start
                self._busy = False
        self._originals.append((owner, name, original))
        setattr(owner, name, timed)

    def snapshot(self) -> dict:
        """Copy of the accumulated seconds."""
        return dict(self.seconds)

    def restore(self) -> None:
        """Put every wrapped callable back."""
        for owner, name, original in reversed(self._originals):
            setattr(owner, name, original)
        self._originals.clear()


@contextmanager
def instrumented():
    """Timers on the Bloch simulation, the Fourier operators and the Bloch products, plus a
    snapshot of them before the IRGNM loop and after every Gauss–Newton step."""
    watch = Stopwatch()
    for owner in (bloch_model, pipeline):  # the model's linearize and the initial signal
        watch.wrap(owner, "simulate_frames", "bloch_ode")
    for operator in (NUFFT, CartesianFFT, ToeplitzNormal):
        for name in ("_apply", "_adjoint", "__init__"):
            watch.wrap(operator, name, "fourier")
    for name in ("jvp", "vjp", "column_norms"):
        watch.wrap(bloch_model.FrameSensitivities, name, "bloch_products")
    marks = []
    original_irgnm = pipeline.irgnm

    def irgnm(problem, x0, settings, rng, callback=None, on_linearized=None):
        marks.append(watch.snapshot())

        def after_step(report):
            marks.append(watch.snapshot())
            if callback is not None:
                callback(report)
        return original_irgnm(problem, x0, settings, rng, callback=after_step,
                              on_linearized=on_linearized)
    pipeline.irgnm = irgnm
    try:
        yield marks
    finally:
        pipeline.irgnm = original_irgnm
        watch.restore()


@dataclass
class Run:
    """What one reconstruction gave: total wall time, per-step rows, T1/T2 maps [s]."""

    seconds: float
    steps: list = field(default_factory=list)  #: dicts: seconds, parts…, residual
    maps: dict | None = None
    note: str = ""


def run_blochmap(raw) -> Run:
    """The default reconstruction with the per-step split."""
    with instrumented() as marks:
        result = pipeline.reconstruct(raw, ReconConfig(), log=lambda message: None)
    steps = []
    for report, before, after in zip(result.reports, marks, marks[1:]):
        row = {"seconds": report.seconds, "residual": report.residual,
               "inner": report.inner_iterations}
        for part in PARTS:
            row[part] = after.get(part, 0.0) - before.get(part, 0.0)
        steps.append(row)
    return Run(result.seconds, steps, {"T1": result.maps["T1"], "T2": result.maps["T2"]},
               f"ReconConfig() defaults, {len(steps)} Gauss-Newton steps")


# -- BART --------------------------------------------------------------------------------------
def bart_sequence(protocol) -> str:
    """moba's --seq string for the protocol (ppl = TR/2: the thesis's α/2 – TR/2 preparation)."""
    return (f"IR-BSSFP,TR={protocol.tr:g},TE={protocol.te:g},Nrep={protocol.n_repetitions},"
            f"pinv,ppl={protocol.tr / 2:g},Trf={protocol.rf_duration:g},"
            f"FA={protocol.flip_angle_deg:g},BWTP={protocol.bwtp:g}")


def export_bart(raw, spokes_per_frame: int, folder: Path) -> int:
    """Write ksp, traj and TI for moba (single-shot data, one spoke per TR); returns frames."""
    if np.bincount(raw.repetition).max() != 1:
        raise ValueError("the BART export handles single-shot data (one spoke per TR) only")
    order = np.argsort(raw.repetition)
    frames = raw.protocol.n_repetitions // spokes_per_frame
    used = order[: frames * spokes_per_frame]
    fixed = raw.protocol.receiver_phase == "fixed"  # blochmap phantoms write "rf", like BART
    demodulated = raw.kspace[used] * (((-1.0) ** raw.repetition[used]) if fixed else 1.0)[..., None, None]
    n_coils, n_samples = raw.kspace.shape[1:]
    # (frame, spoke, coil, sample) → (1, sample, spoke, coil, 1, frame)
    kspace = demodulated.reshape(frames, spokes_per_frame, n_coils, n_samples)
    kspace = np.transpose(kspace, (3, 1, 2, 0))[None, :, :, :, None, :]
    trajectory = raw.trajectory[used].reshape(frames, spokes_per_frame, n_samples, 2)
    bart_trajectory = np.zeros((3, n_samples, spokes_per_frame, 1, 1, frames), np.complex64)
    bart_trajectory[:2, :, :, 0, 0, :] = np.transpose(trajectory, (3, 2, 1, 0))
    write_cfl(folder / "ksp", kspace.astype(np.complex64))
    write_cfl(folder / "traj", bart_trajectory)
    write_cfl(folder / "TI", np.arange(frames, dtype=np.complex64).reshape(1, 1, 1, 1, 1, -1))
    return frames


def bart_command(raw, spokes_per_frame: int, steps: int, alpha_min: float) -> list:
    """The moba command line (files ksp, traj, TI in the working folder → reco, sens)."""
    size = ":".join(str(n) for n in (*raw.image_shape[::-1], 1))
    return ["bart", "moba", "--bloch", "--sim", "STM", "--img_dims", size,
            "--seq", f"{bart_sequence(raw.protocol)},av-spokes={spokes_per_frame}",
            *BART_OPTIONS, f"-i{steps}", f"-j{alpha_min:g}", "-d4",
            "-t", "traj", "ksp", "TI", "reco", "sens"]


def timed_lines(command, folder: Path, timeout: float):
    """Run ``command``; returns (exit status or None on timeout, [(seconds, output line)],
    wall seconds).

    BART prints its ``-d`` progress on stdout; stdout and stderr go to a pseudo-terminal so
    that its C library flushes every line and each line's arrival time is when it was printed.
    """
    env = dict(os.environ, OMP_NUM_THREADS=THREADS)
    controller, terminal = pty.openpty()
    start = time.perf_counter()
    process = subprocess.Popen(command, cwd=folder, env=env, stdin=subprocess.DEVNULL,
                               stdout=terminal, stderr=terminal)
    os.close(terminal)
    lines = []

    def read():
        pending = b""
        while True:
            try:
                chunk = os.read(controller, 4096)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            pending += chunk
            *complete, pending = pending.split(b"\n")
            now = time.perf_counter() - start
            lines.extend((now, line.decode(errors="replace").rstrip("\r"))
                         for line in complete)
        if pending:
            lines.append((time.perf_counter() - start, pending.decode(errors="replace")))
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        status = process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        status = None
    seconds = time.perf_counter() - start
    reader.join(timeout=5.0)
    os.close(controller)
    return status, lines, seconds


STEP_LINE = re.compile(r"Step:\s*(\d+),\s*Res:\s*([-+0-9.eE]+|nan|inf)")
FORWARD_TIME = re.compile(r"^Time = ([0-9.]+) s")


def bart_steps(lines) -> list:
    """Per Gauss–Newton step: wall seconds, Bloch forward seconds, residual, from -d4 lines.

    A step begins at its forward simulation ('Started Forward Calculation') and ends with its
    'FISTA iterations' line; BART prints 'Time = … s' after every forward simulation.
    """
    steps, current, begin = [], None, None
    for seconds, text in lines:
        if "Started Forward Calculation" in text and current is None:
            current = {"bloch_ode": 0.0, "residual": float("nan")}
            begin = seconds if begin is None else begin
        elif (match := FORWARD_TIME.match(text)) and current is not None:
            current["bloch_ode"] += float(match.group(1))
        elif (match := STEP_LINE.search(text)) and current is not None:
            current["residual"] = float(match.group(2))
        elif "FISTA iterations" in text and current is not None:
            current["seconds"] = seconds - begin
            current["inner"] = int(re.sub(r"\D", "", text) or 0)
            steps.append(current)
            current, begin = None, seconds
    return steps


def run_bart(raw, spokes_per_frame: int, steps: int, alpha_min: float, timeout: float,
             keep: Path | None) -> Run | str:
    """BART's reconstruction of the same data, or the reason it gave nothing usable."""
    if shutil.which("bart") is None:
        return "not installed"
    with tempfile.TemporaryDirectory(prefix="bench-bart-") as temporary:
        folder = keep or Path(temporary)
        folder.mkdir(parents=True, exist_ok=True)
        export_bart(raw, spokes_per_frame, folder)
        command = bart_command(raw, spokes_per_frame, steps, alpha_min)
        status, lines, seconds = timed_lines(command, folder, timeout)
        (folder / "moba.log").write_text("\n".join(f"{t:9.3f} {text}" for t, text in lines))
        if status is None:
            return f"timed out after {timeout:g} s ({len(bart_steps(lines))} steps done)"
        if status != 0:
            last = next((text for _, text in reversed(lines) if text.strip()), "no output")
            return f"exit status {status}: {last}"
        maps = bart_maps(read_cfl(folder / "reco"), raw.image_shape)
    run = Run(seconds, bart_steps(lines), maps,
              f"{steps} Gauss-Newton steps\n  command: {' '.join(command)}")
    residuals = [step["residual"] for step in run.steps]
    if not run.steps or not np.all(np.isfinite(residuals)) or residuals[-1] > residuals[0]:
        return f"diverged (residuals {', '.join(f'{r:.4g}' for r in residuals)})"
    return run


def bart_maps(reco: np.ndarray, image_shape) -> dict:
    """T1, T2 [s] map[iy, ix] from moba's (2Nx, 2Ny, …, R1/M0/R2/B1) output."""
    ny, nx = image_shape
    maps = reco.reshape(reco.shape[0], reco.shape[1], -1)
    x0, y0 = (maps.shape[0] - nx) // 2, (maps.shape[1] - ny) // 2
    central = np.transpose(maps[x0:x0 + nx, y0:y0 + ny], (1, 0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"T1": 1.0 / central[..., 0].real, "T2": 1.0 / central[..., 2].real}


# -- report ------------------------------------------------------------------------------------
def tube_errors(maps: dict, truth: dict) -> dict:
    """Per tube: median |estimate/true − 1| of T1 and T2 over interior pixels."""
    label, interior = truth["label"], truth["interior"]
    errors = {}
    for tube in range(1, int(label.max()) + 1):
        pixels = (label == tube) & (interior > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            errors[tube] = tuple(
                float(np.median(np.abs(maps[name][pixels] / truth[name][pixels] - 1)))
                for name in ("T1", "T2"))
    return errors


def print_steps(name: str, run: Run, split: tuple) -> None:
    print(f"\n{name}: {run.note}")
    header = "  step   wall [s]" + "".join(f"{label:>13}" for _, label in split)
    print(header + "      rest   inner   residual")
    for k, step in enumerate(run.steps):
        parts = [step.get(key, 0.0) for key, _ in split]
        rest = step["seconds"] - sum(parts)
        print(f"  {k + 1:4d} {step['seconds']:9.2f}" + "".join(f"{p:13.2f}" for p in parts)
              + f"{rest:10.2f} {step.get('inner', 0):7d} {step['residual']:10.4g}")
    total = sum(step["seconds"] for step in run.steps)
    parts = [sum(step.get(key, 0.0) for step in run.steps) for key, _ in split]
    rest = total - sum(parts)
    print(f"   sum {total:9.2f}" + "".join(f"{p:13.2f}" for p in parts) + f"{rest:10.2f}")
    print("  share     100%" + "".join(f"{100 * p / total:12.0f}%" for p in parts)
          + f"{100 * rest / total:9.0f}%")
    print(f"  wall time {run.seconds:.2f} s (setup/export and output outside the steps: "
          f"{run.seconds - total:.2f} s)")


def print_accuracy(truth: dict, runs: dict) -> dict:
    errors = {name: tube_errors(run.maps, truth) for name, run in runs.items()}
    names = list(runs)
    print("\nper-tube median relative error on interior pixels [%]")
    print("  tube  true T1  true T2" + "".join(f"  {name:>9} T1 {name:>9} T2" for name in names))
    label = truth["label"]
    for tube in sorted(errors[names[0]]):
        pixels = label == tube
        line = (f"  {tube:4d} {np.median(truth['T1'][pixels]):6.3f} s "
                f"{np.median(truth['T2'][pixels]):6.3f} s")
        for name in names:
            t1, t2 = errors[name][tube]
            line += f"  {100 * t1:12.1f} {100 * t2:12.1f}"
        print(line)
    for statistic, reduce in (("worst", max), ("mean", lambda v: sum(v) / len(v))):
        line = f"  {statistic:>22}"
        for name in names:
            values = list(errors[name].values())
            line += "".join(f"  {100 * reduce([v[i] for v in values]):12.1f}" for i in (0, 1))
        print(line)
    return errors


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bart-steps", type=int, default=BART_STEPS,
                        help=f"moba Gauss-Newton steps -i (default {BART_STEPS})")
    parser.add_argument("--bart-alpha-min", type=float, default=BART_ALPHA_MIN,
                        help=f"moba minimum regularization -j (default {BART_ALPHA_MIN:g})")
    parser.add_argument("--bart-timeout", type=float, default=600.0,
                        help="seconds before moba is stopped (default 600)")
    parser.add_argument("--no-bart", action="store_true", help="only blochmap")
    parser.add_argument("--keep", type=Path, help="keep BART's files and log in this folder")
    parser.add_argument("--seed", type=int, default=0, help="phantom noise seed")
    args = parser.parse_args()

    spec = PhantomSpec(image_size=IMAGE_SIZE, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=REPETITIONS))
    raw, truth = make_phantom(spec, np.random.default_rng(args.seed))
    config = ReconConfig()
    print(f"{IMAGE_SIZE}×{IMAGE_SIZE} tube phantom, {raw.n_coils} coils, single-shot radial "
          f"IR-bSSFP, {REPETITIONS} TRs, {config.spokes_per_frame} spokes per frame; "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    print(f"threads: blochmap {THREADS} (OMP/OPENBLAS/MKL_NUM_THREADS, finufft, scipy.fft "
          f"workers=1), bart OMP_NUM_THREADS={THREADS}")

    ours = run_blochmap(raw)
    print_steps("blochmap", ours, (("bloch_ode", "Bloch/ODE"), ("fourier", "NUFFT/FFT"),
                                   ("bloch_products", "J/Jᴴ Bloch")))
    runs = {"blochmap": ours}
    bart = "skipped (--no-bart)" if args.no_bart else run_bart(
        raw, config.spokes_per_frame, args.bart_steps, args.bart_alpha_min, args.bart_timeout,
        args.keep)
    if isinstance(bart, str):
        print(f"\nbart moba: {bart}")
    else:
        print_steps("bart moba --bloch", bart, (("bloch_ode", "Bloch fwd"),))
        runs["bart"] = bart
        print_ratios(ours, bart)
    errors = print_accuracy(truth, runs)
    if "bart" in errors:
        print_verdict(errors)


def print_ratios(ours: Run, bart: Run) -> None:
    ours_step = ours.seconds / len(ours.steps)
    bart_step = bart.seconds / max(len(bart.steps), 1)
    print(f"\nwall time: bart {bart.seconds:.2f} s / blochmap {ours.seconds:.2f} s = "
          f"{bart.seconds / ours.seconds:.2f}× (goal ≥ 2×); per Gauss-Newton step "
          f"{bart_step:.2f} s / {ours_step:.2f} s = {bart_step / ours_step:.2f}×")
    ode_ours = sum(step["bloch_ode"] for step in ours.steps)
    ode_bart = sum(step["bloch_ode"] for step in bart.steps)
    print(f"Bloch simulation in the steps: bart {ode_bart:.2f} s / blochmap {ode_ours:.2f} s = "
          f"{ode_bart / ode_ours:.2f}×; everything else: bart {bart.seconds - ode_bart:.2f} s "
          f"/ blochmap {ours.seconds - ode_ours:.2f} s = "
          f"{(bart.seconds - ode_bart) / (ours.seconds - ode_ours):.2f}×")


def print_verdict(errors: dict) -> None:
    verdict = []
    for i, name in enumerate(("T1", "T2")):
        for statistic, reduce in (("worst", max), ("mean", np.mean)):
            mine = reduce([v[i] for v in errors["blochmap"].values()])
            theirs = reduce([v[i] for v in errors["bart"].values()])
            relation = "≤" if mine <= theirs else ">"
            verdict.append(f"{name} {statistic} {100 * mine:.1f}% {relation} {100 * theirs:.1f}%")
    print("blochmap vs bart (equal or better = ≤): " + ", ".join(verdict))

if __name__ == "__main__":
    main()
