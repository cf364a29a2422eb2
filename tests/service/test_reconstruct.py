"""End-to-end reconstructions against known maps, on data made another way than the model:
analytic k-space of discs with analytic Fourier-series coils (service/phantom.py) and the shared
dataset (exact matrix-exponential signals, written with the official ismrmrd package)."""
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.config import ReconConfig
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.reconstruct import reconstruct

SHARED = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                             Path(__file__).resolve().parents[3] / "shared" / "data"))
EXAMPLE = SHARED / "tubes24-singleshot.ismrmrd.h5"
TRUTH = SHARED / "tubes24-singleshot.truth.h5"


def tube_errors(maps, truth_t1, truth_t2, label, interior):
    """Per-tube median relative errors of T1 and T2 on interior pixels."""
    errors = []
    for tube in range(1, int(label.max()) + 1):
        inside = (label == tube) & (interior > 0)
        errors.append((np.median(maps["T1"][inside]) / truth_t1[inside][0] - 1,
                       np.median(maps["T2"][inside]) / truth_t2[inside][0] - 1))
    return np.array(errors)


def m0_errors(maps, truth):
    """Per tube on interior pixels: the median and the scatter (std) of |M0| against the truth's
    coil-combined |M0|·rss(coils), both relative, after one global scale (M0 is in data units)."""
    rss = np.sqrt((np.abs(truth["coils"]) ** 2).sum(0))
    inside = truth["interior"] > 0
    ratio = np.abs(maps["M0"])[inside] / (np.abs(truth["M0"]) * rss)[inside]
    ratio, tubes = ratio / np.median(ratio), truth["label"][inside]
    return np.array([(np.median(ratio[tubes == tube]) - 1, np.std(ratio[tubes == tube]))
                     for tube in range(1, int(truth["label"].max()) + 1)])


def quiet(message):
    """Discard progress messages."""


@pytest.mark.slow
@pytest.mark.parametrize("trajectory, repetitions, t1_limit, t2_limit", [
    # issue #5: ≤ 5 % / 10 %; measured 0.4 % / 1.2 %, asserted tighter to catch regressions
    ("radial-single-shot", 600, 0.02, 0.04),
    # issue #5: all 32 aligned spokes per TR: ≤ 2 % / 4 %; measured 0.2 % / 0.7 %
    ("radial-multi-inversion", 300, 0.02, 0.04),
])
def test_phantom_meets_the_target(trajectory, repetitions, t1_limit, t2_limit):
    """32×32, 4 coils, 1 % noise, defaults only (single shot: tiny golden angle, 20 spokes per
    frame; multi-inversion: 32 aligned spokes in every TR): per-tube median errors."""
    spec = PhantomSpec(image_size=32, trajectory=trajectory,
                       sequence=SequenceSpec(repetitions=repetitions))
    raw, truth = make_phantom(spec, np.random.default_rng(0))
    result = reconstruct(raw, ReconConfig(), log=quiet)
    errors = tube_errors(result.maps, truth["T1"], truth["T2"], truth["label"],
                         truth["interior"])
    assert np.abs(errors[:, 0]).max() <= t1_limit, errors
    assert np.abs(errors[:, 1]).max() <= t2_limit, errors
    assert result.reports[-1].residual < 0.2 * result.reports[0].residual
    # |M0|: measured worst tube 2.5 / 3.3 % off, pixels scattered by 4.1 / 4.3 % (Gibbs ringing
    # of the discs: the data end at the sampled disc); 8.1 / 7.2 % and 14 / 15 % before M0's
    # frequencies beyond that disc were removed from the written map
    m0 = m0_errors(result.maps, truth)
    assert np.abs(m0[:, 0]).max() <= 0.05 and m0[:, 1].max() <= 0.06, m0


@pytest.mark.slow
def test_tissue_that_relaxes_within_the_frames_is_reconstructed_again_in_shorter_ones():
    """Tubes of T1 0.12–1.8 s / T2 0.032–0.6 s (a NIST-like spread; T1* down to 86 ms, 1.0
    frame of 20 TRs), signals by exact matrix exponentials: frames of 20 TRs gave the shortest
    tube T1 −8.3 %, T2 +10.7 % (measured); ``frame_refinement = "auto"`` (the default) sees it
    in the maps and reconstructs again in frames of 4 TRs, the maps of a run in frames of 4
    TRs (worst tube measured 2.6 % / 3.4 %), with a log line instead of the warning."""
    from blochmap.service.phantom import exact_signals

    sequence = SequenceSpec(repetitions=600)
    spec = PhantomSpec(image_size=32, trajectory="radial-single-shot", sequence=sequence,
                       t1=(1.8, 1.3, 0.95, 0.68, 0.48, 0.34, 0.24, 0.18, 0.12),
                       t2=(0.6, 0.42, 0.28, 0.19, 0.13, 0.09, 0.064, 0.046, 0.032))
    raw, truth = make_phantom(spec, np.random.default_rng(0), signal_fn=exact_signals(sequence))
    lines = []
    auto = reconstruct(raw, ReconConfig(), log=lines.append)
    again = [line for line in lines if "reconstructing again" in line]
    assert len(again) == 1, lines
    assert "voxels relax with T1* down to about" in again[0]
    assert ", within 1.5 frames of 20 TRs (90 ms): reconstructing again in frames of 4 TRs" \
        in again[0]
    # the first run ends once two steps' maps show it (measured: steps 9 and 10 of 14)
    assert "(frame_refinement auto, seen after Gauss-Newton steps" in again[0], again
    first = lines[:lines.index(again[0])]
    assert not any("Gauss-Newton step 14/14" in line for line in first), first
    assert not any("warning" in line and "T1*" in line for line in lines), lines
    assert any("150 frames × 4 spokes" in line for line in lines)
    four = reconstruct(raw, ReconConfig(spokes_per_frame=4), log=quiet)
    for name in ("T1", "T2"):
        np.testing.assert_allclose(auto.maps[name], four.maps[name], rtol=1e-6, atol=0)
    errors = np.abs(tube_errors(auto.maps, truth["T1"], truth["T2"], truth["label"],
                                truth["interior"])).max(axis=0)
    assert errors[0] <= 0.04 and errors[1] <= 0.05, errors
    assert auto.seconds > four.seconds  # both runs counted


def test_a_second_run_is_the_run_in_shorter_frames_and_off_keeps_the_frames(monkeypatch):
    """With the second run forced (every map judged as needing frames of 4 TRs): the result
    is that of a run in frames of 4 TRs, bit for bit, its log says why and does not repeat the
    first run's notes; with ``frame_refinement = "off"`` there is none, nor when the second
    run's stack of coil images would exceed FRAME_STACK_BYTES (a note instead)."""
    import blochmap.service.reconstruct as module

    spec = PhantomSpec(image_size=16, n_coils=2, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=80))
    raw, _ = make_phantom(spec, np.random.default_rng(0))
    four = reconstruct(raw, ReconConfig(steps=3, spokes_per_frame=4), log=quiet)
    demand = module.frame_demand
    monkeypatch.setattr(module, "frame_demand", lambda *a, **k: dataclasses.replace(
        demand(*a, **k), fast=np.ones((16, 16), bool), shortest=0.05))
    lines = []
    auto = reconstruct(raw, ReconConfig(steps=3), log=lines.append)
    assert sum("reconstructing again in frames of 4 TRs" in line for line in lines) == 1, lines
    assert any("256 voxels relax with T1* down to about 50 ms, within 1.5 frames of 20 TRs (90 ms)"
               in line for line in lines), lines
    for name in ("T1", "T2", "M0", "coils"):
        np.testing.assert_array_equal(auto.maps[name], four.maps[name])
    assert sum("receiver phase" in line for line in lines) == 1  # not said again
    assert any("20 frames × 4 spokes" in line for line in lines)  # what differs is said
    # α ≤ FRAME_CHECK_ALPHA from the first step on: the watch ends the first run after two
    # steps whose maps show it, and the second run is still the run in frames of 4 TRs
    early = dict(steps=5, alpha0=1e-4)
    four = reconstruct(raw, ReconConfig(**early, spokes_per_frame=4, frame_refinement="off"),
                       log=quiet)
    lines = []
    auto = reconstruct(raw, ReconConfig(**early), log=lines.append)
    again = [line for line in lines if "reconstructing again" in line]
    assert len(again) == 1 and "seen after Gauss-Newton steps 1 and 2 of 5" in again[0], lines
    first = lines[:lines.index(again[0])]
    assert [line.split(":")[0] for line in first if line.startswith("Gauss-Newton")] == [
        "Gauss-Newton step 1/5", "Gauss-Newton step 2/5"], first
    assert "ETA" not in first[-1]  # the stopped run's last step has no time left of its own
    assert "may be low: these maps show tissue whose T1* lies within the frames" in first[-2]
    for name in ("T1", "T2", "M0", "coils"):
        np.testing.assert_array_equal(auto.maps[name], four.maps[name])
    lines.clear()
    reconstruct(raw, ReconConfig(steps=3, frame_refinement="off"), log=lines.append)
    assert not any("again" in line for line in lines)
    # 20 frames × 2 coils × 16² complex128 = 160 KiB per stack: above this bound, a note
    monkeypatch.setattr(module, "FRAME_STACK_BYTES", 160 * 1024 - 1)
    lines.clear()
    reconstruct(raw, ReconConfig(steps=3), log=lines.append)
    assert not any("again" in line for line in lines)
    assert any("note: no second run in frames of 4 TRs" in line and "its 20 frames would hold"
               in line and "--spokes-per-frame 4 runs them" in line for line in lines), lines
    lines.clear()  # nor does the watch stop the run: it runs whole, with the note once
    reconstruct(raw, ReconConfig(**early), log=lines.append)
    assert any("Gauss-Newton step 5/5" in line for line in lines), lines
    assert sum("note: no second run" in line for line in lines) == 1, lines


@pytest.mark.skipif(not EXAMPLE.exists(), reason=f"shared example data not found in {SHARED}")
def test_shared_single_shot_data_with_defaults():
    """The shared tubes24 data (signals from exact matrix exponentials, written by the official
    ismrmrd package), defaults only: per-tube median errors ≤ 2.5 % (T1) and ≤ 5 % (T2);
    measured 0.6 % / 2.5 % (1.5 % / 3.4 % with the quadratic penalty, edge_threshold = 0)."""
    truth = io.read_truth(SHARED / "tubes24-singleshot.truth.h5")
    lines = []
    result = reconstruct(io.read_raw(EXAMPLE), ReconConfig(), log=lines.append)
    errors = tube_errors(result.maps, truth.t1, truth.t2, truth.label, truth.interior)
    assert np.abs(errors[:, 0]).max() <= 0.025, errors
    assert np.abs(errors[:, 1]).max() <= 0.05, errors
    assert not [line for line in lines if "warning:" in line]  # nothing to warn about here


@pytest.mark.skipif(not EXAMPLE.exists(), reason=f"shared example data not found in {SHARED}")
def test_the_m0_checkerboard_warning_is_logged_with_the_input(monkeypatch):
    import blochmap.service.reconstruct as module

    seen = []

    def warn(m0, frames, config, refined_out):
        seen.append((m0.shape, frames.trajectory is not None, config.refine_threshold,
                     refined_out))
        return "warning: checkerboard"

    monkeypatch.setattr(module, "m0_checkerboard_warning", warn)
    lines = []
    reconstruct(io.read_raw(EXAMPLE), ReconConfig(steps=1), log=lines.append)
    assert seen == [((24, 24), True, ReconConfig().refine_threshold, 0)]  # none ran
    assert f"{EXAMPLE}: warning: checkerboard" in lines


@pytest.mark.skipif(not EXAMPLE.exists(), reason=f"shared example data not found in {SHARED}")
def test_cli_writes_the_maps_contract(tmp_path):
    """blochmap reconstruct on the shared (independently made) data: file contract, attributes,
    progress, and T1 in the right range after a few steps."""
    output = tmp_path / "maps.h5"
    done = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "reconstruct", str(EXAMPLE),
                           "-o", str(output), "--steps", "6"], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    assert "Gauss-Newton step 6/6" in done.stderr and "ETA" in done.stderr
    maps = io.read_maps(output)
    assert maps["T1"].shape == (24, 24) and maps["T1"].dtype == np.float32
    assert np.iscomplexobj(maps["M0"]) and maps["coils"].shape == (3, 24, 24)
    attrs = maps["attrs"]
    assert len(attrs["residual"]) == 6 and len(attrs["time_per_step"]) == 6
    assert attrs["config"]["steps"] == 6
    truth = io.read_truth(SHARED / "tubes24-singleshot.truth.h5")
    errors = tube_errors(maps, truth.t1, truth.t2, truth.label, truth.interior)
    assert np.abs(errors[:, 0]).max() < 0.25
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("arguments, message", [
    (["/nonexistent/raw.h5"], "no such file"),
    (["{garbage}"], "neither HDF5"),
    (["{example}", "--steps", "0"], "steps"),
    (["{example}", "--t1-init", "-1"], "--t1-init must be"),
    (["{example}", "--smoothing", "-0.1"], "smoothing"),
    (["{example}", "--inner-solver", "cg", "--regularization", "wavelet"], "needs regularization"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, arguments, message):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not hdf5 at all")
    arguments = [a.format(garbage=garbage, example=EXAMPLE) for a in arguments]
    if not EXAMPLE.exists() and any(str(EXAMPLE) in a for a in arguments):
        pytest.skip("shared example data not found")
    output = tmp_path / "maps.h5"
    done = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "reconstruct", *arguments,
                           "-o", str(output)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error:") and message in lines[0]
    assert "Traceback" not in done.stderr and not output.exists()


def surface_coils(n: int, count: int, reach_px: float) -> np.ndarray:
    """``count`` coils on a circle 14 px from the image centre, |c| = exp(−d/reach) (d the
    distance in pixels), each with its own phase: the coil-combined signal falls from the
    object's edge to its centre like a head array's."""
    centres = np.arange(n) - n / 2 + 0.5
    x, y = np.meshgrid(centres, centres)
    angles = 2 * np.pi * np.arange(count) / count
    distance = np.hypot(x - 14 * np.cos(angles)[:, None, None], y - 14 * np.sin(angles)[:, None, None])
    return np.exp(-distance / reach_px + 1j * (angles[:, None, None] + 0.05 * x))


@pytest.mark.slow
@pytest.mark.skipif(not TRUTH.exists(), reason=f"shared example data not found in {SHARED}")
@pytest.mark.parametrize("m0, reach_px", [
    ((1, 0.5, 1, 0.4, 0.2, 1, 1, 0.6, 0.25), 100.0),  # weak tubes, flat coils
    ((1,) * 9, 3.0),  # equal tubes, coil-combined signal 8× lower at the centre than the edge
])
def test_weak_tissue_and_deep_coil_shadow_keep_their_maps(m0, reach_px):
    """Tubes of M0 0.2–0.6 beside M0 1, or deep in surface coils' falloff, stay in the support
    through its refinement (docs/reconstruction.md): the shared truth's signals (exact matrix
    exponentials) times M0 and the coils, k-space by the direct sum over pixel centres on the
    shared file's trajectory, 0.5 % noise; defaults only."""
    truth = io.read_truth(TRUTH)
    raw = io.read_raw(EXAMPLE)
    signals = truth.signals  # (tubes, TRs), in the shared file's receiver convention
    n = truth.label.shape[0]
    density = np.zeros((signals.shape[1], n * n), complex)
    for tube, weight in enumerate(m0, start=1):
        inside = (truth.label == tube).ravel()
        density[:, inside] = weight * signals[tube - 1][:, None]
    coils = surface_coils(n, 8, reach_px).reshape(8, -1)
    centres = np.arange(n) - n / 2
    x, y = (grid.ravel() for grid in np.meshgrid(centres, centres))
    kspace = np.empty((raw.kspace.shape[0], 8, raw.kspace.shape[2]), complex)
    for tr, k in enumerate(raw.trajectory):
        encoding = np.exp(-2j * np.pi * (np.outer(k[:, 0], x) + np.outer(k[:, 1], y)) / n)
        kspace[tr] = (encoding @ (density[tr] * coils).T).T
    rng = np.random.default_rng(3)
    rms = np.sqrt(np.mean(np.abs(kspace) ** 2))
    kspace += 0.005 * rms / np.sqrt(2) * (rng.standard_normal(kspace.shape)
                                         + 1j * rng.standard_normal(kspace.shape))
    raw = dataclasses.replace(raw, kspace=kspace)
    result = reconstruct(raw, ReconConfig(), log=quiet)
    for tube in range(1, 10):
        assert np.all(result.maps["T1"][truth.label == tube] > 0), f"tube {tube} left out"
    errors = tube_errors(result.maps, truth.t1, truth.t2, truth.label, truth.interior)
    assert np.abs(errors[:, 0]).max() <= 0.03, errors  # measured 2.1 / 1.3 %
    assert np.abs(errors[:, 1]).max() <= 0.04, errors  # measured 2.0 / 2.9 %


def test_a_message_about_two_settings_names_where_each_came_from(tmp_path):
    """One setting in the config file, the other typed: the message names both sources."""
    from blochmap.service.config import load_config
    from blochmap.service.errors import InputError

    path = tmp_path / "c.toml"
    path.write_text('[reconstruct]\ninner_solver = "cg"\n')
    with pytest.raises(InputError) as excinfo:
        load_config(str(path), {"regularization": "wavelet"}, command_line=True)
    assert str(excinfo.value) == (f"{path}: inner_solver 'cg' needs regularization 'l2' "
                                  f"(inner_solver in {path}, regularization from --regularization)")
    path.write_text('inner_solver = "cg"\nregularization = "wavelet"\n')
    with pytest.raises(InputError, match=f"^{path}: inner_solver 'cg' needs regularization 'l2'$"):
        load_config(str(path), {}, command_line=True)
    with pytest.raises(InputError, match=r"--steps must be a whole number"):
        load_config(str(path), {"steps": 0}, command_line=True)


def test_inner_solver_auto_picks_cg_for_l2_and_fista_for_wavelets():
    assert ReconConfig().solver == "cg"
    assert ReconConfig(regularization="wavelet").solver == "fista"
    assert ReconConfig(inner_solver="fista").solver == "fista"


@pytest.mark.parametrize("values, message", [
    ({"init": "guess"}, "init must be one of"),
    ({"estimate_b1": True, "b1_file": "b1.h5"}, "exclude each other"),
    ({"scales": {"T1": 1.0}}, "scales.T1"),
    ({"smoothing": -1.0}, "smoothing must be >= 0"),
    ({"inner_solver": "newton"}, "inner_solver must be one of"),
    ({"frame_refinement": "yes"}, "frame_refinement must be one of"),
])
def test_config_rejects_bad_values(values, message):
    from blochmap.service.errors import InputError

    with pytest.raises(InputError, match=message):
        ReconConfig(**values)



@pytest.mark.slow
def test_b1_map_is_estimated_from_a_variable_flip_angle_train():
    """Issue #6: B1 as a smooth map inside the reconstruction.  With a constant flip angle
    IR-bSSFP cannot tell B1 from T2 (docs/reconstruction.md); a train of 50-TR plateaus
    45° + 25°·sin(2π n/300) encodes it.  Phantom with B1 = 1 + 2/m·x (0.91 … 1.09 over the
    tubes, varying within each tube), single shot, 600 TRs: the estimated B1 within 2 % of the
    truth at every interior pixel's median ratio, T1/T2 within 2 %/3 % (measured 0.5 %, 0.5 %,
    0.9 %).  The plateaus make bSSFP alternate from TR to TR, so the frames are split into even
    and odd TRs of 5 spokes each (service/frames.py); the mean of 20 TRs per frame
    (frame_binning "mean") gave 3.5 %, 3.7 %, 6.3 %."""
    from blochmap.service.flip_angles import sine_flip_angles
    from blochmap.service.phantom import LinearB1

    angles = sine_flip_angles(np.radians(45), np.radians(25), 300, 600, hold=50)
    spec = PhantomSpec(image_size=32, trajectory="radial-single-shot", b1=LinearB1(2.0),
                       sequence=SequenceSpec(repetitions=600, flip_angles=angles))
    raw, truth = make_phantom(spec, np.random.default_rng(0))
    messages = []
    result = reconstruct(raw, ReconConfig(estimate_b1=True), log=messages.append)
    assert any("frames split into even and odd TRs" in message for message in messages)
    errors = tube_errors(result.maps, truth["T1"], truth["T2"], truth["label"],
                         truth["interior"])
    b1 = []
    for k in range(1, 10):
        inside = (truth["label"] == k) & (truth["interior"] > 0)
        b1.append(np.median(result.maps["B1"][inside] / truth["B1"][inside]) - 1)
    assert np.abs(b1).max() <= 0.02, b1
    assert np.abs(errors[:, 0]).max() <= 0.02, errors
    assert np.abs(errors[:, 1]).max() <= 0.03, errors


def test_the_eta_follows_the_inner_iterations_and_a_fixed_cost_per_step():
    """remaining_seconds: with steps costing 0.2 s of linearization + a set-up that jitters
    by ±0.04 s + 0.01 s per timed inner iteration, finished steps (one stopped early, as CG
    may) predict the rest exactly: the planned iterations of every step to come at the pooled
    cost per iteration plus the mean set-up, the first step's linearization and set-up (its
    one-off costs) left out once a second step is done.  (A fit of c + b·n to the steps'
    totals would halve b here.)  ``factors`` cost a step to come on another support."""
    from blochmap.service.reconstruct import remaining_seconds
    from blochmap.solver.optimize import IrgnmSettings, StepReport

    settings = IrgnmSettings(steps=8, first_inner=10, max_inner=100)

    def finished(step, done, setup=0.25, linearize=0.2):
        looping = 0.01 * done
        return StepReport(step, 1.0, 1.0, done, linearize + setup + looping,
                          {"linearize": linearize, "inner": setup + looping,
                           "iterations": looping})
    first = finished(0, 10, 0.5, linearize=0.3)
    assert remaining_seconds([first], settings) == pytest.approx(
        sum(0.3 + 0.5 + 0.01 * settings.inner(k) for k in range(1, 8)), rel=1e-9)
    reports = [first, finished(1, 15, 0.29), finished(2, 40, 0.21)]
    expected = sum(0.2 + 0.25 + 0.01 * settings.inner(k) for k in range(3, 8))
    assert remaining_seconds(reports, settings) == pytest.approx(expected, rel=1e-9)
    halved = remaining_seconds(reports, settings, factors={k: (0.5, 0.25) for k in (6, 7)})
    assert halved == pytest.approx(expected - sum(0.1 + 0.75 * (0.25 + 0.01 * settings.inner(k))
                                                  for k in (6, 7)), rel=1e-9)
    assert remaining_seconds(reports + [finished(k, settings.inner(k)) for k in range(3, 8)],
                             settings) == 0.0


def test_the_eta_costs_the_steps_after_the_support_refinement_on_its_support():
    """Progress: before the refinement the steps from its step on are costed on the support
    it would keep at the latest x (the problem's support_forecast), and the line says the ETA
    may be high (that support shrinks further over the steps before it); the step's line
    written right after the refinement costs the steps to come on the refined support, and
    later lines pool only the steps on it; without a temporal subspace only the linearization
    scales.
    SupportSize: a step's linearization and iterations scale with voxels and convolution-grid
    points above their fixed shares."""
    from types import SimpleNamespace

    from blochmap.service.reconstruct import (ITERATION_FIXED, LINEARIZE_FIXED, Progress,
                                              SupportSize)
    from blochmap.solver.fourier import convolution_grid
    from blochmap.solver.optimize import IrgnmSettings, StepReport

    whole = np.ones((32, 32), bool)
    part = np.zeros((32, 32), bool)
    part[4:20, 6:30] = True
    big, small = SupportSize.of(whole), SupportSize.of(part)
    grid = convolution_grid((16, 24))
    assert small == SupportSize(16 * 24, grid[0] * grid[1])
    lin, it = small.scales(big)
    assert (lin, it) == pytest.approx(
        (LINEARIZE_FIXED + (1 - LINEARIZE_FIXED) * 16 * 24 / 1024,
         ITERATION_FIXED + (1 - ITERATION_FIXED) * grid[0] * grid[1] / 63 ** 2))
    assert big.scales(big) == (1.0, 1.0)

    def eta(line):
        return float(line.rsplit("ETA ", 1)[1].split(" s")[0])

    def run(inner_solver, rank, refine_step=3):
        """Six steps, the support refined at step 3 (index), the steps on it costing half;
        a step: 10 s linearization, 2 s set-up, 0.1 s per inner iteration (ETAs of whole
        seconds in the lines)."""
        settings = IrgnmSettings(steps=6, first_inner=10, max_inner=40, inner_solver=inner_solver)
        problem = SimpleNamespace(
            support=whole, derivative=None,
            support_forecast=lambda x, step, voxels=None:
            (refine_step, part) if step < refine_step else None)
        lines = []
        progress = Progress(lines.append, settings, 0.0, problem)
        for k in range(6):
            if k == refine_step:
                problem.support = part
            cost = 0.5 if k >= 3 else 1.0
            n = settings.inner(k)
            problem.derivative = SimpleNamespace(subspace_rank=rank, normal=lambda: None)
            progress.linearized(k, problem.derivative, np.zeros(1))
            progress.finished(StepReport(k, 1.0, 1.0, n, cost * (10 + 2 + 0.1 * n),
                                         {"linearize": cost * 10, "iterations": cost * 0.1 * n}))
        return lines
    lines = run("cg", 6)
    # step 2's line (index 1): step 2 on the first support, steps 3-5 on the forecast
    assert eta(lines[1]) == pytest.approx(16 + 3 * (lin * 10 + it * 6), abs=0.5), lines[1]
    # step 3's line (index 2), written after the refinement: steps 3-5 on the refined support
    assert eta(lines[2]) == pytest.approx(3 * (lin * 10 + it * 6), abs=0.5), lines[2]
    # step 4's line: only step 3 (on the refined support) pooled, no scaling
    assert eta(lines[3]) == pytest.approx(2 * 0.5 * 16, abs=0.5), lines[3]
    # while the refinement is to come and would drop voxels, the lines say the ETA may be high
    caveat = "(may be high: the support refinement at step 4 would keep 384 of 1024 voxels now"
    assert [caveat in line for line in lines] == [True, True, False, False, False, False]
    # FISTA without a subspace: lines at once; only the linearization scales
    lines = run("fista", None)
    assert eta(lines[1]) == pytest.approx(16 + 3 * (lin * 10 + 6), abs=0.5), lines[1]
    # a refinement after the last step (refine_step ≥ steps) costs nothing to come: no caveat
    lines = run("cg", 6, refine_step=6)
    assert not any("may be high" in line for line in lines), lines


@pytest.mark.parametrize("inner_solver", ["cg", "fista"])
def test_the_eta_extrapolates_a_shrinking_support_forecast(inner_solver):
    """Progress: once the support the refinement would keep has shrunk between the forecasts
    after two finished steps, the steps from the refinement's step on are costed on the
    support that keeps the count extrapolated geometrically to that step (the problem's
    support_forecast with ``voxels``), never below SHRINK_FLOOR of the latest forecast, and
    the line says so; the forecast at the initial guess (step 0) is not extrapolated from.
    With CG in a temporal subspace a step's line comes after the next step's linearization
    (the forecast from that step's x), without one at once (the forecast a step older)."""
    from types import SimpleNamespace

    from blochmap.service.reconstruct import SHRINK_FLOOR, Progress, SupportSize
    from blochmap.solver.optimize import IrgnmSettings, StepReport

    def first(voxels):
        """The first ``voxels`` voxels of a 32 × 32 image in raster order."""
        support = np.zeros(32 * 32, bool)
        support[:voxels] = True
        return support.reshape(32, 32)

    whole = np.ones((32, 32), bool)
    forecasts = {0: 1024, 1: 900, 2: 784, 3: 400, 4: 400}  # kept at the x after each step

    def support_forecast(x, step, voxels=None):
        if step >= 5:
            return None
        return 5, first(forecasts[step] if voxels is None else voxels)

    settings = IrgnmSettings(steps=8, first_inner=10, max_inner=10, inner_solver=inner_solver)
    problem = SimpleNamespace(support=whole, derivative=None, support_forecast=support_forecast)
    lines = []
    progress = Progress(lines.append, settings, 0.0, problem)
    rank = 6 if inner_solver == "cg" else None
    for k in range(6):
        problem.derivative = SimpleNamespace(subspace_rank=rank, normal=lambda: None)
        progress.linearized(k, problem.derivative, np.zeros(1))
        progress.finished(StepReport(k, 1.0, 1.0, 10, 12.0, {"linearize": 10.0,
                                                             "iterations": 1.0}))
    progress.flush()
    # step 0's 1024 is the initial guess's: step 1 (900) is not extrapolated from it; step 2
    # shrank 900 → 784: 784 · (784/900)³ = 518 for the refinement after 5 steps; step 3
    # 784 → 400: 400 · (400/784)² = 104, below SHRINK_FLOOR × 400 = 200; step 4 kept 400
    assert SHRINK_FLOOR == 0.5
    cg = inner_solver == "cg"
    by_step = {1: lines[0 if cg else 1], 2: lines[1 if cg else 2], 3: lines[2 if cg else 3],
               4: lines[3 if cg else 4]}  # the line that carries the forecast after k steps
    assert "may be high: the support refinement at step 6 would keep 900 of 1024" in by_step[1]
    assert ("may be off: the support refinement at step 6 is costed on 518 of 1024 voxels, "
            "extrapolated from 900 and 784 after steps 1–2)") in by_step[2], by_step[2]
    assert ("is costed on 200 of 1024 voxels, extrapolated from 784 and 400 after steps "
            "2–3)") in by_step[3], by_step[3]
    assert "may be high: the support refinement at step 6 would keep 400 of 1024" in by_step[4]
    # the ETA of the line with step 2's forecast: the steps left before the refinement on the
    # whole support, those from it on the extrapolated one (FISTA: only the linearization)
    lin, it = SupportSize.of(first(518)).scales(SupportSize.of(whole))
    left = 8 - (2 if cg else 3)  # steps after the line's
    eta = float(by_step[2].rsplit("ETA ", 1)[1].split(" s")[0])
    on_whole = left - 3
    assert eta == pytest.approx(on_whole * 12 + 3 * (lin * 10 + (it if cg else 1.0) * 2),
                                abs=0.5), by_step[2]


def test_the_eta_is_a_lower_bound_while_the_subspace_grows():
    """With CG in a temporal subspace, a step's line waits for the next step's linearization
    (whose normal tells its subspace) and gives the ETA as a lower bound when this or the next
    step's subspace holds GROWING_RANK times the iteration-weighted mean rank of the finished
    steps (what the pooled cost per iteration reflects), or when the inner solver leaves the
    subspace for the exact normal; steps that keep or shrink it, and the last, print a plain
    ETA; elapsed is that of the step's end."""
    from types import SimpleNamespace

    from blochmap.service.reconstruct import Progress, eta_caveat
    from blochmap.solver.optimize import IrgnmSettings, StepReport

    settings = IrgnmSettings(steps=8, first_inner=10, max_inner=40, inner_solver="cg")
    class Derivative:
        def __init__(self, rank):
            self.subspace_rank = None
            self._rank = rank

        def normal(self):
            self.subspace_rank = self._rank

    problem = SimpleNamespace(derivative=None, support=np.ones((4, 4), bool),
                              support_forecast=lambda x, step, voxels=None: None)
    lines = []
    progress = Progress(lines.append, settings, 0.0, problem)
    # iterations 10, 20, 40, 40, 40, 40, 40: mean ranks 6, 6, 10, 11.1, 10.7, 10.6
    ranks = [6, 6, 13, 13, 10, 10, None, 30]
    for step, rank in enumerate(ranks):
        problem.derivative = Derivative(rank)
        progress.linearized(step, problem.derivative, np.zeros(1))
        problem.derivative.normal()  # the inner solve
        assert len(lines) == step  # the line of the step before, now that its next is known
        progress.finished(StepReport(step, 1.0, 1.0, settings.inner(step), 0.5,
                                     {"linearize": 0.1, "iterations": 0.3}))
    assert len(lines) == len(ranks)
    bounds = ["ETA > " in line for line in lines]
    low = ["may be low" in line for line in lines]
    # lower bounds: step 6 (next: the exact normal), step 7 (this step left the subspace);
    # may be low: step 2 (next: 13 against 6), step 3 (13 ≥ 1.2 × 10); not step 4 (13 < 1.2 × 11.1)
    assert bounds == [False, False, False, False, False, True, True, False], lines
    assert low == [False, True, True, False, False, False, False, False], lines
    assert "13 curves in the next step against 6 on average" in lines[1]
    assert "13 curves in this step against 10 on average" in lines[2]
    assert "leaves the temporal subspace" in lines[5] and "left the temporal" in lines[6]
    assert all("elapsed" in line for line in lines)
    # gradual growth, each step under 1.2 × the one before, is flagged once the mean lags
    assert eta_caveat([(6, 10), (7, 20), (8, 40), (9, 80), (10, 160)], 10) == ""
    assert "11 curves" in eta_caveat([(6, 100), (7, 20), (8, 40), (9, 80), (11, 160)], 11)
    assert "12 curves in the next" in eta_caveat([(6, 100), (7, 20)], 12)
    assert eta_caveat([(None, 10), (None, 20)], None) == ""  # never a subspace (Cartesian data)


def test_a_waiting_progress_line_is_written_when_the_run_stops():
    """A step's line that waits for the next step's subspace is written by flush (the
    reconstruction's finally) when no next step comes."""
    from types import SimpleNamespace

    from blochmap.service.reconstruct import Progress
    from blochmap.solver.optimize import IrgnmSettings, StepReport

    settings = IrgnmSettings(steps=5, first_inner=10, max_inner=40, inner_solver="cg")
    lines = []
    progress = Progress(lines.append, settings, 0.0,
                        SimpleNamespace(derivative=SimpleNamespace(subspace_rank=6),
                                        support=np.ones((4, 4), bool)))
    progress.finished(StepReport(0, 1.0, 1.0, 10, 0.5, {"linearize": 0.1, "iterations": 0.3}))
    assert lines == []
    progress.flush()
    progress.flush()
    assert len(lines) == 1 and "step 1/5" in lines[0] and "ETA " in lines[0]


def test_the_eta_costs_the_next_steps_iterations_at_its_subspace():
    """rank_scale: the pooled cost per inner iteration of the finished steps, taken to the next
    step's subspace by K^1.3 (the thesis protocol at 192² went 6 → 7 curves after step 2, and
    its step-2 ETA was 24–35 % low)."""
    from blochmap.service.reconstruct import RANK_COST_EXPONENT, rank_scale

    assert rank_scale([(6, 10), (6, 20)], 7) == pytest.approx((7 / 6) ** RANK_COST_EXPONENT)
    mixed = rank_scale([(6, 10), (12, 30)], 12)
    assert mixed == pytest.approx(12 ** 1.3 / ((10 * 6 ** 1.3 + 30 * 12 ** 1.3) / 40))
    assert rank_scale([(6, 10), (6, 20)], None) == 1.0  # the exact normal next: a caveat
    assert rank_scale([(None, 10), (6, 20)], 6) == 1.0  # an exact-normal step in the pool
    assert rank_scale([(6, 10)], 6) == pytest.approx(1.0)
