"""Slice-profile averaging: isochromats with scaled flip angles, weighted mean, B1 chain rule."""
import numpy as np
import pytest

from blochmap.solver import protocols
from blochmap.solver.cvode import BlockIntegrator
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate
from blochmap.solver.slice_profile import SliceProfile

SINC = PulseShape("sinc", 1e-3, 3.5)
THICKNESS = 5e-3  #: nominal slice thickness [m]
TISSUE = Tissue.from_times([1.0, 0.7], [0.1, 0.05], [1.0, 0.6], [1.0, 0.85], [0.0, 25.0])
TIGHT = BlockIntegrator(rtol=1e-12, atol=1e-14)


def ir_bssfp(repetitions=30):
    return protocols.ir_bssfp(4.5e-3, 2.25e-3, np.radians(45.0), repetitions, SINC)


def explicit_average(sequence, tissue, profile, integrator=None):
    """Σ_i w_i · simulate(B1 → s_i·B1): separate simulations, B1 sensitivity × s_i (chain rule)."""
    signal, sensitivity = 0.0, 0.0
    for scale, weight in zip(profile.scales, profile.weights):
        result = simulate(sequence, tissue.with_b1(tissue.b1 * scale), integrator=integrator)
        chain = np.ones((len(Param), 1, 1))
        chain[Param.B1] = scale
        signal = signal + weight * result.signal
        sensitivity = sensitivity + weight * chain * result.sensitivity
    return signal, sensitivity


@pytest.mark.parametrize("hard", [True, False], ids=["hard-pulses", "sinc-pulses"])
def test_profile_average_equals_sum_of_separate_simulations(hard):
    """Hard pulses: closed-form propagators; sinc: CVODE at rtol 1e-12 (its systems differ)."""
    sequence = ir_bssfp().with_hard_pulses() if hard else ir_bssfp()
    integrator = None if hard else TIGHT
    profile = SliceProfile.from_pulse(SINC, 7, THICKNESS)
    averaged = simulate(sequence, TISSUE, profile=profile, integrator=integrator)
    signal, sensitivity = explicit_average(sequence, TISSUE, profile, integrator)
    assert np.max(np.abs(averaged.signal - signal)) < 1e-10
    assert np.max(np.abs(averaged.sensitivity - sensitivity)) < 1e-10


def test_profile_b1_sensitivity_matches_finite_differences():
    sequence = ir_bssfp()
    profile = SliceProfile.from_pulse(SINC, 5, THICKNESS)
    integrator = BlockIntegrator(rtol=1e-10, atol=1e-12)
    step = 1e-4 * TISSUE.b1
    plus, minus = (simulate(sequence, TISSUE.with_b1(TISSUE.b1 + sign * step), profile=profile,
                            integrator=integrator).signal for sign in (1.0, -1.0))
    finite = (plus - minus) / (2 * step[:, None])
    analytic = simulate(sequence, TISSUE, profile=profile, integrator=integrator).sensitivity
    for voxel in range(TISSUE.size):
        peak = np.max(np.abs(analytic[Param.B1, voxel]))
        assert np.max(np.abs(finite[voxel] - analytic[Param.B1, voxel])) / peak < 1e-4


def test_constant_factor_equals_scaled_b1():
    """k_ss: one isochromat with scale k_ss ≡ B1·k_ss; dS/dB1 picks up the factor k_ss."""
    k_ss = 0.83
    sequence = ir_bssfp()
    constant = simulate(sequence, TISSUE, profile=SliceProfile.constant(k_ss))
    scaled = simulate(sequence, TISSUE.with_b1(TISSUE.b1 * k_ss))
    assert np.max(np.abs(constant.signal - scaled.signal)) < 1e-12
    for param in (Param.R1, Param.R2, Param.M0):
        assert np.max(np.abs(constant.sensitivity[param] - scaled.sensitivity[param])) < 1e-12
    assert np.max(np.abs(constant.sensitivity[Param.B1]
                         - k_ss * scaled.sensitivity[Param.B1])) < 1e-12


def test_profile_from_pulse_is_symmetric_and_normalised():
    profile = SliceProfile.from_pulse(SINC, 8, THICKNESS)
    scales = np.array(profile.scales)
    assert profile.size == 8 and sum(profile.weights) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(scales, scales[::-1], rtol=0, atol=1e-12)
    assert np.all(scales <= 1.0 + 1e-12) and scales[0] < scales[3]
    assert SliceProfile.from_pulse(PulseShape("hard", 0.0), 8, THICKNESS).scales == (1.0,)


@pytest.mark.parametrize("build, message", [
    (lambda: SliceProfile.constant(0.0), "k_ss"),
    (lambda: SliceProfile.from_pulse(SINC, 0, THICKNESS), "isochromats"),
    (lambda: SliceProfile.from_pulse(SINC, 4, -1e-3), "thickness"),
    (lambda: SliceProfile((1.0, 0.5), (0.3, 0.3)), "weights"),
])
def test_invalid_profiles_are_rejected(build, message):
    with pytest.raises(ValueError, match=message):
        build()
