"""IR-FLASH and FLASH (solver/protocols.py) against the analytic Look-Locker/FLASH recursion,
and the sequence-type vocabulary of raw-data protocols (named_sequence, ENCODED_RATES).

For hard pulses and ideal spoiling the longitudinal magnetisation just before pulse n obeys

    Mz_{n+1} = Mz_n·cos α·E1 + M0·(1 − E1),   E1 = exp(−TR/T1),

with Mz_0 = M0·(1 − 2·exp(−TI/T1)) after an ideal inversion and a delay TI (M0 for FLASH), and
the readout at TE after the pulse sees Mx + i·My = i·Mz_n·sin α·exp(−TE/T2) (a pulse of phase 0
about +x tips +z towards +y, docs/physics.md).
"""
import numpy as np
import pytest

from blochmap.solver import protocols
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import Inversion, Readout, RFPulse, SequenceError, Spoiler
from blochmap.solver.simulate import simulate

TR, TE, FLIP = 3e-3, 1.5e-3, np.radians(6.0)
HARD = PulseShape("hard", 0.0)


def recursion(t1, t2, n, ti=None):
    """Mx + i·My at the n readouts of (IR-)FLASH with hard pulses (module docstring)."""
    e1 = np.exp(-TR / t1)
    mz = 1.0 if ti is None else 1.0 - 2.0 * np.exp(-ti / t1)
    signal = np.empty(n, complex)
    for k in range(n):
        signal[k] = 1j * mz * np.sin(FLIP) * np.exp(-TE / t2)
        mz = mz * np.cos(FLIP) * e1 + (1 - e1)
    return signal


@pytest.mark.parametrize("ti", [0.0, 0.05])
def test_ir_flash_with_hard_pulses_is_the_look_locker_recursion(ti):
    t1, t2 = np.array([0.3, 0.82, 1.43]), np.array([0.04, 0.1, 0.23])
    sequence = protocols.ir_flash(TR, TE, FLIP, 400, HARD, inversion_time=ti)
    result = simulate(sequence, Tissue.from_times(t1, t2))
    expected = np.stack([recursion(a, b, 400, ti) for a, b in zip(t1, t2)])
    assert np.abs(result.signal - expected).max() < 1e-6 * np.abs(expected).max()


def test_flash_from_equilibrium_is_the_recursion():
    result = simulate(protocols.flash(TR, TE, FLIP, 300, HARD), Tissue.from_times([1.1], [0.07]))
    expected = recursion(1.1, 0.07, 300)
    assert np.abs(result.signal[0] - expected).max() < 1e-6 * np.abs(expected).max()


def test_ir_flash_timing_inversion_ti_pulse_readout_spoiler():
    """Inversion at 0, the first TR at TI, each TR: pulse (phase 0) on [0, Trf], readout at TE,
    spoiling at its end; receiver phases all 0."""
    pulse = PulseShape("sinc", 0.6e-3, 2.0)
    sequence = protocols.named_sequence("IR-FLASH", TR, TE, FLIP, 5, pulse, inversion_time=0.02)
    assert isinstance(sequence.blocks[0], Inversion)
    starts, t = [], 0.0
    for block in sequence.blocks:
        if isinstance(block, RFPulse):
            starts.append(t)
            assert block.phase == 0.0
        t += block.duration()
    np.testing.assert_allclose(starts, 0.02 + TR * np.arange(5), atol=1e-15)
    np.testing.assert_allclose(sequence.readout_times(), 0.02 + TE + TR * np.arange(5), atol=1e-15)
    kinds = [type(block) for block in sequence.blocks]
    assert kinds.count(Spoiler) == 6  # after the inversion (a no-op) and after every TR
    assert kinds[-1] is Spoiler and kinds.count(Readout) == 5
    assert np.all(sequence.receiver_phases() == 0.0)


@pytest.mark.parametrize("kind, builder", [("IR-bSSFP", "ir-bssfp"), ("bSSFP", "bssfp"),
                                           ("IR-FLASH", "ir-flash"), ("FLASH", "flash")])
def test_named_sequences(kind, builder):
    sequence = protocols.named_sequence(kind, 4.5e-3, 2.25e-3, np.radians(20), 10,
                                        PulseShape("sinc", 0.9e-3, 3.5))
    assert sequence.name == builder and sequence.n_readouts == 10


def test_only_what_the_sequence_encodes():
    assert protocols.ENCODED_RATES["IR-FLASH"] == (Param.R1,) == protocols.ENCODED_RATES["FLASH"]
    assert protocols.ENCODED_RATES["IR-bSSFP"] == (Param.R1, Param.R2) == protocols.ENCODED_RATES["bSSFP"]
    assert set(protocols.ENCODED_RATES) == set(protocols.SEQUENCE_TYPES)


def test_flash_takes_per_tr_flip_angles_and_refuses_unknown_types():
    angles = np.radians([5.0, 6.0, 7.0])
    sequence = protocols.flash(TR, TE, angles, 3, HARD)
    assert [b.flip_angle for b in sequence.blocks if isinstance(b, RFPulse)] == list(angles)
    with pytest.raises(SequenceError, match="flip angles for 4 TRs"):
        protocols.flash(TR, TE, angles, 4, HARD)
    with pytest.raises(SequenceError, match="unknown sequence type 'SE'"):
        protocols.named_sequence("SE", TR, TE, FLIP, 3, HARD)
