"""Linear and nonlinear operator algebra (SigPy/mrpro style).

A :class:`LinearOperator` maps complex arrays of shape ``ishape`` to arrays of shape ``oshape``.
Operators compose with ``@`` (shape-checked), add and subtract when their shapes agree, scale
with ``*`` by scalars and have an adjoint ``.H`` whose algebra is closed:
``(A @ B).H == B.H @ A.H``, ``(A + B).H == A.H + B.H``, ``(a * A).H == conj(a) * A.H`` and
``A.H.H is A``. ``normal()`` returns ``A.H @ A``; subclasses may return a faster equivalent
(e.g. the Toeplitz embedding of the NUFFT normal operator).

A :class:`NonlinearOperator` has ``forward(x)`` and ``derivative(x0)``, the latter a
LinearOperator (the Jacobian at ``x0``). :class:`Chain` composes ``outer ∘ inner`` with the
chain rule D(F∘G)(x0) = DF(G(x0)) · DG(x0) (used for the model-based operator of the thesis,
chapter "Model-based Quantification", A = P F C B).

Stacking convention: :class:`VStack` concatenates the outputs of its blocks *flat* into one
1-D array (block ``i`` occupies ``offsets[i]:offsets[i+1]``); :class:`HStack` takes such a flat
1-D input and sums the block outputs; :class:`BlockDiagonal` is flat in and flat out. Use
:class:`Reshape` to get back to a structured shape. No operator mutates its input.
"""

from __future__ import annotations

import numbers
from typing import Sequence

import numpy as np

Shape = tuple[int, ...]


def _as_shape(shape: Sequence[int] | int) -> Shape:
    """Return ``shape`` as a tuple of non-negative ints."""
    if isinstance(shape, numbers.Integral):
        shape = (shape,)
    result = tuple(int(n) for n in shape)
    if any(n < 0 for n in result):
        raise ValueError(f"Shape {result} has a negative dimension.")
    return result


def _check_shape(array: np.ndarray, shape: Shape, operator: object, role: str) -> np.ndarray:
    """Return ``array`` as ndarray, raising ValueError unless its shape is ``shape``."""
    array = np.asarray(array)
    if array.shape != shape:
        raise ValueError(
            f"{type(operator).__name__} expects {role} of shape {shape}, got {array.shape}."
        )
    return array


class LinearOperator:
    """Linear map from arrays of shape ``ishape`` to arrays of shape ``oshape``.

    Subclasses implement ``_apply`` and ``_adjoint``; the public ``apply``/``adjoint`` check the
    shapes. ``__call__`` is ``apply``.
    """

    def __init__(self, ishape: Sequence[int] | int, oshape: Sequence[int] | int):
        self.ishape = _as_shape(ishape)
        self.oshape = _as_shape(oshape)

    # --- to implement -------------------------------------------------------------------
    def _apply(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _adjoint(self, y: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # --- public interface ---------------------------------------------------------------
    def apply(self, x: np.ndarray) -> np.ndarray:
        """Return A x for ``x`` of shape ``ishape``."""
        return self._apply(_check_shape(x, self.ishape, self, "input"))

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        """Return A^H y for ``y`` of shape ``oshape``."""
        return self._adjoint(_check_shape(y, self.oshape, self, "adjoint input"))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.apply(x)

    @property
    def H(self) -> LinearOperator:
        """Adjoint operator A^H (built once; ``A.H.H is A`` and ``A.H is A.H``)."""
        adjoint = self.__dict__.get("_adjoint_operator")
        if adjoint is None:
            adjoint = self._build_adjoint()
            adjoint.__dict__.setdefault("_adjoint_operator", self)
            self._adjoint_operator = adjoint
        return adjoint

    def _build_adjoint(self) -> LinearOperator:
        """Construct the adjoint operator (override for a structured adjoint)."""
        return Adjoint(self)

    def normal(self) -> LinearOperator:
        """Normal operator A^H A (subclasses may return a faster equivalent)."""
        return self.H @ self

    # --- algebra --------------------------------------------------------------------------
    def __matmul__(self, other):
        if isinstance(other, LinearOperator):
            return Compose([self, other])
        if isinstance(other, NonlinearOperator):
            return NotImplemented
        if isinstance(other, np.ndarray):
            return self.apply(other)
        return NotImplemented

    def __add__(self, other):
        if isinstance(other, LinearOperator):
            return Sum([self, other])
        return NotImplemented

    def __sub__(self, other):
        if isinstance(other, LinearOperator):
            return Sum([self, Scale(other, -1.0)])
        return NotImplemented

    def __neg__(self):
        return Scale(self, -1.0)

    def __mul__(self, scalar):
        if isinstance(scalar, numbers.Number):
            return Scale(self, scalar)
        return NotImplemented

    __rmul__ = __mul__

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.ishape} -> {self.oshape}>"


class Adjoint(LinearOperator):
    """Adjoint A^H of a linear operator (generic wrapper; ``Adjoint(A).H is A``)."""

    def __init__(self, operator: LinearOperator):
        super().__init__(operator.oshape, operator.ishape)
        self.operator = operator

    def _apply(self, x):
        return self.operator._adjoint(x)

    def _adjoint(self, y):
        return self.operator._apply(y)

    def _build_adjoint(self) -> LinearOperator:
        return self.operator


class Compose(LinearOperator):
    """Composition ``operators[0] @ operators[1] @ ...`` (applied right to left)."""

    def __init__(self, operators: Sequence[LinearOperator]):
        flat: list[LinearOperator] = []
        for operator in operators:
            flat.extend(operator.operators if isinstance(operator, Compose) else [operator])
        for outer, inner in zip(flat[:-1], flat[1:]):
            if outer.ishape != inner.oshape:
                raise ValueError(
                    f"Cannot compose {outer!r} with {inner!r}: input shape {outer.ishape} "
                    f"differs from output shape {inner.oshape}."
                )
        super().__init__(flat[-1].ishape, flat[0].oshape)
        self.operators = tuple(flat)

    def _apply(self, x):
        for operator in reversed(self.operators):
            x = operator._apply(x)
        return x

    def _adjoint(self, y):
        for operator in self.operators:
            y = operator._adjoint(y)
        return y

    def _build_adjoint(self) -> LinearOperator:
        return Compose([operator.H for operator in reversed(self.operators)])

    def normal(self) -> LinearOperator:
        """(O1 @ O2 @ … @ On)^H (…) as R.H @ O1.normal() @ R with R = O2 @ … @ On.

        Uses a fast normal of the outermost operator (e.g. the NUFFT's Toeplitz form) for
        composed SENSE-type operators such as ``NUFFT @ Diagonal(coils)``.
        """
        outer = self.operators[0]
        if len(self.operators) == 1:
            return outer.normal()
        rest = Compose(self.operators[1:])
        return rest.H @ outer.normal() @ rest

    def __eq__(self, other):
        return isinstance(other, Compose) and self.operators == other.operators

    __hash__ = LinearOperator.__hash__


class Sum(LinearOperator):
    """Sum of operators of equal input and output shapes."""

    def __init__(self, operators: Sequence[LinearOperator]):
        first = operators[0]
        for operator in operators[1:]:
            if (operator.ishape, operator.oshape) != (first.ishape, first.oshape):
                raise ValueError(
                    f"Cannot add {first!r} and {operator!r}: their shapes differ."
                )
        super().__init__(first.ishape, first.oshape)
        self.operators = tuple(operators)

    def _apply(self, x):
        return sum(operator._apply(x) for operator in self.operators)

    def _adjoint(self, y):
        return sum(operator._adjoint(y) for operator in self.operators)

    def _build_adjoint(self) -> LinearOperator:
        return Sum([operator.H for operator in self.operators])

    def __eq__(self, other):
        return isinstance(other, Sum) and self.operators == other.operators

    __hash__ = LinearOperator.__hash__


class Scale(LinearOperator):
    """Scalar multiple ``scalar * operator``; adjoint ``conj(scalar) * operator.H``."""

    def __init__(self, operator: LinearOperator, scalar: complex):
        super().__init__(operator.ishape, operator.oshape)
        self.operator = operator
        self.scalar = scalar

    def _apply(self, x):
        return self.scalar * self.operator._apply(x)

    def _adjoint(self, y):
        return np.conj(self.scalar) * self.operator._adjoint(y)

    def _build_adjoint(self) -> LinearOperator:
        return Scale(self.operator.H, np.conj(self.scalar))

    def __eq__(self, other):
        return (
            isinstance(other, Scale)
            and self.operator == other.operator
            and self.scalar == other.scalar
        )

    __hash__ = LinearOperator.__hash__


class Identity(LinearOperator):
    """Identity on arrays of shape ``shape`` (returns a copy)."""

    def __init__(self, shape: Sequence[int] | int):
        super().__init__(shape, shape)

    def _apply(self, x):
        return np.array(x, copy=True)

    _adjoint = _apply

    def _build_adjoint(self) -> LinearOperator:
        return self

    def normal(self) -> LinearOperator:
        return self


def _sum_to_shape(array: np.ndarray, shape: Shape) -> np.ndarray:
    """Sum ``array`` over the axes along which ``shape`` was broadcast (adjoint of broadcasting)."""
    extra = array.ndim - len(shape)
    array = array.sum(axis=tuple(range(extra))) if extra else array
    axes = tuple(i for i, n in enumerate(shape) if n == 1 and array.shape[i] != 1)
    return array.sum(axis=axes, keepdims=True) if axes else array


class Diagonal(LinearOperator):
    """Pointwise multiplication y = w · x with numpy broadcasting.

    ``oshape = broadcast(ishape, weights.shape)``; the adjoint multiplies by conj(w) and sums
    over broadcast axes. Example: coil expansion ``Diagonal(coils, (frames, 1, ny, nx))`` with
    ``coils`` of shape (coils, ny, nx) maps (frames, 1, ny, nx) -> (frames, coils, ny, nx).
    """

    def __init__(self, weights: np.ndarray, ishape: Sequence[int] | int | None = None):
        weights = np.array(weights, copy=True)
        weights.flags.writeable = False
        ishape = weights.shape if ishape is None else _as_shape(ishape)
        try:
            oshape = np.broadcast_shapes(ishape, weights.shape)
        except ValueError:
            raise ValueError(
                f"Diagonal weights of shape {weights.shape} do not broadcast with input {ishape}."
            ) from None
        super().__init__(ishape, oshape)
        self.weights = weights

    def _apply(self, x):
        return self.weights * x

    def _adjoint(self, y):
        return _sum_to_shape(np.conj(self.weights) * y, self.ishape)

    def _build_adjoint(self) -> LinearOperator:
        if self.ishape == self.oshape:
            return Diagonal(np.conj(self.weights), self.ishape)
        return Adjoint(self)

    def normal(self) -> LinearOperator:
        squared = np.abs(self.weights) ** 2
        return Diagonal(_sum_to_shape(np.broadcast_to(squared, self.oshape), self.ishape), self.ishape)


class Reshape(LinearOperator):
    """Reshape between ``ishape`` and ``oshape`` (same number of elements)."""

    def __init__(self, ishape: Sequence[int] | int, oshape: Sequence[int] | int):
        super().__init__(ishape, oshape)
        if np.prod(self.ishape) != np.prod(self.oshape):
            raise ValueError(f"Cannot reshape {self.ishape} into {self.oshape}.")

    def _apply(self, x):
        return np.reshape(x, self.oshape).copy()

    def _adjoint(self, y):
        return np.reshape(y, self.ishape).copy()

    def _build_adjoint(self) -> LinearOperator:
        return Reshape(self.oshape, self.ishape)


def _offsets(shapes: Sequence[Shape]) -> np.ndarray:
    """Start offsets (and total size as last entry) of flat-concatenated blocks."""
    return np.concatenate([[0], np.cumsum([int(np.prod(s)) for s in shapes])])


def _split(flat: np.ndarray, offsets: np.ndarray, shapes: Sequence[Shape]) -> list[np.ndarray]:
    """Split a flat vector into blocks of the given shapes."""
    return [flat[a:b].reshape(s) for a, b, s in zip(offsets[:-1], offsets[1:], shapes)]


def _concatenate(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate blocks flat into one 1-D array."""
    return np.concatenate([np.ravel(block) for block in blocks])


class VStack(LinearOperator):
    """Vertical stack [A; B; ...]: same input, outputs concatenated flat (1-D output)."""

    def __init__(self, operators: Sequence[LinearOperator]):
        operators = tuple(operators)
        if any(op.ishape != operators[0].ishape for op in operators):
            raise ValueError("VStack needs operators with the same input shape.")
        self.offsets = _offsets([op.oshape for op in operators])
        super().__init__(operators[0].ishape, (int(self.offsets[-1]),))
        self.operators = operators

    def _apply(self, x):
        return _concatenate([op._apply(x) for op in self.operators])

    def _adjoint(self, y):
        blocks = _split(y, self.offsets, [op.oshape for op in self.operators])
        return sum(op._adjoint(block) for op, block in zip(self.operators, blocks))

    def _build_adjoint(self) -> LinearOperator:
        return HStack([op.H for op in self.operators])


class HStack(LinearOperator):
    """Horizontal stack [A, B, ...]: flat-concatenated 1-D input, block outputs summed.

    Implemented as the adjoint of ``VStack([A.H, B.H, ...])``.
    """

    def __init__(self, operators: Sequence[LinearOperator]):
        operators = tuple(operators)
        if any(op.oshape != operators[0].oshape for op in operators):
            raise ValueError("HStack needs operators with the same output shape.")
        self._transposed = VStack([op.H for op in operators])
        super().__init__(self._transposed.oshape, self._transposed.ishape)
        self.operators = operators
        self.offsets = self._transposed.offsets

    def _apply(self, x):
        return self._transposed._adjoint(x)

    def _adjoint(self, y):
        return self._transposed._apply(y)

    def _build_adjoint(self) -> LinearOperator:
        return VStack([op.H for op in self.operators])


class BlockDiagonal(LinearOperator):
    """Block-diagonal diag(A, B, ...): flat-concatenated 1-D input and output."""

    def __init__(self, operators: Sequence[LinearOperator]):
        operators = tuple(operators)
        self.ioffsets = _offsets([op.ishape for op in operators])
        self.ooffsets = _offsets([op.oshape for op in operators])
        super().__init__((int(self.ioffsets[-1]),), (int(self.ooffsets[-1]),))
        self.operators = operators

    def _apply(self, x):
        blocks = _split(x, self.ioffsets, [op.ishape for op in self.operators])
        return _concatenate([op._apply(block) for op, block in zip(self.operators, blocks)])

    def _adjoint(self, y):
        blocks = _split(y, self.ooffsets, [op.oshape for op in self.operators])
        return _concatenate([op._adjoint(block) for op, block in zip(self.operators, blocks)])

    def _build_adjoint(self) -> LinearOperator:
        return BlockDiagonal([op.H for op in self.operators])

    def normal(self) -> LinearOperator:
        return BlockDiagonal([op.normal() for op in self.operators])


class NonlinearOperator:
    """Differentiable map F from arrays of shape ``ishape`` to ``oshape``.

    Subclasses implement ``forward(x)`` and ``derivative(x0)`` (a LinearOperator, the Jacobian
    DF(x0)). ``linearize(x0)`` returns both; override it when they share work (e.g. a Bloch
    simulation that yields signals and sensitivities in one pass).
    """

    def __init__(self, ishape: Sequence[int] | int, oshape: Sequence[int] | int):
        self.ishape = _as_shape(ishape)
        self.oshape = _as_shape(oshape)

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Return F(x)."""
        raise NotImplementedError

    def derivative(self, x0: np.ndarray) -> LinearOperator:
        """Return the Jacobian DF(x0) as a LinearOperator ``ishape -> oshape``."""
        raise NotImplementedError

    def linearize(self, x0: np.ndarray) -> tuple[np.ndarray, LinearOperator]:
        """Return ``(F(x0), DF(x0))``."""
        return self.forward(x0), self.derivative(x0)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.forward(x)

    def __matmul__(self, other):
        if isinstance(other, (NonlinearOperator, LinearOperator)):
            return Chain(self, other)
        return NotImplemented

    def __rmatmul__(self, other):
        if isinstance(other, LinearOperator):
            return Chain(other, self)
        return NotImplemented

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.ishape} -> {self.oshape}>"


def _linearize(operator, x0):
    """``(op(x0), D op(x0))`` for linear or nonlinear operators."""
    if isinstance(operator, LinearOperator):
        return operator.apply(x0), operator
    return operator.linearize(x0)


class Chain(NonlinearOperator):
    """Composition ``outer ∘ inner``; derivative by the chain rule DF(G(x0)) · DG(x0).

    Either side may be linear or nonlinear (``linear @ nonlinear`` builds a Chain).
    """

    def __init__(self, outer, inner):
        if outer.ishape != inner.oshape:
            raise ValueError(
                f"Cannot chain {outer!r} with {inner!r}: input shape {outer.ishape} "
                f"differs from output shape {inner.oshape}."
            )
        super().__init__(inner.ishape, outer.oshape)
        self.outer = outer
        self.inner = inner

    def forward(self, x):
        return self.outer(self.inner(_check_shape(x, self.ishape, self, "input")))

    def linearize(self, x0):
        x0 = _check_shape(x0, self.ishape, self, "input")
        inner_value, inner_derivative = _linearize(self.inner, x0)
        value, outer_derivative = _linearize(self.outer, inner_value)
        return value, outer_derivative @ inner_derivative

    def derivative(self, x0):
        return self.linearize(x0)[1]
