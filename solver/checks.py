"""Reusable numeric checks for operators: adjointness, derivatives, spectral norm.

Used by the tests of every operator (STYLE.md habit 5). Random inputs come from a passed-in
``numpy.random.Generator``; nothing here holds global state.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from blochmap.solver.operators import LinearOperator, NonlinearOperator


def random_complex(rng: np.random.Generator, shape: Sequence[int]) -> np.ndarray:
    """Complex standard-normal array of the given shape."""
    return rng.standard_normal(tuple(shape)) + 1j * rng.standard_normal(tuple(shape))


def adjoint_mismatch(op: LinearOperator, rng: np.random.Generator) -> float:
    """Relative dot-product test |<Ax, y> - <x, A^H y>| / (|Ax| |y|) for random complex x, y."""
    x = random_complex(rng, op.ishape)
    y = random_complex(rng, op.oshape)
    forward = op.apply(x)
    backward = op.adjoint(y)
    lhs = np.vdot(y, forward)
    rhs = np.vdot(backward, x)
    scale = np.linalg.norm(forward) * np.linalg.norm(y)
    return float(abs(lhs - rhs) / scale) if scale > 0 else float(abs(lhs - rhs))


def derivative_mismatch(
    op: NonlinearOperator, x0: np.ndarray, dx: np.ndarray, eps: float = 1e-6
) -> float:
    """Relative error of DF(x0) dx against central finite differences.

    (F(x0 + eps dx) - F(x0 - eps dx)) / (2 eps) has error O(eps²); the result is
    ‖fd - DF(x0) dx‖ / ‖DF(x0) dx‖.
    """
    finite_difference = (op.forward(x0 + eps * dx) - op.forward(x0 - eps * dx)) / (2 * eps)
    analytic = op.derivative(x0).apply(dx)
    norm = np.linalg.norm(analytic)
    error = np.linalg.norm(finite_difference - analytic)
    return float(error / norm) if norm > 0 else float(error)


def power_iteration(
    op: LinearOperator,
    x0_shape: Sequence[int],
    iterations: int,
    rng: np.random.Generator,
) -> float:
    """Largest eigenvalue of a Hermitian positive semi-definite operator (e.g. A.normal()).

    Plain power iteration from a random complex start; returns the Rayleigh quotient
    <x, N x> / <x, x> of the final iterate (a lower bound converging to ‖A‖²).
    """
    x = random_complex(rng, x0_shape)
    x /= np.linalg.norm(x)
    eigenvalue = 0.0
    for _ in range(iterations):
        y = op.apply(x)
        eigenvalue = float(np.real(np.vdot(x, y)))
        norm = np.linalg.norm(y)
        if norm == 0:
            return 0.0
        x = y / norm
    return eigenvalue
