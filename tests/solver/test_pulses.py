"""RF pulse envelopes and the flip angle they reach (thesis sec. "Verification of RF-Pulse
Event-Block"): without relaxation, on resonance, every pulse rotates about one axis, so the
effective flip angle must equal the nominal one for every shape and duration."""
import numpy as np
import pytest
from helpers import exact
from scipy.integrate import quad

from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import Readout, RFPulse, Sequence, Spoiler
from blochmap.solver.simulate import simulate

FLIPS_DEG = [5.0, 30.0, 60.0, 89.0, 90.0, 91.0, 120.0, 150.0, 175.0]
DURATIONS = [0.2e-3, 0.5e-3, 1e-3, 2e-3, 4e-3]
NO_RELAXATION = Tissue.from_times(1e6, 1e6)  #: T1 = T2 = 1e6 s


def effective_flip_angles(pulse: PulseShape, flip: float, tissue: Tissue) -> np.ndarray:
    """α_eff [rad] per voxel from Mxy (first readout) and Mz (spoil, hard 90°, second readout).

    The hard 90° is scaled by B1 too, so the second readout is i·sin(B1·90°)·Mz.
    """
    sequence = Sequence((RFPulse(flip, 0.0, pulse), Readout(), Spoiler(),
                         RFPulse(np.pi / 2, 0.0, PulseShape("hard", 0.0)), Readout()))
    signal = simulate(sequence, tissue).signal
    mz = signal[:, 1].imag / np.sin(np.pi / 2 * tissue.b1)
    return np.arctan2(np.abs(signal[:, 0]), mz)


@pytest.mark.parametrize("kind", ["hard", "sinc"])
@pytest.mark.parametrize("duration", DURATIONS)
def test_flip_angle_reached(kind, duration):
    pulse = PulseShape(kind, duration)
    errors = [np.degrees(effective_flip_angles(pulse, np.radians(flip), NO_RELAXATION)[0]) - flip
              for flip in FLIPS_DEG]
    assert np.max(np.abs(errors)) < 0.01


def test_flip_angle_scales_with_b1():
    b1 = np.array([0.5, 0.8, 1.0, 1.3, 1.9])
    tissue = Tissue.from_times(1e6, 1e6, b1=b1)
    reached = effective_flip_angles(PulseShape("sinc", 1e-3), np.radians(80.0), tissue)
    assert np.max(np.abs(np.degrees(reached) - 80.0 * b1)) < 0.01


@pytest.mark.parametrize("bwtp, window", [(3.5, 0.46), (2.0, 0.46), (6.0, 0.0), (4.0, 0.3)])
def test_sinc_envelope_matches_definition_and_area(bwtp, window):
    pulse = PulseShape("sinc", 2e-3, bwtp, window)
    reference = exact.sinc_envelope(pulse.duration, bwtp, window)
    t = np.linspace(0.0, pulse.duration, 257)
    assert np.max(np.abs(pulse.envelope(t) - reference(t))) < 1e-14
    area, _ = quad(reference, 0.0, pulse.duration, limit=500, epsabs=0.0, epsrel=1e-13)
    assert abs(pulse.area - area) / area < 1e-10
    scalar = [pulse.amplitude_at(time, 1.0) for time in t]  # the integrator's fast path
    assert np.max(np.abs(np.array(scalar) - pulse.amplitude(t, 1.0))) < 1e-9 * pulse.amplitude(
        pulse.duration / 2, 1.0)
    assert pulse.envelope(-1e-9) == 0.0 and pulse.envelope(pulse.duration + 1e-9) == 0.0


def test_hard_pulse_is_rectangular():
    pulse = PulseShape("hard", 1e-3)
    assert pulse.area == pytest.approx(1e-3, rel=1e-15)
    assert pulse.amplitude_at(0.5e-3, np.pi) == pytest.approx(np.pi / 1e-3, rel=1e-15)
    assert pulse.bandwidth == pytest.approx(1e3)
    assert PulseShape("hard", 0.0).instantaneous


def test_small_tip_profile_is_one_at_centre_and_falls_off():
    pulse = PulseShape("sinc", 1e-3, 4.0)
    profile = pulse.frequency_profile(np.array([0.0, 0.25, 2.0]) * pulse.bandwidth)
    assert profile[0] == pytest.approx(1.0, abs=1e-12)
    assert profile[1] > 0.9 and profile[2] < 0.05
    assert pulse.bandwidth == pytest.approx(4.0 / 1e-3)


@pytest.mark.parametrize("arguments, message", [
    (("gauss", 1e-3), "unknown pulse shape"),
    (("hard", -1e-3), "duration"),
    (("sinc", 0.0), "positive duration"),
    (("sinc", 1e-3, 0.0), "bwtp"),
    (("sinc", 1e-3, 3.5, 1.0), "window"),
])
def test_invalid_pulse_shapes_are_rejected(arguments, message):
    with pytest.raises(ValueError, match=message):
        PulseShape(*arguments)
