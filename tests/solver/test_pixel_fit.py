"""Thesis step 1 (sec. "Verification of the Optimization Algorithm"): the Bloch operator alone,
a pixel-wise fit in image space, on signals from an independent exact propagator
(tests/helpers/exact.py: rastered matrix exponentials), not from the engine."""
import numpy as np

from helpers import exact
from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix
from blochmap.solver.coils import SobolevWeighting
from blochmap.solver.moba import MapLayout, MobaProblem
from blochmap.solver.operators import Identity
from blochmap.solver.optimize import IrgnmSettings, irgnm
from blochmap.solver.parameters import Param
from blochmap.solver.protocols import ir_bssfp
from blochmap.solver.pulses import PulseShape

TR, TE, FLIP, N_TR, TRF = 4.5e-3, 2.25e-3, np.radians(45), 300, 0.9e-3
TISSUES = [(0.82, 0.054), (1.13, 0.131), (1.46, 0.226), (0.85, 0.16)]


def test_pixelwise_bloch_fit_recovers_t1_t2():
    shape = (2, 2)
    sequence = ir_bssfp(TR, TE, FLIP, N_TR, PulseShape("sinc", TRF, 3.5))
    phases = sequence.receiver_phases()
    envelope = exact.sinc_envelope(TRF, 3.5, 0.46)
    m0 = np.array([1.0, 0.7j, 1.3, 0.9 - 0.3j])
    frames = np.empty((N_TR, 1, *shape), complex)
    for index, (t1, t2) in enumerate(TISSUES):
        signal = exact.ir_bssfp(exact.Isochromat.from_times(t1, t2), TR, TE, FLIP, N_TR,
                                envelope, TRF, steps=400)
        frames[:, 0].reshape(N_TR, -1)[:, index] = m0[index] * signal * np.exp(-1j * phases)
    setup = BlochSetup(sequence, binning_matrix(np.arange(N_TR), N_TR, phases))
    initial = {Param.R1: 1.0, Param.R2: 10.0, Param.M0: 3.0}
    problem = MobaProblem(BlochSignalModel(setup), Identity(frames.shape), frames,
                          np.ones(shape, bool), SobolevWeighting((1, *shape)), MapLayout(),
                          initial)
    x, reports = irgnm(problem, problem.initial_guess(), IrgnmSettings(steps=14),
                       np.random.default_rng(0))
    maps = problem.physical_maps(x)
    t1 = 1 / maps[Param.R1].real.ravel()
    t2 = 1 / maps[Param.R2].real.ravel()
    truth = np.array(TISSUES)
    np.testing.assert_allclose(t1, truth[:, 0], rtol=0.01)
    np.testing.assert_allclose(t2, truth[:, 1], rtol=0.02)
    assert reports[-1].residual < 1e-2 * reports[0].residual
