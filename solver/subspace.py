"""The Gauss–Newton normal operator JᴴJ in a temporal subspace: K × K Toeplitz kernels instead
of one per frame (issue #12).

JᴴJ = Σ_f D_fᴴ T_f D_f (solver/moba.py) applies the pointwise derivative D_f, the frame's
Toeplitz normal T_f (point-spread function S_f on the 2× grid) and D_fᴴ to every frame: 2·F·C
zero-padded FFTs per application.  Every frame dependence of D_f goes through the per-voxel
curves s_f(v) and ∂s_f(v)/∂p (the Bloch frame signals and sensitivities), and these curves are
smooth functions of the frame index: they lie, to a tolerance ε, in the span of K ≪ F basis
curves U (F × K, orthonormal columns).  With s ≈ U σ and ∂s/∂p ≈ U δ_p,

    D_f ≈ Σ_k U_fk D̃_k,   JᴴJ ≈ D̃ᴴ T̃ D̃,   T̃_kl = Σ_f conj(U_fk) U_fl T_f,

D̃ the pointwise derivative of the coefficients (σ, δ) and T̃ a K × K block of convolutions
with kernels Σ_f conj(U_fk) U_fl S_f: 2·K·C FFTs and K²·C pointwise products per application
(the temporal-subspace normal of low-rank model-based reconstruction, e.g. Tamir et al. 2017
"T2 shuffling"; here applied to the Gauss–Newton normal only).

Only the normal operator of the inner solver is approximated: the right-hand side Jᴴ(y − F(x))
and the residual use the exact J, so a Gauss–Newton fixed point is unchanged and ε only changes
the step, not where the iteration ends up.  U comes from the eigenvectors of the Gram matrix of
all curves (each voxel's curve per parameter normalised to one, so a weak voxel counts as much
as a bright one) and K is the smallest rank whose worst curve keeps a relative residual ≤ ε.
"""
from __future__ import annotations

import numpy as np

from blochmap.solver.bloch_model import FrameSensitivities
from blochmap.solver.fourier import BoxSpectra, SubspaceMixing, convolution_grid, subspace_convolve
from blochmap.solver.operators import LinearOperator

MAX_RANK_FRACTION = 0.5
"""A subspace of more than this fraction of the frames saves too little; the exact normal is used."""
MIN_RANK = 6
"""Fewest basis curves (at most half the frames).  At the uniform initial maps three curves
suffice and K grows to 6–7 as the maps differentiate; the cheap early steps keep six, so an
inner iteration costs about the same in every step and the ETA fitted to the first steps holds
(docs/reconstruction.md)."""


def temporal_basis(signal: np.ndarray, sensitivity: np.ndarray, tolerance: float,
                   minimum: int = 1) -> np.ndarray:
    """U (F, K): orthonormal basis of the frame curves s(v) (F, V) and ∂s(v)/∂p (P, F, V) in
    which every curve has a relative residual ≤ ``tolerance``, with at least ``minimum``
    curves (K ≤ F)."""
    curves = np.concatenate([signal[None], sensitivity]).transpose(1, 0, 2).reshape(
        signal.shape[0], -1)
    norms = np.linalg.norm(curves, axis=0)
    curves = curves[:, norms > 0] / norms[norms > 0]
    eigenvalues, vectors = np.linalg.eigh(curves @ curves.conj().T)
    vectors = vectors[:, ::-1]
    captured = np.cumsum(np.abs(vectors.conj().T @ curves) ** 2, axis=0)
    worst = 1.0 - captured.min(axis=1) if curves.size else np.zeros(len(vectors))
    rank = int(np.argmax(worst <= tolerance ** 2)) + 1 if np.any(worst <= tolerance ** 2) \
        else len(vectors)
    return vectors[:, :max(rank, min(minimum, len(vectors)))]


def subspace_kernels(basis: np.ndarray, spectrum: np.ndarray) -> np.ndarray:
    """T̃ as (K, K, W) complex64: Σ_f conj(U_fk) U_fl S_f for the real per-frame spectra
    ``spectrum`` (F, 1, 2ny, 2nx) of a :class:`~blochmap.solver.fourier.ToeplitzNormal`
    (W = 4·ny·nx) or those re-embedded for a support box (F, 1, L_y·L_x) by its
    :class:`~blochmap.solver.fourier.BoxSpectra` (W = L_y·L_x)."""
    n_frames, rank = basis.shape
    spectra = np.asarray(spectrum, float).reshape(n_frames, np.prod(spectrum.shape[1:], dtype=int))
    pairs = (np.conj(basis)[:, :, None] * basis[:, None, :]).reshape(n_frames, rank * rank)
    kernels = (pairs.real.T @ spectra) + 1j * (pairs.imag.T @ spectra)
    return np.ascontiguousarray(kernels.reshape(rank, rank, -1), np.complex64)


def support_box(support: np.ndarray) -> tuple[slice, slice]:
    """The bounding box (rows, columns) of the support (the whole image if it is empty)."""
    rows, columns = np.flatnonzero(support.any(axis=1)), np.flatnonzero(support.any(axis=0))
    if rows.size == 0:
        return slice(0, support.shape[0]), slice(0, support.shape[1])
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(columns[0]), int(columns[-1]) + 1)


def subspace_basis(derivative, tolerance: float) -> np.ndarray | None:
    """U of :func:`temporal_basis` for the curves of ``derivative`` (solver/moba.py
    ``_Derivative``), or None when it would hold more than :data:`MAX_RANK_FRACTION` of the
    frames (then the exact normal pays)."""
    pointwise = derivative.pointwise
    n_frames = pointwise.signal.shape[0]
    basis = temporal_basis(pointwise.signal, pointwise.products.frame_sensitivities(), tolerance,
                           min(MIN_RANK, int(MAX_RANK_FRACTION * n_frames)))
    return None if basis.shape[1] > MAX_RANK_FRACTION * n_frames else basis


def projected_derivative(pointwise, basis: np.ndarray, box: tuple):
    """D̃: the pointwise derivative ``pointwise`` (solver/moba.py ``PointwiseDerivative``) of
    the coefficients σ = Uᴴs and δ_p = Uᴴ∂s/∂p on the support's ``box`` (:func:`support_box`);
    in single precision, like the convolution it feeds."""
    coefficients = np.conj(basis).T
    sensitivity = np.einsum("kf,pfv->pkv", coefficients,
                            pointwise.products.frame_sensitivities())
    single = np.complex64  # the convolution is single precision anyway: halve the traffic
    return type(pointwise)((coefficients @ pointwise.signal).astype(single),
                           np.asarray(pointwise.m0, single), pointwise.support[box],
                           np.ascontiguousarray(pointwise.coils[(slice(None), *box)], single),
                           FrameSensitivities(sensitivity.astype(single)))


def box_shape(box: tuple) -> tuple:
    """(by, bx) of a box (two slices, :func:`support_box`)."""
    return tuple(part.stop - part.start for part in box)


class SubspaceBlock:
    """D̃ᴴ (c_F² T̃) D̃ over the coils of ``pointwise`` (a projected derivative on the support's
    box, all coils or one rank's block) with the kernels on the box's convolution grid
    (:func:`subspace_kernels` of the frames' :class:`~blochmap.solver.fourier.BoxSpectra`; MPI
    ranks sum their shares): pure numpy, no MPI."""

    def __init__(self, pointwise, kernels: np.ndarray, scale: float):
        self.pointwise, self.scale = pointwise, float(scale)
        # the mixing holds the kernels (one layout, not two) and their grid (the box's)
        self.mixing = SubspaceMixing(kernels, convolution_grid(pointwise.support.shape))

    def apply(self, direction, dm0, dcoils) -> tuple:
        """The pointwise direction (ODE directions (P, V), dM0 (V), coil images (C_b, by, bx)
        on the box) → (ODE gradients (P, V), M0 gradient (V), coil gradient (C_b, by, bx));
        the first two sum over this block's coils only (blocks' partials add up)."""
        if len(dcoils) == 0:  # more ranks than coils: nothing to add here
            return (np.zeros(direction.shape, complex), np.zeros(dm0.shape, complex),
                    np.zeros(dcoils.shape, complex))
        single = np.complex64
        images = self.pointwise.images(direction.astype(single), dm0.astype(single),
                                       dcoils.astype(single))
        convolved = subspace_convolve(images, self.mixing)
        convolved *= np.float32(self.scale)
        return self.pointwise.adjoint(convolved)

    def apply_coefficients(self, direction, dm0, coefficients, weighting, box) -> tuple:
        """:meth:`apply` from the coil coefficients ĉ (C_b, ny, nx) of this block's coils: the
        coil images W ĉ on ``box`` in, Wᴴ of the coil gradient out (``weighting`` W of these
        coils, solver/coils.py), so a rank applies the Sobolev weighting of its own coils."""
        gradients, m0_gradient, coil_gradient = self.apply(
            direction, dm0, weighting(coefficients)[(slice(None), *box)])
        return (gradients, m0_gradient,
                weighting.adjoint(embed(coil_gradient, box, coefficients.shape[1:])))


def embed(values: np.ndarray, box: tuple, shape) -> np.ndarray:
    """Coil images on the box → zero-filled full images (C, ny, nx)."""
    out = np.zeros((len(values), *shape), complex)
    out[(slice(None), *box)] = values
    return out


class SubspaceOperator(LinearOperator):
    """A JᴴJ in a temporal subspace (serial :class:`SubspaceNormal` or split over MPI ranks):
    its basis U (F, K)."""

    basis: np.ndarray

    @property
    def rank(self) -> int:
        """K, the number of basis curves."""
        return self.basis.shape[1]

    def _build_adjoint(self) -> LinearOperator:
        return self


class SubspaceNormal(SubspaceOperator):
    """JᴴJ ≈ D̃ᴴ (c_F² T̃) D̃ of ``derivative`` (solver/moba.py ``_Derivative``) in the basis
    ``basis`` (F, K) of :func:`temporal_basis`; ``spectra`` the per-frame Toeplitz spectra
    re-embedded per support box (a :class:`~blochmap.solver.fourier.BoxSpectra`, as the
    Toeplitz normal keeps it).  Works on the bounding box of the support."""

    def __init__(self, derivative, basis: np.ndarray, spectra: BoxSpectra):
        super().__init__(derivative.ishape, derivative.ishape)
        self.derivative, self.basis = derivative, basis
        self.box = support_box(derivative.pointwise.support)
        kernels = subspace_kernels(basis, spectra(box_shape(self.box)))
        self.block = SubspaceBlock(projected_derivative(derivative.pointwise, basis, self.box),
                                   kernels, derivative.operator.fourier_scale ** 2)

    def _apply(self, dx):
        d = self.derivative
        parts = self.block.apply_coefficients(*d.map_directions(dx), d.coil_rows(dx),
                                              d.operator.coil_weighting, self.box)
        return d.gather_maps(*parts)

    _adjoint = _apply


def subspace_normal(derivative, spectra: BoxSpectra, tolerance: float):
    """A :class:`SubspaceNormal` of ``derivative`` at ``tolerance``, or None when the subspace
    would be too large (:func:`subspace_basis`)."""
    basis = subspace_basis(derivative, tolerance)
    return None if basis is None else SubspaceNormal(derivative, basis, spectra)
