"""The inner CG on the ranks' shares (workers/solve.py) without MPI: threads stand in for the
ranks and a barrier for the collective sum, so the split of the unknowns, the penalty rows and
the inner products run as under mpiexec (tests/workers/mpi_checks.py runs the MPI version)."""
import threading

import numpy as np
import pytest
from helpers.moba_problem import small_problem

from blochmap.solver.moba import HighFrequencyPenalty, PointwiseDerivative, high_frequency_weights
from blochmap.solver.optimize import conjugate_gradient_counted
from blochmap.solver.subspace import (SubspaceBlock, SubspaceNormal, box_shape,
                                      projected_derivative, subspace_kernels, support_box,
                                      temporal_basis)
from blochmap.workers.frames import coil_block_weighting
from blochmap.workers.partition import contiguous_blocks
from blochmap.workers.solve import CoilShare, share_rows


class ThreadSums:
    """``size`` ranks' collective sum in one process: rank r calls ``sum(values)``; the totals
    are added in rank order, as by workers/pool.py ``Pool.sum``."""

    def __init__(self, size: int):
        self.parts = [None] * size
        self.barrier = threading.Barrier(size)

    def rank(self, rank: int):
        sums = self

        class One:
            def sum(self, values):
                sums.parts[rank] = np.array(values, np.complex128)
                sums.barrier.wait()
                total = sums.parts[0].copy()
                for part in sums.parts[1:]:
                    total += part
                sums.barrier.wait()  # everyone has read the parts before the next round
                return total
        return One()


def _complex(rng, *shape):
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


@pytest.mark.parametrize("size, estimate_b1", [(2, False), (3, True)])
def test_shared_cg_equals_the_serial_cg(size, estimate_b1):
    """2 ranks (one coil each) and 3 ranks (one of them without a coil, more ranks than
    penalised rows), B1 as a smooth row, the edge-weighted penalty and the pixel
    preconditioner: the ranks' operator is the serial one (up to the float32 coil sums, 1e-8),
    their CG gives the serial CG's iteration count and solution (15 unconverged iterations
    amplify those sums to ~3e-4; tests/workers/mpi_checks.py compares against the CG around
    the same split operator, 1e-14), and every rank holds the same map rows."""
    rng = np.random.default_rng(7)
    problem, x = small_problem(rng, estimate_b1)
    _, derivative = problem.operator().linearize(x)
    x, derivative = problem.rescale(x, derivative)
    spectra = problem.fourier_normal.box_spectra
    basis = temporal_basis(derivative.signal, derivative.pointwise.products.frame_sensitivities(),
                           1e-3)
    serial = SubspaceNormal(derivative, basis, spectra)
    box = support_box(derivative.pointwise.support)
    pointwise = projected_derivative(derivative.pointwise, basis, box)
    kernels = subspace_kernels(basis, spectra(box_shape(box)))
    penalty = HighFrequencyPenalty((0, 1), np.sqrt(high_frequency_weights(problem.image_shape)),
                                   rng.uniform(0.5, 1.0, (2, *problem.image_shape)), 0.2)
    alpha, l2_mask = 0.05, problem.l2_mask
    problem.preconditioning = "pixel"
    preconditioner = problem.preconditioner(derivative, alpha)
    b = _complex(rng, *x.shape)
    expected, expected_done = conjugate_gradient_counted(
        lambda v: serial(v) + alpha * l2_mask * v + penalty(v), b, 15, 1e-12, preconditioner)

    n_maps = problem.layout.size
    blocks = contiguous_blocks(len(pointwise.coils), size)
    sums = ThreadSums(size)
    weighting = problem.coil_weighting
    results = [None] * size

    v = _complex(rng, *x.shape)
    applied = [None] * size
    expected_apply = serial(v) + alpha * l2_mask * v + penalty(v)

    def run(rank):
        block = blocks[rank]
        mine = PointwiseDerivative(pointwise.signal, pointwise.m0, pointwise.support,
                                   pointwise.coils[block], pointwise.products)
        share = CoilShare(SubspaceBlock(mine, kernels, problem.fourier_scale ** 2),
                          coil_block_weighting(block, problem.image_shape,
                                               (weighting.s, weighting.l)),
                          box, derivative.map_rows, penalty, alpha,
                          share_rows(l2_mask, n_maps, block), sums.rank(rank), rank, size)
        applied[rank] = share.apply(share_rows(v, n_maps, block))
        results[rank] = share.solve(share_rows(b, n_maps, block), 15, 1e-12, preconditioner)

    threads = [threading.Thread(target=run, args=(rank,)) for rank in range(size)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert [done for _, done in results] == [expected_done] * size
    assert any(block.stop == block.start for block in blocks) == (size > 2)
    for name, parts, reference, tolerance in (("A v", applied, expected_apply, 1e-7),
                                              ("solution", [r[0] for r in results], expected,
                                               2e-3)):
        whole = np.empty_like(reference)
        whole[:n_maps] = parts[0][:n_maps]
        for part, block in zip(parts, blocks):
            np.testing.assert_array_equal(part[:n_maps], parts[0][:n_maps])  # the same bits
            whole[n_maps + block.start: n_maps + block.stop] = part[n_maps:]
        error = np.linalg.norm(whole - reference) / np.linalg.norm(reference)
        assert error < tolerance, (name, error)
