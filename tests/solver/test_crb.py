"""Cramér–Rao bounds and identifiability (blochmap.solver.crb) against hand-derived Fisher
matrices, finite differences of the simulated signal, and the identifiability table of
docs/reconstruction.md (B1 is not encoded by IR-bSSFP with a constant flip angle)."""
import numpy as np
import pytest

from blochmap.solver import crb, protocols
from blochmap.solver.bloch_model import binning_matrix
from blochmap.solver.crb import Estimated
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import FreePrecession, Readout, RFPulse, Sequence, Spoiler
from blochmap.solver.simulate import simulate

HARD = PulseShape("hard", 0.0)
TR, TE = 4.5e-3, 2.25e-3
#: three of the thesis's tubes (T1, T2 [s])
TUBES_T1, TUBES_T2 = np.array([0.819, 1.131, 1.428]), np.array([0.054, 0.131, 0.226])
SIGMA = 0.01


def _bounds(sequence, tissue, estimate_b1, sigma=SIGMA, binning=None):
    parameters = crb.parameters_for(estimate_b1)
    jacobian = crb.time_jacobian(simulate(sequence, tissue).sensitivity, tissue, parameters)
    if binning is not None:
        jacobian = crb.frame_jacobian(jacobian, binning)
    return crb.cramer_rao(jacobian, crb.parameter_values(tissue, parameters), sigma, parameters)


def _two_parameter_bound(a, b, sigma):
    """CRB of the first of two real parameters of s = f with columns a, b (hand-inverted 2×2:
    (F⁻¹)_00 = F_11/det, F = (2/σ²)[[a·a, a·b], [a·b, b·b]])."""
    aa, ab, bb = a @ a, a @ b, b @ b
    return sigma / np.sqrt(2) * np.sqrt(bb / (aa * bb - ab ** 2))


def test_saturation_recovery_bound_of_t1_by_hand():
    """Saturate, wait τ_k, read right after a hard 90°: |s_k| = M0·(1 − exp(−τ_k/T1)), so
    ∂s/∂T1 = −M0·τ_k/T1²·exp(−τ_k/T1), ∂s/∂M0 = 1 − exp(−τ_k/T1), ∂s/∂T2 = 0 exactly."""
    t1, m0 = 0.9, 2.0
    waits = np.array([0.1, 0.3, 0.6, 1.0, 1.5, 2.5, 4.0])
    blocks = [RFPulse(np.pi / 2, 0.0, HARD), Spoiler()]
    for wait in waits:
        blocks += [FreePrecession(wait), RFPulse(np.pi / 2, 0.0, HARD), Readout(), Spoiler()]
    tissue = Tissue.from_times([t1], [0.08], m0)
    result = _bounds(Sequence(tuple(blocks)), tissue, estimate_b1=False)
    recovery = np.exp(-waits / t1)
    d_t1, d_m0 = -m0 * waits / t1 ** 2 * recovery, 1 - recovery
    assert result.bounds[0, Estimated.T1] == pytest.approx(
        _two_parameter_bound(d_t1, d_m0, SIGMA), rel=1e-9)
    assert result.bounds[0, Estimated.M0] == pytest.approx(
        _two_parameter_bound(d_m0, d_t1, SIGMA), rel=1e-9)
    assert result.bounds[0, Estimated.T2] == np.inf  # no transverse history: T2 not encoded
    assert result.smallest_singular_value[0] == 0.0
    np.testing.assert_allclose(result.weakest_direction[0], [0, 1, 0], atol=1e-12)


def test_cpmg_bound_of_t2_is_that_of_a_mono_exponential():
    """Ideal CPMG echoes s_k = M0·exp(−k·ESP/T2) (T1 never reaches the signal): the T2 bound is
    the mono-exponential one, and every bound grows linearly with σ."""
    t2, m0, spacing, echoes = 0.08, 1.5, 0.01, 32
    sequence = protocols.multi_echo_spin_echo(spacing, echoes)
    tissue = Tissue.from_times([1.0], [t2], m0)
    times = spacing * np.arange(1, echoes + 1)
    decay = np.exp(-times / t2)
    expected = _two_parameter_bound(m0 * times / t2 ** 2 * decay, decay, SIGMA)
    result = _bounds(sequence, tissue, estimate_b1=False)
    assert result.bounds[0, Estimated.T2] == pytest.approx(expected, rel=1e-8)
    assert result.bounds[0, Estimated.T1] == np.inf
    tripled = _bounds(sequence, tissue, estimate_b1=False, sigma=3 * SIGMA)
    np.testing.assert_allclose(tripled.bounds[0, 1:], 3 * result.bounds[0, 1:], rtol=1e-12)
    assert tripled.smallest_singular_value == pytest.approx(result.smallest_singular_value)


def test_jacobian_and_fisher_match_finite_differences_of_the_signal():
    """∂s/∂(T1, T2, M0, B1) from the sensitivities (chain rule from R1, R2) = central
    differences of the simulated signal; so does F = (2/σ²)·Re(JᴴJ)."""
    angles = np.radians(45 + 25 * np.sin(2 * np.pi * np.arange(120) / 120))
    sequence = protocols.ir_bssfp(TR, TE, angles, 120, HARD)
    theta = np.array([1.1, 0.09, 1.3, 0.9])  # T1 [s], T2 [s], M0, B1
    tissue = Tissue.from_times([theta[0]], [theta[1]], theta[2], theta[3])
    parameters = crb.parameters_for(True)
    jacobian = crb.time_jacobian(simulate(sequence, tissue).sensitivity, tissue, parameters)
    columns = []
    for k in range(4):
        step = np.zeros(4)
        step[k] = 1e-5 * theta[k]
        up, down = (Tissue.from_times([t[0]], [t[1]], t[2], t[3])
                    for t in (theta + step, theta - step))
        columns.append((simulate(sequence, up).signal - simulate(sequence, down).signal)
                       / (2 * step[k]))
    numeric = np.stack(columns, axis=-1)
    np.testing.assert_allclose(jacobian, numeric, rtol=0, atol=1e-7 * np.abs(numeric).max())
    np.testing.assert_allclose(crb.fisher_information(jacobian, SIGMA),
                               crb.fisher_information(numeric, SIGMA), rtol=1e-6)


def _ir_bssfp(flip_angle, repetitions=300):
    return protocols.ir_bssfp(TR, TE, flip_angle, repetitions, HARD)


SINE = np.radians(45 + 25 * np.sin(2 * np.pi * np.arange(300) / 300))


def test_constant_flip_angle_does_not_encode_b1_a_sine_train_does():
    """docs/reconstruction.md: with B1 estimated, a constant 45° gives a (near) null direction
    that trades T2 against B1 and M0; 45° + 25°·sin(2πn/300) encodes it (~0.04)."""
    tissue = Tissue.from_times(TUBES_T1, TUBES_T2)
    constant = _bounds(_ir_bssfp(np.radians(45)), tissue, estimate_b1=True)
    sine = _bounds(_ir_bssfp(SINE), tissue, estimate_b1=True)
    assert np.all(constant.smallest_singular_value < 1e-3)
    assert np.all(sine.smallest_singular_value > 1e-2)
    direction = constant.weakest_direction
    np.testing.assert_array_equal(direction[:, Estimated.T2], 1.0)  # T2 up ...
    assert np.all(direction[:, Estimated.B1] > 0.3)  # ... with B1 up and M0 down
    assert np.all(direction[:, Estimated.M0] < -0.3)
    assert np.all(sine.relative[:, Estimated.B1] < 0.1)  # 1 % noise: B1 within 10 %
    assert np.all(constant.relative[:, Estimated.B1] > 1.0)  # B1 unknown to 100 %


def test_frames_of_20_give_the_documented_null_direction():
    """On frames of 20 readouts (the table's setting) the constant-flip-angle direction is
    null to ~1e-5 or below: the oscillating approach to the steady state, which carries what
    little B1 information the readouts have, averages out."""
    tissue = Tissue.from_times(TUBES_T1, TUBES_T2)
    sequence = _ir_bssfp(np.radians(45))
    binning = binning_matrix(np.arange(300) // 20, 15, sequence.receiver_phases())
    frames = _bounds(sequence, tissue, estimate_b1=True, binning=binning)
    assert np.all(frames.smallest_singular_value < 3e-5)
    assert np.all(frames.relative[:, Estimated.T2] > 10)  # or inf (not encoded)


def test_b1_fixed_is_well_conditioned_for_both_trains():
    tissue = Tissue.from_times(TUBES_T1, TUBES_T2)
    for flip_angle in (np.radians(45), SINE):
        fixed = _bounds(_ir_bssfp(flip_angle), tissue, estimate_b1=False)
        assert np.all(fixed.smallest_singular_value > 0.1)
        assert np.all(fixed.relative < 0.05)  # T1, T2, M0 within 5 % at 1 % noise


def test_dependent_columns_give_inf_only_along_the_null_space():
    """Columns (a, 2a, b): T1 and T2 cannot be told apart (inf, not an exception); M0 keeps the
    bound of the two-parameter model (a, b) (pseudo-inverse, the estimable part)."""
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 50)) + 1j * rng.normal(size=(2, 50))
    jacobian = np.stack([a, 2 * a, b], axis=-1)[None]
    result = crb.cramer_rao(jacobian, np.ones((1, 3)), SIGMA, crb.parameters_for(False))
    assert np.all(np.isinf(result.bounds[0, :2]))
    stacked = [np.concatenate([x.real, x.imag]) for x in (b, a)]
    assert result.bounds[0, 2] == pytest.approx(_two_parameter_bound(*stacked, SIGMA), rel=1e-9)
    assert result.smallest_singular_value[0] < 1e-12
    np.testing.assert_allclose(result.weakest_direction[0], [1, -0.5, 0], atol=1e-9)


def test_frames_of_a_signal_constant_within_each_frame_lose_no_information():
    """Whitened frame means of readouts that are equal within a frame carry the same Fisher
    information as the readouts themselves (the noise of a mean of N is σ/√N)."""
    rng = np.random.default_rng(4)
    per_frame = rng.normal(size=(1, 6, 3)) + 1j * rng.normal(size=(1, 6, 3))
    readouts = np.repeat(per_frame, 5, axis=1)  # 6 frames of 5 equal readouts
    binning = binning_matrix(np.arange(30) // 5, 6)
    np.testing.assert_allclose(
        crb.fisher_information(crb.frame_jacobian(readouts, binning), SIGMA),
        crb.fisher_information(readouts, SIGMA), rtol=1e-12)


def test_bad_noise_is_refused():
    with pytest.raises(ValueError, match="noise standard deviation"):
        crb.fisher_information(np.ones((1, 2, 3)), 0.0)
