"""The pixel block-Jacobi preconditioner of the inner CG (solver/preconditioner.py).

Reference: the inner system's own operator A = JᴴJ + αQ + P (exact normal, subspace off),
probed column by column with unit vectors; its map-row blocks at one pixel are what the
preconditioner inverts (the NUFFT's point-spread function has the same zero lag everywhere,
so those blocks are exact, not approximations).
"""
import numpy as np
import pytest
from helpers.moba_problem import small_problem

from blochmap.solver.moba import RegularizationSettings
from blochmap.solver.preconditioner import penalty_diagonal

ALPHA = 0.05


def problem_at_a_point(estimate_b1=False):
    problem, x = small_problem(np.random.default_rng(3), estimate_b1=estimate_b1)
    problem.regularization = RegularizationSettings("l2", smoothing=0.3)
    problem._penalty_pixels = np.random.default_rng(4).uniform(0.2, 1.0,
                                                               problem._penalty_pixels.shape)
    problem.preconditioning = "pixel"
    _, derivative = problem.operator().linearize(x)
    return problem, derivative


def inner_operator(problem, derivative):
    normal = derivative.normal()
    return lambda v: normal(v) + ALPHA * problem.l2_mask * v + problem.penalty(v)


@pytest.mark.parametrize("estimate_b1", [False, True], ids=["R1-R2-M0", "with-B1"])
@pytest.mark.parametrize("pixel", [(5, 5), (3, 9), (0, 0)], ids=["inside", "edge", "outside"])
def test_blocks_are_the_inner_operators_pixel_blocks(pixel, estimate_b1):
    problem, derivative = problem_at_a_point(estimate_b1)
    preconditioner = problem.preconditioner(derivative, ALPHA)
    apply = inner_operator(problem, derivative)
    rows = preconditioner.rows
    exact = np.zeros((len(rows), len(rows)), complex)
    for j, row in enumerate(rows):
        unit = np.zeros(problem.shape, complex)
        unit[(row, *pixel)] = 1.0
        exact[:, j] = apply(unit)[(rows, *pixel)]
    flat = pixel[0] * problem.shape[2] + pixel[1]
    block = np.linalg.inv(preconditioner.inverse[flat])
    np.testing.assert_allclose(block, exact, rtol=1e-7, atol=1e-9 * np.abs(exact).max())


def test_it_is_hermitian_positive_definite_and_leaves_other_rows_scaled():
    problem, derivative = problem_at_a_point(estimate_b1=True)
    preconditioner = problem.preconditioner(derivative, ALPHA)
    rng = np.random.default_rng(9)
    a, b = (rng.standard_normal(problem.shape) + 1j * rng.standard_normal(problem.shape)
            for _ in range(2))
    lhs, rhs = np.vdot(a, preconditioner(b)), np.vdot(preconditioner(a), b)
    assert abs(lhs - rhs) <= 1e-12 * abs(lhs)
    assert np.vdot(a, preconditioner(a)).real > 0
    others = [row for row in range(problem.shape[0]) if row not in preconditioner.rows]
    assert others  # the B1 coefficients and the coils
    np.testing.assert_allclose(preconditioner(a)[others], a[others] / preconditioner.gamma)


def test_penalty_diagonal_is_the_penalty_operators_diagonal():
    rng = np.random.default_rng(2)
    filter_ = rng.uniform(0, 1, (6, 8))
    filter_ = (filter_ + np.roll(np.flip(filter_), 1, axis=(0, 1))) / 2  # real and even
    weights = rng.uniform(0.1, 1.0, (1, 6, 8))

    def high_pass(image):
        return np.fft.ifft2(np.fft.fft2(image) * filter_)

    diagonal = penalty_diagonal(filter_, weights)[0]
    for pixel in [(0, 0), (2, 5), (5, 7)]:
        unit = np.zeros((6, 8))
        unit[pixel] = 1.0
        assert np.isclose(high_pass(weights[0] * high_pass(unit))[pixel].real, diagonal[pixel])


def test_the_default_is_no_preconditioner():
    problem, x = small_problem(np.random.default_rng(3))
    _, derivative = problem.operator().linearize(x)
    assert problem.preconditioner(derivative, ALPHA) is None
