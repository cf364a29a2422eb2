"""Operator algebra: adjoints, composition rules, stacking, nonlinear chain rule."""

import numpy as np
import pytest

from blochmap.solver.checks import adjoint_mismatch, derivative_mismatch, power_iteration, random_complex
from blochmap.solver.operators import (
    Adjoint,
    BlockDiagonal,
    Chain,
    Compose,
    Diagonal,
    HStack,
    Identity,
    LinearOperator,
    NonlinearOperator,
    Reshape,
    Scale,
    Sum,
    VStack,
)

TOLERANCE = 1e-10


class Matrix(LinearOperator):
    """Dense matrix acting on flat vectors (test helper)."""

    def __init__(self, matrix, ishape=None, oshape=None):
        super().__init__(ishape or matrix.shape[1], oshape or matrix.shape[0])
        self.matrix = matrix

    def _apply(self, x):
        return (self.matrix @ x.ravel()).reshape(self.oshape)

    def _adjoint(self, y):
        return (self.matrix.conj().T @ y.ravel()).reshape(self.ishape)


class Square(NonlinearOperator):
    """F(x) = x², DF(x0) = diag(2 x0) (test helper)."""

    def __init__(self, shape):
        super().__init__(shape, shape)

    def forward(self, x):
        return x**2

    def derivative(self, x0):
        return Diagonal(2 * x0)


class Exponential(NonlinearOperator):
    """F(x) = exp(x), DF(x0) = diag(exp(x0)) (test helper)."""

    def __init__(self, shape):
        super().__init__(shape, shape)

    def forward(self, x):
        return np.exp(x)

    def derivative(self, x0):
        return Diagonal(np.exp(x0))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def matrix(rng, rows, columns, ishape=None, oshape=None):
    return Matrix(random_complex(rng, (rows, columns)), ishape, oshape)


def test_every_building_block_passes_the_adjoint_test(rng):
    a = matrix(rng, 5, 6, oshape=(5,))
    operators = [
        a,
        a.H,
        Identity((3, 4)),
        Diagonal(random_complex(rng, (3, 4))),
        Diagonal(random_complex(rng, (2, 3, 4)), (1, 3, 4)),
        Reshape((3, 4), (12,)),
        a @ matrix(rng, 6, 6),
        a + matrix(rng, 5, 6),
        a - matrix(rng, 5, 6),
        (2 - 1j) * a,
        VStack([a, matrix(rng, 3, 6)]),
        HStack([a, matrix(rng, 5, 2)]),
        BlockDiagonal([a, matrix(rng, 3, 2)]),
        a.normal(),
    ]
    for operator in operators:
        assert adjoint_mismatch(operator, rng) < TOLERANCE, operator
        assert adjoint_mismatch(operator.H, rng) < TOLERANCE, operator


def test_adjoint_of_composition_reverses_structurally(rng):
    a, b, c = matrix(rng, 4, 5), matrix(rng, 5, 3), matrix(rng, 3, 3)
    assert (a @ b).H == b.H @ a.H
    assert (a @ b @ c).H == c.H @ b.H @ a.H
    assert (a @ b).H.H == a @ b
    assert a.H.H is a
    assert isinstance(a.H, Adjoint)
    assert isinstance((a @ b).H, Compose)
    assert (a + a).H == a.H + a.H
    assert ((1j * a).H).scalar == -1j


def test_composition_and_sum_values(rng):
    a, b = matrix(rng, 4, 5), matrix(rng, 5, 3)
    x = random_complex(rng, (3,))
    np.testing.assert_allclose((a @ b)(x), a.matrix @ b.matrix @ x)
    np.testing.assert_allclose(b @ x, b.matrix @ x)
    c = matrix(rng, 4, 5)
    z = random_complex(rng, (5,))
    np.testing.assert_allclose((a - 2 * c)(z), (a.matrix - 2 * c.matrix) @ z)
    np.testing.assert_allclose((-a)(z), -a.matrix @ z)
    np.testing.assert_allclose(a.normal()(z), a.matrix.conj().T @ a.matrix @ z)


def test_shape_mismatches_raise_clear_errors(rng):
    a, b = matrix(rng, 4, 5), matrix(rng, 3, 3)
    with pytest.raises(ValueError, match="Cannot compose"):
        a @ b
    with pytest.raises(ValueError, match="Cannot add"):
        a + b
    with pytest.raises(ValueError, match="expects input of shape"):
        a(np.zeros(4))
    with pytest.raises(ValueError, match="expects adjoint input"):
        a.adjoint(np.zeros(5))
    with pytest.raises(ValueError, match="Cannot reshape"):
        Reshape((2, 3), (5,))
    with pytest.raises(ValueError, match="do not broadcast"):
        Diagonal(np.ones((3, 4)), (2, 4))


def test_diagonal_broadcasts_and_sums_in_adjoint(rng):
    coils = random_complex(rng, (3, 4, 5))
    expand = Diagonal(coils, (1, 4, 5))
    assert expand.oshape == (3, 4, 5)
    image = random_complex(rng, (1, 4, 5))
    np.testing.assert_allclose(expand(image), coils * image)
    data = random_complex(rng, (3, 4, 5))
    np.testing.assert_allclose(expand.H(data), np.sum(coils.conj() * data, 0, keepdims=True))
    np.testing.assert_allclose(expand.normal()(image), expand.H(expand(image)))


def test_operators_do_not_mutate_inputs(rng):
    weights = random_complex(rng, (3, 4))
    operators = [Identity((3, 4)), Diagonal(weights), Reshape((3, 4), (12,))]
    for operator in operators:
        x = random_complex(rng, (3, 4))
        kept = x.copy()
        out = operator(x)
        out[...] = 0
        np.testing.assert_array_equal(x, kept)
    assert not Diagonal(weights).weights.flags.writeable


def test_stacks_concatenate_flat(rng):
    a, b = matrix(rng, 4, 3), matrix(rng, 2, 3, oshape=(1, 2))
    x = random_complex(rng, (3,))
    stacked = VStack([a, b])
    assert stacked.oshape == (6,)
    np.testing.assert_allclose(stacked(x), np.concatenate([a(x), b(x).ravel()]))
    assert isinstance(stacked.H, HStack)
    block = BlockDiagonal([a, b])
    z = random_complex(rng, (6,))
    np.testing.assert_allclose(block(z), np.concatenate([a(z[:3]), b(z[3:]).ravel()]))


def test_power_iteration_finds_largest_eigenvalue(rng):
    a = matrix(rng, 8, 6)
    expected = np.linalg.norm(a.matrix, 2) ** 2
    estimate = power_iteration(a.normal(), a.ishape, 200, rng)
    assert estimate == pytest.approx(expected, rel=1e-6)


def test_chain_rule_for_nonlinear_and_linear_compositions(rng):
    shape = (3, 4)
    x0 = random_complex(rng, shape) * 0.3
    dx = random_complex(rng, shape)
    weights = Diagonal(random_complex(rng, shape))
    chains = [Square(shape) @ Exponential(shape), weights @ Square(shape), Square(shape) @ weights]
    for chain in chains:
        assert isinstance(chain, Chain)
        assert derivative_mismatch(chain, x0, dx, eps=1e-5) < 1e-8
    chain = chains[0]
    np.testing.assert_allclose(chain(x0), np.exp(2 * x0))
    value, derivative = chain.linearize(x0)
    np.testing.assert_allclose(value, np.exp(2 * x0))
    assert adjoint_mismatch(derivative, rng) < TOLERANCE


def test_chain_shape_mismatch_raises():
    with pytest.raises(ValueError, match="Cannot chain"):
        Square((2, 2)) @ Exponential((3,))


def test_scale_and_sum_classes(rng):
    a = matrix(rng, 3, 3)
    assert isinstance(2 * a, Scale)
    assert isinstance(a + a, Sum)
    assert isinstance(Identity(3).H, Identity)
