"""A small Bloch model-based reconstruction problem (12×12, 40 TRs of IR-bSSFP, 2 coils, a
radial NUFFT) at a perturbed point, for the operator tests of solver/moba.py and
solver/subspace.py."""
import numpy as np

from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix
from blochmap.solver.coils import SobolevWeighting
from blochmap.solver.fourier import NUFFT
from blochmap.solver.moba import MapLayout, MobaProblem, RegularizationSettings, hermitian_part
from blochmap.solver.parameters import Param
from blochmap.solver.protocols import ir_bssfp
from blochmap.solver.pulses import PulseShape
from blochmap.solver.trajectory import radial_trajectory, tiny_golden_angles

N, N_TR, SPOKES, COILS = 12, 40, 4, 2


def small_problem(rng, estimate_b1=False, kind="l2"):
    sequence = ir_bssfp(4.5e-3, 2.25e-3, np.radians(45), N_TR, PulseShape("sinc", 0.9e-3))
    frame_of_tr = np.arange(N_TR) // SPOKES
    parameters = (Param.R1, Param.R2, Param.B1) if estimate_b1 else (Param.R1, Param.R2)
    setup = BlochSetup(sequence, binning_matrix(frame_of_tr, N_TR // SPOKES,
                                                sequence.receiver_phases()),
                       parameters=parameters, rtol=1e-10, atol=1e-12)
    angles = tiny_golden_angles(N_TR, 7).reshape(-1, SPOKES)
    trajectory = radial_trajectory(angles, 2 * N, N).reshape(N_TR // SPOKES, -1, 2)
    fourier = NUFFT(trajectory, (N_TR // SPOKES, COILS, N, N))
    support = np.zeros((N, N), bool)
    support[3:9, 2:10] = True
    maps = (Param.R1, Param.R2, Param.M0) + ((Param.B1,) if estimate_b1 else ())
    initial = {Param.R1: 1.0, Param.R2: 10.0, Param.M0: 2.0, Param.B1: 1.0}
    data = np.zeros(fourier.oshape, complex)
    problem = MobaProblem(BlochSignalModel(setup), fourier, data, support,
                          SobolevWeighting((COILS, N, N)), MapLayout(maps), initial,
                          RegularizationSettings(kind), fourier_scale=0.1)
    x = problem.initial_guess()
    x[: len(maps)] *= 1 + 0.2 * rng.standard_normal((len(maps), N, N))
    if estimate_b1:  # a smooth, real B1 perturbation (Sobolev coefficients)
        x[3] = hermitian_part(0.05 * (rng.standard_normal((N, N)) + 1j * rng.standard_normal((N, N))))
    x[len(maps):] = rng.standard_normal(x[len(maps):].shape) + 1j * rng.standard_normal(
        x[len(maps):].shape)
    return problem, rescaled(problem, x)


def rescaled(problem, x):
    """x after the scaling step of a Gauss–Newton step (linearize at x, balance the columns)."""
    _, derivative = problem.operator().linearize(x)
    return problem.rescale(x, derivative)[0]
