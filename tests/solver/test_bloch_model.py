"""The voxel-wise Bloch signal model (solver/bloch_model.py): binning, setup, frame signals,
the sensitivity products J, Jᴴ and the single-process model.

References: explicit per-frame means of the TR signals of ``simulate`` (with demodulation by
the receiver phases), dot-product adjoint tests, central finite differences of
``simulate_frames`` and the documented column-norm formula written out with loops.
"""
import dataclasses

import numpy as np
import pytest
from helpers import exact
from helpers.messages import assert_readable

from blochmap.solver import protocols
from blochmap.solver.bloch_model import (BlochSetup, BlochSignalModel, FrameSensitivities,
                                         binning_matrix, simulate_frames)
from blochmap.solver.checks import random_complex
from blochmap.solver.cvode import BlockIntegrator
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

TR, TE, FLIP = 4.5e-3, 2.25e-3, np.radians(45.0)
SINC = PulseShape("sinc", 0.9e-3)
N_TR, SPOKES = 12, 4  #: 12 TRs, 4 per frame → 3 frames
N_FRAMES = N_TR // SPOKES
R1 = np.array([1.0, 2.5, 0.7])  #: [1/s]
R2 = np.array([10.0, 25.0, 6.0])  #: [1/s]
B1 = np.array([1.0, 0.9, 1.1])


def sequence():
    return protocols.ir_bssfp(TR, TE, FLIP, N_TR, SINC)


def setup_of(parameters=(Param.R1, Param.R2), demodulate=True, **kwargs) -> BlochSetup:
    seq = sequence()
    phases = seq.receiver_phases() if demodulate else None
    binning = binning_matrix(np.arange(N_TR) // SPOKES, N_FRAMES, phases)
    return BlochSetup(seq, binning, parameters=parameters, **kwargs)


# --- binning_matrix -------------------------------------------------------------------------

def test_binning_rows_average_the_trs_of_each_frame():
    frame_of_tr = np.array([0, 0, 1, 2, 1, 1, -1, 2])
    matrix = binning_matrix(frame_of_tr, 3)
    assert matrix.shape == (3, 8)
    expected = np.zeros((3, 8))
    expected[0, [0, 1]] = 1 / 2
    expected[1, [2, 4, 5]] = 1 / 3
    expected[2, [3, 7]] = 1 / 2
    assert np.array_equal(matrix, expected)
    assert not np.any(matrix[:, 6])  # frame −1: the TR is not used
    signals = np.random.default_rng(1).standard_normal((8, 4))
    assert np.allclose(matrix @ signals, [signals[[0, 1]].mean(0), signals[[2, 4, 5]].mean(0),
                                          signals[[3, 7]].mean(0)])


def test_binning_demodulates_by_the_receiver_phases():
    """B[f, n] = e^{−iφ_n}/count: alternating bSSFP signals e^{iφ_n}·s average to s."""
    frame_of_tr = np.array([0, 0, 0, 1, 1, 1])
    phases = np.pi * (np.arange(6) % 2)
    matrix = binning_matrix(frame_of_tr, 2, phases)
    assert np.allclose(np.abs(matrix[0, :3]), 1 / 3) and np.allclose(np.abs(matrix[1, 3:]), 1 / 3)
    assert np.allclose(matrix, binning_matrix(frame_of_tr, 2) * np.exp(-1j * phases))
    alternating = np.exp(1j * phases) * (0.3 - 0.2j)
    assert np.allclose(matrix @ alternating, [0.3 - 0.2j, 0.3 - 0.2j])


def test_binning_rejects_a_frame_without_trs():
    with pytest.raises(ValueError) as error:
        binning_matrix(np.array([0, 0, 2, 2]), 3)
    assert_readable(error, "frame", "TR")


# --- BlochSetup -----------------------------------------------------------------------------

def test_setup_rejects_binning_of_another_length():
    seq = sequence()
    with pytest.raises(ValueError) as error:
        BlochSetup(seq, binning_matrix(np.arange(N_TR - 1) // SPOKES, N_FRAMES))
    assert_readable(error, f"{N_TR - 1} TRs", f"{N_TR} readouts")


def test_setup_defaults_and_frozen():
    setup = setup_of()
    assert setup.n_frames == N_FRAMES
    assert setup.parameters == (Param.R1, Param.R2) and setup.profile is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        setup.rtol = 1.0


# --- simulate_frames --------------------------------------------------------------------------

def test_frame_signals_are_the_binned_tr_signals():
    """Frame f = mean over its TRs of e^{−iφ_n}·S_n (and the same for every sensitivity),
    with S_n from ``simulate`` at M0 = 1, Δω = 0 and the setup's tolerances."""
    setup = setup_of(parameters=(Param.B1, Param.R1, Param.R2), rtol=1e-9, atol=1e-11)
    signal, sensitivity = simulate_frames(setup, R1, R2, B1)
    assert signal.shape == (N_FRAMES, R1.size)
    assert sensitivity.shape == (3, N_FRAMES, R1.size)
    reference = simulate(setup.sequence, Tissue(R1, R2, 1.0, B1, 0.0),
                         integrator=BlockIntegrator(1e-9, 1e-11))
    demodulated = np.exp(-1j * setup.sequence.receiver_phases())
    for frame in range(N_FRAMES):
        trs = slice(SPOKES * frame, SPOKES * (frame + 1))
        expected = (reference.signal[:, trs] * demodulated[trs]).mean(axis=1)
        assert np.allclose(signal[frame], expected, rtol=0, atol=1e-12)
        for row, param in enumerate(setup.parameters):  # in the setup's parameter order
            expected = (reference.sensitivity[param][:, trs] * demodulated[trs]).mean(axis=1)
            assert np.allclose(sensitivity[row, frame], expected, rtol=0, atol=1e-12)


def test_demodulated_bssfp_frames_do_not_alternate():
    """Averaging 4 alternating bSSFP TRs without demodulation nearly cancels; with it the
    frames carry the signal (the reason the binning takes the receiver phases)."""
    plain, _ = simulate_frames(setup_of(demodulate=False), R1, R2, B1)
    demodulated, _ = simulate_frames(setup_of(demodulate=True), R1, R2, B1)
    assert np.all(np.abs(demodulated[1:]) > 5 * np.abs(plain[1:]))


# --- FrameSensitivities ---------------------------------------------------------------------

@pytest.mark.parametrize("source", ["random", "simulated"])
def test_jvp_and_vjp_are_adjoint(source):
    """<J d, r> = <d, Jᴴ r> for random complex directions and residuals, with random complex
    sensitivities or those of a simulation (R1, R2, B1)."""
    rng = np.random.default_rng(2)
    if source == "random":
        sensitivity = random_complex(rng, (3, 5, 7))
    else:
        setup = setup_of(parameters=(Param.R1, Param.R2, Param.B1))
        sensitivity = simulate_frames(setup, R1, R2, B1)[1]
    products = FrameSensitivities(sensitivity)
    n_params, n_frames, n_voxels = sensitivity.shape
    for _ in range(3):
        d = random_complex(rng, (n_params, n_voxels))
        r = random_complex(rng, (n_frames, n_voxels))
        forward = products.jvp(d)
        lhs, rhs = np.vdot(r, forward), np.vdot(products.vjp(r), d)
        assert abs(lhs - rhs) < 1e-12 * np.linalg.norm(forward) * np.linalg.norm(r)


def test_jvp_and_vjp_are_the_pointwise_products():
    """J d = Σ_p S_p·d_p and Jᴴ r = Σ_f conj(S_f)·r_f, voxel by voxel (written as loops)."""
    rng = np.random.default_rng(3)
    sensitivity = random_complex(rng, (2, 4, 3))
    products = FrameSensitivities(sensitivity)
    d, r = random_complex(rng, (2, 3)), random_complex(rng, (4, 3))
    for v in range(3):
        assert np.allclose(products.jvp(d)[:, v], sensitivity[:, :, v].T @ d[:, v])
        assert np.allclose(products.vjp(r)[:, v], sensitivity[:, :, v].conj() @ r[:, v])
    assert products.frame_sensitivities() is sensitivity


def test_column_norms_formula():
    """sqrt(Σ_v w_v Σ_f |∂s_f(v)/∂p|²); zero weights give zero; scaling w scales by √c."""
    rng = np.random.default_rng(4)
    sensitivity = random_complex(rng, (3, 4, 6))
    weights = rng.uniform(0.0, 2.0, 6)
    norms = FrameSensitivities(sensitivity).column_norms(weights)
    for p in range(3):
        total = sum(weights[v] * sum(abs(sensitivity[p, f, v]) ** 2 for f in range(4))
                    for v in range(6))
        assert norms[p] == pytest.approx(np.sqrt(total), rel=1e-13)
    products = FrameSensitivities(sensitivity)
    assert np.array_equal(products.column_norms(np.zeros(6)), np.zeros(3))
    assert np.allclose(products.column_norms(4.0 * weights), 2.0 * norms, rtol=1e-14)


@pytest.mark.parametrize("off_resonance", [None, 2 * np.pi * np.array([15.0, -40.0, 70.0])],
                         ids=["on-resonance", "b0-map"])
@pytest.mark.parametrize("parameters", [(Param.R1, Param.R2), (Param.R1, Param.R2, Param.B1)],
                         ids=["r1-r2", "r1-r2-b1"])
def test_jvp_matches_finite_differences_of_simulate_frames(parameters, off_resonance):
    """J·d against (s(p + h·d) − s(p − h·d))/(2h) for a random real direction.

    rtol 1e-10 and h = 1e-5 (relative): truncation ~h² = 1e-10, integration noise at most
    ~rtol/h = 1e-5 (measured: 1e-8 and 6e-10); 1e-6 relative to
    ‖J d‖ keeps a margin and still catches a wrong sensitivity of any one parameter.
    """
    rng = np.random.default_rng(5)
    setup = setup_of(parameters, rtol=1e-10, atol=1e-12)
    point = {Param.R1: R1, Param.R2: R2, Param.B1: B1}
    signal, sensitivity = simulate_frames(setup, R1, R2, B1, off_resonance)
    direction = rng.standard_normal((len(parameters), R1.size))
    h = 1e-5
    shifted = []
    for sign in (1.0, -1.0):
        values = dict(point)
        for row, param in enumerate(parameters):
            values[param] = point[param] * (1 + sign * h * direction[row])
        shifted.append(simulate_frames(setup, values[Param.R1], values[Param.R2],
                                       values[Param.B1], off_resonance)[0])
    # the direction was relative: in absolute units d_p = p·direction_p
    absolute = direction * np.stack([point[param] for param in parameters])
    analytic = FrameSensitivities(sensitivity).jvp(absolute)
    finite = (shifted[0] - shifted[1]) / (2 * h)
    assert np.linalg.norm(finite - analytic) / np.linalg.norm(analytic) < 1e-6


def test_off_resonant_frames_match_exact_matrix_exponentials():
    """A measured B0 map's Δω per voxel: the frames of simulate_frames against the exact
    propagation (tests/helpers/exact: expm of every interval, the sinc in 2000 pieces) with
    Δf = 0, 15, −40 Hz; sensitivities by one-sided differences would be no more exact, the
    finite-difference test above covers them with Δω."""
    setup = setup_of(rtol=1e-9, atol=1e-11)
    off_resonance = 2 * np.pi * np.array([0.0, 15.0, -40.0])
    signal, _ = simulate_frames(setup, R1, R2, B1, off_resonance)
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    expected = np.stack([exact.ir_bssfp(exact.Isochromat(r1, r2, w, b1), TR, TE, FLIP, N_TR,
                                        envelope, SINC.duration)
                         for r1, r2, w, b1 in zip(R1, R2, off_resonance, B1)], axis=1)
    expected = setup.binning @ expected
    assert np.abs(signal - expected).max() < 1e-5 * np.abs(expected).max()
    on_resonance, _ = simulate_frames(setup, R1, R2, B1)
    assert np.abs(on_resonance[:, 2] - signal[:, 2]).max() > 1e-3  # −40 Hz shows


# --- BlochSignalModel -----------------------------------------------------------------------

def test_linearize_returns_signal_and_sensitivities():
    setup = setup_of()
    model = BlochSignalModel(setup)
    assert model.n_frames == N_FRAMES and model.setup is setup
    signal, products = model.linearize(R1, R2, B1)
    expected_signal, expected_sensitivity = simulate_frames(setup, R1, R2, B1)
    assert isinstance(products, FrameSensitivities)
    assert np.array_equal(signal, expected_signal)
    assert np.array_equal(products.frame_sensitivities(), expected_sensitivity)
    model.close()


def test_linearize_keeps_nothing():
    """A second linearisation at another point leaves the first one's products unchanged, and
    the model holds no state besides its setup."""
    rng = np.random.default_rng(6)
    model = BlochSignalModel(setup_of())
    first_signal, first = model.linearize(R1, R2, B1)
    d = rng.standard_normal((2, R1.size))
    r = random_complex(rng, (N_FRAMES, R1.size))
    before = (first_signal.copy(), first.jvp(d), first.vjp(r), first.column_norms(np.ones(3)))
    second_signal, second = model.linearize(2 * R1, 0.5 * R2, B1)
    assert not np.allclose(second_signal, first_signal)  # a genuinely different point
    after = (first_signal, first.jvp(d), first.vjp(r), first.column_norms(np.ones(3)))
    for old, new in zip(before, after):
        assert np.array_equal(old, new)
    assert set(vars(model)) == {"setup"}
