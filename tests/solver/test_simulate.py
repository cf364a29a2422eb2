"""Physics checks of the Bloch + sensitivity engine against independent exact solutions.

References come from ``tests/helpers/exact.py`` (numpy/scipy matrix exponentials, no solver
code) and from closed forms: the relaxation solution (thesis eq.
simulation_verification_relaxation_bloch_solution), the bSSFP steady state (Freeman–Hill),
CPMG echo decay; sensitivities are checked against central finite differences (thesis eq.
sensitivities_verification_difference_quotient).
"""
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import exact

from blochmap.solver import bloch_model, protocols
from blochmap.solver import simulate as simulate_module
from blochmap.solver.cvode import BlockIntegrator
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import FreePrecession, Readout, RFPulse, Sequence, Spoiler
from blochmap.solver.simulate import simulate, simulate_tiles
from blochmap.solver.slice_profile import SliceProfile

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3, 3.5, 0.46)
INSTANT = PulseShape("hard", 0.0)
TIGHT = BlockIntegrator(rtol=1e-10, atol=1e-12)
HZ = 2 * np.pi  #: rad/s per Hz

#: (T1 [s], T2 [s], off-resonance [rad/s], B1) of the few voxels most checks use.
VOXELS = [(1.0, 0.1, 0.0, 1.0), (0.8, 0.05, 40 * HZ, 0.9), (1.4, 0.2, -15 * HZ, 1.15)]


def tissue_of(voxels, m0=1.0) -> Tissue:
    t1, t2, off_resonance, b1 = np.array(voxels, dtype=float).T
    return Tissue.from_times(t1, t2, m0, b1, off_resonance)


def spins_of(voxels):
    return [exact.Isochromat.from_times(t1, t2, dw, b1) for t1, t2, dw, b1 in voxels]


def relative_to_peak(value, reference) -> float:
    """max |value − reference| / max |reference|."""
    return float(np.max(np.abs(value - reference)) / np.max(np.abs(reference)))


# --- 1. relaxation block --------------------------------------------------------------------

RELAXATION_TIME = 0.2  #: Δt of the thesis's relaxation check [s]
START_FLIP, START_PHASE = np.radians(60.0), np.radians(30.0)


def relaxation_grid() -> list:
    voxels = []
    for t1 in (0.05, 0.3, 1.0, 3.0):
        for t2 in (0.01, 0.05, 0.2, 1.0):
            for off_resonance in (0.0, 7 * HZ, -23 * HZ):
                if t2 <= t1:
                    voxels.append((t1, t2, off_resonance, 1.0))
    return voxels


@pytest.mark.parametrize("path, integrator, tolerance", [
    ("direct", BlockIntegrator(), 1e-6), ("direct", TIGHT, 1e-8), ("reuse", None, 1e-12)],
    ids=["cvode-default", "cvode-tight", "closed-form"])
def test_relaxation_block_matches_analytic_solution(path, integrator, tolerance):
    """Hard 60° (phase 30°) pulse, 0.2 s of free precession, then Mxy and (spoil + 90°) Mz.

    ``direct`` integrates the free precession with CVODE, ``reuse`` uses its closed form.
    """
    voxels = relaxation_grid()
    sequence = Sequence((RFPulse(START_FLIP, START_PHASE, INSTANT), FreePrecession(RELAXATION_TIME),
                         Readout(), Spoiler(), RFPulse(np.pi / 2, 0.0, INSTANT), Readout()))
    result = simulate(sequence, tissue_of(voxels), path, integrator=integrator)
    t1, t2, off_resonance, _ = np.array(voxels).T
    # from +z, a rotation by α about (cos φ, sin φ, 0) with dM/dt = M × Ω gives:
    mx0 = -np.sin(START_PHASE) * np.sin(START_FLIP)
    my0 = np.cos(START_PHASE) * np.sin(START_FLIP)
    mz0 = np.cos(START_FLIP)
    theta = off_resonance * RELAXATION_TIME
    e2, e1 = np.exp(-RELAXATION_TIME / t2), np.exp(-RELAXATION_TIME / t1)
    mx = (mx0 * np.cos(theta) + my0 * np.sin(theta)) * e2
    my = (my0 * np.cos(theta) - mx0 * np.sin(theta)) * e2
    mz = 1.0 + (mz0 - 1.0) * e1
    assert np.max(np.abs(result.signal[:, 0] - (mx + 1j * my))) < tolerance
    assert np.max(np.abs(result.signal[:, 1] - 1j * mz)) < tolerance


# --- 3. IR-bSSFP with hard pulses -----------------------------------------------------------

@pytest.mark.parametrize("path, repetitions", [("reuse", 300), ("direct", 40)])
def test_hard_pulse_ir_bssfp_matches_exact_propagation(path, repetitions):
    sequence = protocols.ir_bssfp(TR, TE, FLIP, repetitions, SINC).with_hard_pulses()
    result = simulate(sequence, tissue_of(VOXELS), path)
    for voxel, spin in enumerate(spins_of(VOXELS)):
        reference = exact.ir_bssfp(spin, TR, TE, FLIP, repetitions)
        assert np.max(np.abs(result.signal[voxel] - reference)) < 1e-6


@pytest.mark.parametrize("flip_deg", [20.0, 45.0, 70.0])
def test_hard_pulse_bssfp_reaches_freeman_hill_steady_state(flip_deg):
    t1, t2, tr = 1.0, 0.1, TR
    flip = np.radians(flip_deg)
    sequence = protocols.ir_bssfp(tr, tr / 2, flip, 3000, SINC).with_hard_pulses()
    signal = simulate(sequence, Tissue.from_times(t1, t2)).signal[0]
    e1, e2 = np.exp(-tr / t1), np.exp(-tr / t2)
    steady = np.sin(flip) * (1 - e1) * np.sqrt(e2) / (1 - (e1 - e2) * np.cos(flip) - e1 * e2)
    assert abs(abs(signal[-1]) - steady) / steady < 1e-4
    assert abs(abs(signal[-2]) - steady) / steady < 1e-4


# --- 4. shaped pulses with relaxation during RF -----------------------------------------------

RASTER_STEPS = 2000


def test_rastered_reference_converges():
    """The 2000-step reference is converged far below the 5e-5 contract (midpoint: error ∝ 1/N²)."""
    spin = spins_of(VOXELS)[1]
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    fine = exact.ir_bssfp(spin, TR, TE, FLIP, 100, envelope, SINC.duration, RASTER_STEPS)
    coarse = exact.ir_bssfp(spin, TR, TE, FLIP, 100, envelope, SINC.duration, RASTER_STEPS // 2)
    assert np.max(np.abs(fine - coarse)) < 1e-6


@pytest.mark.parametrize("path, repetitions", [("reuse", 400), ("direct", 40)])
def test_sinc_ir_bssfp_matches_rastered_exact_propagation(path, repetitions):
    sequence = protocols.ir_bssfp(TR, TE, FLIP, repetitions, SINC)
    result = simulate(sequence, tissue_of(VOXELS), path)
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    for voxel, spin in enumerate(spins_of(VOXELS)):
        reference = exact.ir_bssfp(spin, TR, TE, FLIP, repetitions, envelope, SINC.duration,
                                   RASTER_STEPS)
        assert np.max(np.abs(result.signal[voxel] - reference)) < 5e-5


def test_long_sinc_pulse_with_strong_relaxation_matches_rastered_pulse():
    """4 ms sinc pulses on short T1/T2 and off-resonance: relaxation during RF matters."""
    pulse = PulseShape("sinc", 4e-3, 4.0, 0.46)
    voxels = [(0.1, 0.01, 0.0, 1.0), (0.3, 0.02, 200 * HZ, 0.8)]
    envelope = exact.sinc_envelope(pulse.duration, pulse.bwtp, pulse.window)
    for flip_deg in (30.0, 90.0, 160.0):
        flip = np.radians(flip_deg)
        signal = simulate(Sequence((RFPulse(flip, 0.0, pulse), Readout())),
                          tissue_of(voxels)).signal[:, 0]
        for voxel, spin in enumerate(spins_of(voxels)):
            m = exact.shaped_pulse(spin, envelope, pulse.duration, flip, 0.0) @ exact.EQUILIBRIUM
            assert abs(signal[voxel] - (m[0] + 1j * m[1])) < 5e-5


# --- 5. sensitivities vs finite differences -----------------------------------------------

FD_STEP = 1e-4  #: relative finite-difference step
FD_VOXELS = [(1.0, 0.1, 0.0, 1.0, 1.0), (0.8, 0.06, 30 * HZ, 0.9, 0.7)]  # + M0


def fd_sequences():
    return {
        "ir-bssfp-sinc": protocols.ir_bssfp(TR, TE, FLIP, 20, SINC),
        "ir-flash-sinc": protocols.ir_flash(5e-3, 3e-3, np.radians(8.0), 20,
                                            PulseShape("sinc", 1e-3), inversion_time=0.01),
        "multi-echo-se-hard": protocols.multi_echo_spin_echo(10e-3, 6),
    }


FIELDS = {Param.R1: "r1", Param.R2: "r2", Param.M0: "m0", Param.B1: "b1"}  #: Tissue fields


def perturbed_tissues(base: Tissue, step: float) -> Tissue:
    """Voxels [base, then per Param: value·(1 + h), value·(1 − h)]: one CVODE system for all."""
    columns = {name: [getattr(base, name)] for name in FIELDS.values()}
    for perturbed in FIELDS.values():
        for sign in (1.0, -1.0):
            for name in FIELDS.values():
                value = getattr(base, name)
                columns[name].append(value * (1 + sign * step) if name == perturbed else value)
    return Tissue(*(np.concatenate(columns[name]) for name in FIELDS.values()),
                  np.tile(base.off_resonance, 1 + 2 * len(FIELDS)))


@pytest.mark.parametrize("name", list(fd_sequences()))
@pytest.mark.parametrize("path", ["reuse", "direct"])
def test_sensitivities_match_central_finite_differences(name, path):
    t1, t2, off_resonance, b1, m0 = np.array(FD_VOXELS).T
    base = Tissue.from_times(t1, t2, m0, b1, off_resonance)
    result = simulate(fd_sequences()[name], perturbed_tissues(base, FD_STEP), path,
                      integrator=TIGHT)
    n = base.size
    for number, param in enumerate(FIELDS):
        plus = result.signal[n * (1 + 2 * number): n * (2 + 2 * number)]
        minus = result.signal[n * (2 + 2 * number): n * (3 + 2 * number)]
        finite = (plus - minus) / (2 * FD_STEP * getattr(base, FIELDS[param])[:, None])
        for voxel in range(n):
            error = relative_to_peak(finite[voxel], result.sensitivity[param, voxel])
            assert error < 1e-4, f"{param.name} voxel {voxel}: {error:.2e}"


# --- 6. direct vs reuse ---------------------------------------------------------------------

def path_sequences():
    rng = np.random.default_rng(7)
    sinc = PulseShape("sinc", 1e-3, 3.5)
    flips = np.radians(rng.choice([5.0, 12.0, 30.0, 45.0, 60.0], size=40))
    variable = protocols.pulse_train(5e-3, 2.5e-3, flips, np.pi * (np.arange(40) % 2), sinc)
    return {
        "ir-bssfp-sinc": protocols.ir_bssfp(TR, TE, FLIP, 60, SINC),
        "flash": protocols.flash(5e-3, 2.5e-3, np.radians(10.0), 30, sinc),
        "ir-flash": protocols.ir_flash(5e-3, 2.5e-3, np.radians(10.0), 30, sinc, 0.02),
        "phase-cycled-bssfp": protocols.phase_cycled_bssfp(TR, TE, FLIP, 15, SINC,
                                                           recovery=2.0),
        "multi-echo-se": protocols.multi_echo_spin_echo(
            10e-3, 8, PulseShape("sinc", 1e-3), PulseShape("sinc", 2e-3)),
        "variable-flip-train": Sequence(tuple(variable), "vfa"),
    }


#: VOXELS[:2] on resonance: the reuse path runs in the (y, z) plane form where the phases allow
ON_RESONANCE = [(t1, t2, 0.0, b1) for t1, t2, _, b1 in VOXELS[:2]]


def assert_paths_agree(sequence, integrator, signal_tolerance, sensitivity_tolerance,
                       voxels=VOXELS[:2]):
    """Signals: max abs difference; sensitivities: relative to each parameter's peak."""
    tissue = tissue_of(voxels)
    reuse = simulate(sequence, tissue, "reuse", integrator=integrator)
    direct = simulate(sequence, tissue, "direct", integrator=integrator)
    assert np.max(np.abs(reuse.signal - direct.signal)) < signal_tolerance
    for param in Param:
        error = relative_to_peak(reuse.sensitivity[param], direct.sensitivity[param])
        assert error < sensitivity_tolerance, f"{param.name}: {error:.2e}"


@pytest.mark.parametrize("voxels", [VOXELS[:2], ON_RESONANCE], ids=["off-resonance", "plane"])
@pytest.mark.parametrize("name", list(path_sequences()))
def test_direct_and_reuse_paths_agree(name, voxels):
    """Same physics on both paths: compared where CVODE's own error is far below 1e-6.  On
    resonance the reuse path keeps (My, Mz) only wherever every pulse is along ±x (all these
    sequences but the phase-cycled one); the direct path always integrates the full state."""
    assert_paths_agree(path_sequences()[name], TIGHT, 1e-6, 1e-6, voxels)


def test_plane_form_is_used_exactly_where_the_plane_is_invariant():
    sequences = path_sequences()

    def plan_of(name):
        return simulate_module._Plan.of(sequences[name])
    on, off = tissue_of(ON_RESONANCE), tissue_of(VOXELS[:2])
    assert simulate_module._stays_in_plane(plan_of("ir-bssfp-sinc"), on)
    assert simulate_module._stays_in_plane(plan_of("variable-flip-train"), on)
    assert not simulate_module._stays_in_plane(plan_of("ir-bssfp-sinc"), off)
    assert not simulate_module._stays_in_plane(plan_of("phase-cycled-bssfp"), on)


@pytest.mark.parametrize("profile", [None, SliceProfile.from_pulse(SINC, 3, 5e-3)],
                         ids=["no-profile", "slice-profile"])
def test_tiles_stream_the_same_result_as_simulate(profile):
    """simulate_tiles: the tiles of simulate(tile_size=2 voxels' spins), M0 scaling included, in
    one reused buffer (each tile used before the next is taken)."""
    sequence = protocols.ir_bssfp(TR, TE, FLIP, 30, SINC)
    tissue = tissue_of(VOXELS + ON_RESONANCE, m0=np.array([1.0, 2.0, 0.5, 1.5, 3.0]))
    spins = 2 * (profile.size if profile else 1)
    whole = simulate(sequence, tissue, profile=profile, tile_size=spins)
    seen = []
    for part, result in simulate_tiles(sequence, tissue, profile=profile, tile_size=spins):
        np.testing.assert_array_equal(result.signal, whole.signal[part])
        np.testing.assert_array_equal(result.sensitivity, whole.sensitivity[:, part])
        seen.append((part.start, part.stop))
    assert seen == [(0, 2), (2, 4), (4, 5)]


def test_direct_and_reuse_paths_agree_at_default_tolerance():
    """At the default rtol 1e-8 the paths differ by CVODE's error: signals 3e-7, the small R2
    and B1 sensitivities ~2e-6 of their peak after 60 TRs."""
    assert_paths_agree(path_sequences()["ir-bssfp-sinc"], None, 1e-6, 1e-5)


# --- 8. the shared truth signals ------------------------------------------------------------

def shared_data() -> Path:
    default = Path(__file__).resolve().parents[3] / "shared" / "data"
    return Path(os.environ.get("BLOCHMAP_SHARED_DATA", default))


def test_shared_truth_signals_reproduced():
    truth_file = shared_data() / "tubes24-singleshot.truth.h5"
    if not truth_file.exists():
        pytest.skip(f"shared data set not found at {truth_file} (set BLOCHMAP_SHARED_DATA)")
    h5py = pytest.importorskip("h5py")
    with h5py.File(truth_file, "r") as truth:
        label, t1, t2 = truth["label"][()], truth["T1"][()], truth["T2"][()]
        signals = truth["signals"][()]
    tubes = range(1, signals.shape[0] + 1)  # label 0 is background, signal row k is tube k + 1
    # T1/T2 are stored as float32; the thesis values are given to the millisecond
    t1s = [round(float(t1[label == tube][0]), 6) for tube in tubes]
    t2s = [round(float(t2[label == tube][0]), 6) for tube in tubes]
    sequence = protocols.ir_bssfp(TR, TE, FLIP, signals.shape[1], SINC)
    result = simulate(sequence, Tissue.from_times(t1s, t2s))
    assert np.max(np.abs(result.signal - signals)) < 1e-6


# --- 10. multi-echo spin echo ---------------------------------------------------------------

ECHO_SPACING = 10e-3


def test_cpmg_echoes_decay_with_t2():
    t2 = np.array([0.02, 0.05, 0.2])
    sequence = protocols.multi_echo_spin_echo(ECHO_SPACING, 12)
    signal = simulate(sequence, Tissue.from_times(1.0, t2)).signal
    echoes = np.arange(1, 13) * ECHO_SPACING
    expected = np.exp(-echoes[None, :] / t2[:, None])
    assert np.max(np.abs(np.abs(signal) - expected)) < 1e-12


def test_spin_echo_refocuses_off_resonance():
    off_resonance = np.array([0.0, 13 * HZ, -77 * HZ, 250 * HZ])
    sequence = protocols.multi_echo_spin_echo(ECHO_SPACING, 8)
    signal = simulate(sequence, Tissue.from_times(1.0, 0.08, off_resonance=off_resonance)).signal
    assert np.max(np.abs(signal - signal[0])) < 1e-12
    echoes = np.arange(1, 9) * ECHO_SPACING
    assert np.max(np.abs(np.abs(signal[0]) - np.exp(-echoes / 0.08))) < 1e-12


def test_unknown_path_is_rejected():
    with pytest.raises(ValueError, match="path"):
        simulate(protocols.flash(5e-3, 2e-3, 0.1, 2), Tissue.from_times(1.0, 0.1), "euler")


@pytest.mark.parametrize("profile", [None, SliceProfile.from_pulse(SINC, 3, 5e-3)],
                         ids=["no-profile", "slice-profile"])
def test_tiling_does_not_change_results(profile):
    """Voxels split into tiles of 2 (closed-form propagators: identical up to rounding; a tile
    without off-resonance runs in the (y, z) plane form, the whole in the full form)."""
    sequence = protocols.ir_bssfp(TR, TE, FLIP, 50, SINC).with_hard_pulses()
    tissue = tissue_of(VOXELS + VOXELS[:2])
    whole = simulate(sequence, tissue, profile=profile)
    tiled = simulate(sequence, tissue, profile=profile, tile_size=2)
    assert np.max(np.abs(whole.signal - tiled.signal)) < 1e-12
    assert np.max(np.abs(whole.sensitivity - tiled.sensitivity)) < 1e-11


@pytest.mark.parametrize("path", ["reuse", "direct"])
@pytest.mark.parametrize("profile", [None, SliceProfile.from_pulse(SINC, 3, 5e-3)],
                         ids=["no-profile", "slice-profile"])
@pytest.mark.parametrize("voxels", [VOXELS, ON_RESONANCE], ids=["off-resonance", "plane"])
def test_frames_summed_while_recording_equal_the_binned_readouts(path, profile, voxels):
    """simulate(binning=B) gives B·S of the readouts (frames of uneven sizes, an unused TR,
    demodulating phases, a frame that straddles the recorder's 64-readout blocks), M0 scaling
    and the slice-profile average included, in the plane form and the full one."""
    n = 150
    sequence = protocols.ir_bssfp(TR, TE, FLIP, n, SINC)
    frame_of_tr = np.minimum(np.arange(n) // 23, 5)
    frame_of_tr[7] = -1
    phases = np.pi * (np.arange(n) % 2)
    binning = bloch_model.binning_matrix(frame_of_tr, 6, phases)
    tissue = tissue_of(voxels, m0=np.linspace(0.5, 2.0, len(voxels)))
    readouts = simulate(sequence, tissue, path, profile=profile)
    frames = simulate(sequence, tissue, path, profile=profile, binning=binning)
    assert frames.signal.shape == (len(voxels), 6)
    np.testing.assert_allclose(frames.signal, readouts.signal @ binning.T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(frames.sensitivity, readouts.sensitivity @ binning.T, rtol=0,
                               atol=1e-13)


def test_a_binning_of_the_wrong_length_is_refused():
    sequence = protocols.flash(5e-3, 2e-3, 0.1, 4)
    with pytest.raises(ValueError, match="binning"):
        simulate(sequence, Tissue.from_times(1.0, 0.1), binning=np.ones((2, 3)))
