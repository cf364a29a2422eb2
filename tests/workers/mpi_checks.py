"""Checks of the distributed Bloch model, run under ``mpiexec -n N`` by tests/workers/test_mpi.py.

Rank 0 compares DistributedBlochModel with the serial BlochSignalModel (forward, J, Jᴴ, column
norms), runs the dot-product and finite-difference tests through it, and checks that a fixed
tile count gives bit-identical values for this rank count and for one rank.  It also compares
the frame-split FᴴF (workers/fourier.py) with the serial Toeplitz normal of a NUFFT and of a
weighted NUFFT (values, Hermitian dot-product test, same values on one rank), and the whole
frame-split JᴴJ (workers/frames.py) with the serial normal of a small MobaProblem.  It prints one
line ``MPI-CHECKS OK <figures>`` on success; any failed check raises (non-zero exit).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from blochmap.solver import checks, protocols
from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix
from blochmap.solver.fourier import NUFFT
from blochmap.solver.parameters import Param
from blochmap.solver.pulses import PulseShape
from blochmap.workers import bloch_world
from blochmap.workers.distributed import DistributedBlochModel
from blochmap.workers.fourier import distributed_normal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: run as a script
from helpers.pools import SingleRankPool  # noqa: E402

N_VOXELS = 23
N_TR = 40


def small_setup() -> BlochSetup:
    """IR-bSSFP, 40 TRs binned into 8 frames, R1/R2/B1 estimated.  CVODE at rtol 1e-9: the
    distributed tiles take other steps than the serial one, so the two agree to the
    integration tolerance (≈ 5e-6 at rtol 1e-7), which the 1e-6 checks below must exceed."""
    sequence = protocols.ir_bssfp(4.5e-3, 2.25e-3, np.radians(45.0), N_TR,
                                  PulseShape("sinc", 0.9e-3, 3.5, 0.46))
    binning = binning_matrix(np.arange(N_TR) // 5, 8, sequence.receiver_phases())
    return BlochSetup(sequence, binning, None, (Param.R1, Param.R2, Param.B1), 1e-9, 1e-11)


def tissue(rng):
    r1 = 1 / rng.uniform(0.3, 2.0, N_VOXELS)
    r2 = 1 / rng.uniform(0.04, 0.3, N_VOXELS)
    b1 = rng.uniform(0.8, 1.2, N_VOXELS)
    return r1, r2, b1


def evaluate(model, r1, r2, b1, direction, residual, weights) -> dict:
    """All four outputs of ``model`` at one point (plus the sensitivities' handle)."""
    signal, products = model.linearize(r1, r2, b1)
    return {"signal": signal, "jvp": products.jvp(direction), "vjp": products.vjp(residual),
            "norms": products.column_norms(weights)}, products


def relative(a, b) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def check(pool) -> dict:
    """Distributed vs serial, adjoint, derivative and tile-count reproducibility."""
    rng = np.random.default_rng(1)
    setup = small_setup()
    r1, r2, b1 = tissue(rng)
    n_params, n_frames = len(setup.parameters), setup.n_frames
    direction = rng.standard_normal((n_params, N_VOXELS)) + 1j * rng.standard_normal(
        (n_params, N_VOXELS))
    residual = rng.standard_normal((n_frames, N_VOXELS)) + 1j * rng.standard_normal(
        (n_frames, N_VOXELS))
    weights = rng.uniform(0.1, 2.0, N_VOXELS)
    serial, _ = evaluate(BlochSignalModel(setup), r1, r2, b1, direction, residual, weights)
    model = DistributedBlochModel(setup, pool)
    distributed, products = evaluate(model, r1, r2, b1, direction, residual, weights)
    figures = {f"serial_{k}": relative(distributed[k], serial[k]) for k in serial}
    assert max(figures.values()) < 1e-6, figures
    lhs = np.vdot(residual, products.jvp(direction))
    rhs = np.vdot(products.vjp(residual), direction)
    figures["adjoint"] = float(abs(lhs - rhs) / abs(lhs))
    assert figures["adjoint"] < 1e-12, figures
    figures["derivative"] = derivative_mismatch(model, r1, r2, b1, rng)
    assert figures["derivative"] < 1e-4, figures
    fixed, _ = evaluate(DistributedBlochModel(setup, pool, n_tiles=6), r1, r2, b1, direction,
                        residual, weights)
    alone, _ = evaluate(DistributedBlochModel(setup, SingleRankPool(), n_tiles=6), r1, r2, b1,
                        direction, residual, weights)
    figures["bit_identical"] = all(np.array_equal(fixed[k], alone[k]) for k in fixed)
    assert figures["bit_identical"], "6 tiles: values differ between 1 rank and this count"
    model.close()
    return figures


def radial_trajectory(n_frames: int, spokes: int, samples: int, size: int) -> np.ndarray:
    """Golden-angle radial spokes (n_frames, spokes·samples, 2) [cycles per FOV]."""
    angles = np.arange(n_frames * spokes) * np.pi * (np.sqrt(5) - 1) / 2
    radius = (np.arange(samples) - samples / 2) * size / samples
    points = radius[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
    return points.reshape(n_frames, spokes * samples, 2)


def check_normal(pool) -> dict:
    """Frame-split FᴴF vs the serial Toeplitz normal, Hermitian test, one rank vs this count."""
    from blochmap.solver.fourier import WeightedNUFFT

    rng = np.random.default_rng(2)
    n_frames, n_coils, size = 7, 3, 16
    trajectory = radial_trajectory(n_frames, 3, 2 * size, size)
    nufft = NUFFT(trajectory, (n_frames, n_coils, size, size))
    weights = rng.uniform(0.2, 1.0, trajectory.shape[:2])
    figures = {}
    for name, fourier in (("nufft", nufft), ("weighted", WeightedNUFFT(nufft, weights))):
        x, y = (rng.standard_normal(nufft.ishape) + 1j * rng.standard_normal(nufft.ishape)
                for _ in range(2))
        serial = fourier.normal()(x)
        normal = distributed_normal(fourier, pool)
        distributed = normal(x)
        figures[f"normal_{name}"] = relative(distributed, serial)
        figures[f"normal_{name}_identical"] = bool(np.array_equal(distributed, serial))
        assert figures[f"normal_{name}"] <= 1e-6, figures
        lhs, rhs = np.vdot(y, normal(x)), np.vdot(normal(y), x)
        figures[f"normal_{name}_hermitian"] = float(abs(lhs - rhs) / abs(lhs))
        assert figures[f"normal_{name}_hermitian"] < 1e-5, figures
        alone = distributed_normal(fourier, SingleRankPool())(x)
        assert np.array_equal(alone, distributed), f"{name}: FᴴF differs from one rank"
        split = normal.split_fourier(fourier)
        if name == "nufft":  # the per-step NUFFT by frames: the serial values, adjoint test
            data = rng.standard_normal(nufft.oshape) + 1j * rng.standard_normal(nufft.oshape)
            figures["split_nufft_forward"] = relative(split(x), nufft(x))
            figures["split_nufft_adjoint"] = relative(split.adjoint(data), nufft.adjoint(data))
            assert max(figures["split_nufft_forward"], figures["split_nufft_adjoint"]) < 1e-12
            figures["split_nufft_dot"] = checks.adjoint_mismatch(split, rng)
            assert figures["split_nufft_dot"] < 1e-10, figures
            assert split.normal() is normal
            split.close()
        else:
            assert split is fourier  # a weighted NUFFT keeps its own forward model
        normal.close()
    return figures


def jacobian_problem(bloch, nufft, fourier_normal=None, subspace_tolerance=0.0):
    """A small MobaProblem (R1, R2, M0, B1) on 23 support voxels of an 8×8 image."""
    from blochmap.solver.coils import SobolevWeighting
    from blochmap.solver.moba import DEFAULT_INITIAL, MapLayout, MobaProblem

    support = np.zeros((8, 8), bool)
    support.flat[np.arange(N_VOXELS) * 2 + 5] = True
    layout = MapLayout((Param.R1, Param.R2, Param.M0, Param.B1))
    return MobaProblem(bloch, nufft, np.zeros(nufft.oshape, complex), support,
                       SobolevWeighting((2, 8, 8)), layout, DEFAULT_INITIAL,
                       fourier_scale=0.7, fourier_normal=fourier_normal,
                       subspace_tolerance=subspace_tolerance)


def jacobian_at(problem, x):
    """J of a Gauss–Newton step at x: linearized, then in the balanced scaling."""
    _, derivative = problem.operator().linearize(x)
    return problem.rescale(x, derivative)[1]


def model_direction(problem, rng) -> np.ndarray:
    """A direction the model is differentiable along: real R1/R2 rows (the model takes their
    real part), real-map coefficients for B1, complex M0 and coils."""
    from blochmap.solver.moba import hermitian_part

    direction = 0.01 * (rng.standard_normal(problem.shape) + 1j * rng.standard_normal(
        problem.shape))
    for param in (Param.R1, Param.R2):
        direction[problem.layout.row(param)] = direction[problem.layout.row(param)].real
    b1 = problem.layout.row(Param.B1)
    direction[b1] = hermitian_part(direction[b1])
    return direction


def check_jacobian_normal(pool) -> dict:
    """Frame-split JᴴJ (workers/frames.py) vs the serial _Normal, Hermitian, one rank; the
    model (MobaOperator with the distributed Bloch model) against finite differences and its
    Jacobian against the dot-product test."""
    from blochmap.workers.frames import DistributedJacobianNormal

    rng = np.random.default_rng(3)
    setup = small_setup()
    nufft = NUFFT(radial_trajectory(setup.n_frames, 3, 16, 8), (setup.n_frames, 2, 8, 8))
    serial = jacobian_problem(BlochSignalModel(setup), nufft)
    x = serial.initial_guess()
    x[serial.layout.size:] = 0.1 * (rng.standard_normal(x[serial.layout.size:].shape) + 1j)
    x[: serial.layout.size] *= rng.uniform(0.8, 1.2, x[: serial.layout.size].shape)
    dx, dy = (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)
              for _ in range(2))
    figures, values = {}, {}
    reference = jacobian_at(serial, x).normal()(dx)
    for name, ranks in (("split", pool), ("split_alone", SingleRankPool())):
        problem = jacobian_problem(DistributedBlochModel(setup, ranks), nufft,
                                   distributed_normal(nufft, ranks))
        normal = jacobian_at(problem, x).normal()
        assert isinstance(normal, DistributedJacobianNormal), type(normal)
        values[name] = normal(dx)
        figures[f"jacobian_{name}"] = relative(values[name], reference)
        assert figures[f"jacobian_{name}"] <= 1e-6, figures
        lhs, rhs = np.vdot(dy, normal(dx)), np.vdot(normal(dy), dx)
        figures[f"jacobian_{name}_hermitian"] = float(abs(lhs - rhs) / abs(lhs))
        assert figures[f"jacobian_{name}_hermitian"] < 1e-5, figures
        # the real model over the ranks: J against central differences, J against Jᴴ
        operator = problem.operator()
        figures[f"model_{name}_derivative"] = checks.derivative_mismatch(
            operator, x, model_direction(problem, rng), eps=1e-4)
        assert figures[f"model_{name}_derivative"] < 1e-4, figures
        figures[f"model_{name}_adjoint"] = checks.adjoint_mismatch(operator.derivative(x), rng)
        assert figures[f"model_{name}_adjoint"] < 1e-10, figures
        figures.update(check_split_model(problem, nufft, x, rng, name))
        problem.bloch.close()
        problem.fourier_normal.close()
    figures["jacobian_ranks"] = relative(values["split"], values["split_alone"])
    return figures


def check_split_model(problem, nufft, x, rng, name) -> dict:
    """The model's forward and Jᴴ run by frames on the ranks (workers/fourier.py
    ``FrameSplitNUFFT.forward_pointwise``/``adjoint_pointwise``) against ``problem``'s, which
    forms all coil images on rank 0 (the same Bloch model, x and scaling), and the split
    Jacobian against the dot-product test."""
    split_nufft = problem.fourier_normal.split_fourier(nufft)
    split = jacobian_problem(problem.bloch, split_nufft, problem.fourier_normal)
    split.scales = problem.scales.copy()
    y = rng.standard_normal(nufft.oshape) + 1j * rng.standard_normal(nufft.oshape)
    value, derivative = split.operator().linearize(x)
    assert split_nufft.splits_frames_of(derivative.pointwise)
    adjoint = derivative.adjoint(y)
    figures = {f"model_{name}_split_dot": checks.adjoint_mismatch(derivative, rng)}
    # the sensitivities of one linearization at a time: the whole-image model's after
    whole_value, whole_derivative = problem.operator().linearize(x)
    figures[f"model_{name}_split_forward"] = relative(value, whole_value)
    figures[f"model_{name}_split_adjoint"] = relative(adjoint, whole_derivative.adjoint(y))
    assert figures[f"model_{name}_split_forward"] < 1e-14, figures
    assert figures[f"model_{name}_split_adjoint"] < 1e-13, figures
    assert figures[f"model_{name}_split_dot"] < 1e-10, figures
    split_nufft.close()
    return figures


def check_subspace_normal(pool) -> dict:
    """The temporal-subspace JᴴJ split by coils (workers/frames.py) vs the serial
    SubspaceNormal (same basis; kernels summed per frame block) and Hermitian, on the ranks
    of ``pool`` and on one rank."""
    from blochmap.solver.subspace import SubspaceNormal
    from blochmap.workers.frames import DistributedSubspaceNormal

    rng = np.random.default_rng(4)
    setup = small_setup()
    nufft = NUFFT(radial_trajectory(setup.n_frames, 3, 16, 8), (setup.n_frames, 2, 8, 8))
    serial = jacobian_problem(BlochSignalModel(setup), nufft, subspace_tolerance=0.05)
    x = serial.initial_guess()
    x[serial.layout.size:] = 0.1 * (rng.standard_normal(x[serial.layout.size:].shape) + 1j)
    dx, dy = (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)
              for _ in range(2))
    reference_normal = jacobian_at(serial, x).normal()
    assert isinstance(reference_normal, SubspaceNormal), type(reference_normal)
    reference = reference_normal(dx)
    figures = {"subspace_rank": reference_normal.rank}
    for name, ranks in (("coils", pool), ("coils_alone", SingleRankPool())):
        problem = jacobian_problem(DistributedBlochModel(setup, ranks), nufft,
                                   distributed_normal(nufft, ranks), subspace_tolerance=0.05)
        normal = jacobian_at(problem, x).normal()
        assert isinstance(normal, DistributedSubspaceNormal), type(normal)
        figures[f"subspace_{name}"] = relative(normal(dx), reference)
        assert figures[f"subspace_{name}"] <= 1e-5, figures
        lhs, rhs = np.vdot(dy, normal(dx)), np.vdot(normal(dy), dx)
        figures[f"subspace_{name}_hermitian"] = float(abs(lhs - rhs) / abs(lhs))
        assert figures[f"subspace_{name}_hermitian"] < 1e-5, figures
        figures.update(check_shared_solve(problem, normal, reference_normal, dx, name))
        problem.bloch.close()
        problem.fourier_normal.close()
    return figures


def check_shared_solve(problem, normal, reference_normal, b, name) -> dict:
    """The inner CG run by all ranks on their shares (workers/solve.py) against the serial CG
    loop around the same distributed operator (equal but for the order of the sums) and
    around the serial subspace normal, with the high-frequency penalty and the pixel
    preconditioner in play."""
    from blochmap.solver.moba import HighFrequencyPenalty, high_frequency_weights
    from blochmap.solver.optimize import conjugate_gradient_counted

    rng = np.random.default_rng(5)
    shape = problem.image_shape
    penalty = HighFrequencyPenalty((0, 1), np.sqrt(high_frequency_weights(shape)),
                                   rng.uniform(0.5, 1.0, (2, *shape)), 0.3)
    alpha, l2_mask = 0.02, problem.l2_mask
    problem.preconditioning = "pixel"
    preconditioner = problem.preconditioner(normal.derivative, alpha)
    figures = {}
    for label, operator in (("own", normal), ("serial", reference_normal)):
        reference, done = conjugate_gradient_counted(
            lambda v: operator(v) + alpha * l2_mask * v + penalty(v), b, 12, 1e-12,
            preconditioner)
        shared, shared_done = normal.solve(b, alpha, l2_mask, penalty, 12, 1e-12, preconditioner)
        assert shared_done == done == 12, (shared_done, done)
        figures[f"solve_{name}_{label}"] = relative(shared, reference)
        # "own": the same operator, sums in another order.  "serial": the two normals differ
        # by ~3e-8 (float32 kernels summed per coil share), which 12 CG iterations on this
        # ill-conditioned system amplify ~1e4 (a random relative 1e-8 perturbation of the
        # serial normal moves its CG result by 1e-5 to 1.5e-4; 2.6e-4 and 5e-5 seen on two
        # machines); every rank applying every penalty row is off by 7e-2 (checked).
        assert figures[f"solve_{name}_{label}"] <= (1e-9 if label == "own" else 2e-3), figures
    return figures


def derivative_mismatch(model, r1, r2, b1, rng) -> float:
    """Central finite difference of the signal along a real direction vs J·d."""
    direction = rng.standard_normal((3, N_VOXELS)) * np.array([[0.05], [1.0], [0.01]])
    step = 1e-3
    jvp = model.linearize(r1, r2, b1)[1].jvp(direction)
    plus = model.linearize(*(p + step * d for p, d in zip((r1, r2, b1), direction)))[0]
    minus = model.linearize(*(p - step * d for p, d in zip((r1, r2, b1), direction)))[0]
    return relative((plus - minus) / (2 * step), jvp)


def main() -> int:
    with bloch_world(timeout=20.0) as world:
        if world.is_worker:
            return world.serve()
        pool = world.pool if world.pool is not None else SingleRankPool()
        figures = {**check(pool), **check_normal(pool), **check_jacobian_normal(pool),
                   **check_subspace_normal(pool)}
        print("MPI-CHECKS OK", json.dumps({"ranks": world.size, **figures}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
