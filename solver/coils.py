"""Coil sensitivities: NLINV Sobolev parametrisation, SVD coil compression, normalisation.

Axis convention: coil maps are (..., coils, ny, nx) and k-space data (..., coils, n_samples),
matching solver.fourier (image (frames, coils, ny, nx) → data (frames, coils, n_samples)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from blochmap.solver import fft
from blochmap.solver.operators import LinearOperator, _as_shape

SOBOLEV_SCALE = 220.0
"""Default s of the Sobolev weight (1 + s‖k‖²)^(−l/2), k in cycles per pixel (BART's value)."""

SOBOLEV_ORDER = 16.0
"""Default l of the Sobolev weight (BART's nlinv uses 32, tuned for ≥128² grids; 16 keeps
a few cycles per FOV on small grids such as 24²)."""


def sobolev_weights(
    image_shape: Sequence[int], s: float = SOBOLEV_SCALE, l: float = SOBOLEV_ORDER
) -> np.ndarray:
    """w(k) = (1 + s‖k‖²)^(−l/2) on the centred grid of the last two axes, shape (ny, nx).

    k = (j − ⌊N/2⌋)/N in cycles per pixel, k ∈ [−0.5, 0.5) (BART's noir convention; k = 0 at
    index ⌊N/2⌋, also for odd N). Thesis eq. (coil_regularization_NLINV) / Uecker et al. 2008.
    """
    ny, nx = _as_shape(image_shape)[-2:]
    ky = np.fft.fftshift(np.fft.fftfreq(ny))
    kx = np.fft.fftshift(np.fft.fftfreq(nx))
    squared_norm = ky[:, None] ** 2 + kx[None, :] ** 2
    return (1.0 + s * squared_norm) ** (-l / 2.0)


class SobolevWeighting(LinearOperator):
    """W: ĉ ↦ c = F_u^H [w(k) · ĉ], the NLINV coil parametrisation (Uecker et al. 2008).

    ĉ are k-space coil coefficients (k = 0 at index ⌊N/2⌋ of the last two axes), c the coil
    maps, F_u the unitary centred DFT (fftshift ∘ fft2 ∘ ifftshift / √(ny·nx); for even N this is
    solver.fourier.CartesianFFT / √(ny·nx)), so ‖W‖ = max w = 1, and w the weights of
    :func:`sobolev_weights`. The penalty β‖ĉ‖² then equals the Sobolev norm of thesis
    eq. (coil_regularization_NLINV). Acts on (..., ny, nx), e.g. (coils, ny, nx); exact adjoint
    W^H = diag(w) F_u.
    """

    def __init__(
        self, image_shape: Sequence[int], s: float = SOBOLEV_SCALE, l: float = SOBOLEV_ORDER
    ):
        image_shape = _as_shape(image_shape)
        super().__init__(image_shape, image_shape)
        self.s = float(s)
        self.l = float(l)
        self.weights = sobolev_weights(image_shape, s, l)
        self.weights.flags.writeable = False
        ny, nx = image_shape[-2:]
        #: for even sizes the centring shifts are the checkerboard (−1)^(iy+ix) on both sides
        #: of the DFT (no copies by np.roll); None for odd sizes
        self._checker = None
        if ny % 2 == 0 and nx % 2 == 0:
            self._checker = (-1.0) ** np.add.outer(np.arange(ny), np.arange(nx))
            self._weighted_checker = self._checker * self.weights

    def _apply(self, x):
        if self._checker is not None:  # solver/fft.py: ducc0, faster than numpy's pocketfft
            weighted = self._weighted_checker * x
            return self._checker * fft.ifft2(weighted, "ortho", out=weighted)
        spectrum = np.fft.ifftshift(self.weights * x, axes=(-2, -1))
        return np.fft.fftshift(np.fft.ifft2(spectrum, norm="ortho"), axes=(-2, -1))

    def _adjoint(self, y):
        if self._checker is not None:
            checked = self._checker * y
            return self._weighted_checker * fft.fft2(checked, "ortho", out=checked)
        image = np.fft.ifftshift(y, axes=(-2, -1))
        return self.weights * np.fft.fftshift(np.fft.fft2(image, norm="ortho"), axes=(-2, -1))


@dataclass(frozen=True)
class CoilCompression:
    """Result of :func:`svd_coil_compression`."""

    data: np.ndarray
    """Compressed data, coil axis replaced by ``n_virtual`` virtual coils [same unit as input]."""
    matrix: np.ndarray
    """Compression matrix (n_virtual, n_coils): virtual = matrix @ physical along the coil axis."""
    energy_retained: float
    """Fraction of the total signal energy Σ|data|² kept by the virtual coils (0…1)."""


def svd_coil_compression(
    kspace: np.ndarray, n_virtual: int, coil_axis: int = -2
) -> CoilCompression:
    """Compress coils to ``n_virtual`` virtual coils by one global SVD (Zhang et al. 2013).

    All samples (every axis but ``coil_axis``) form the rows of X (samples × coils); with
    X = U Σ V^H the virtual coils are X V[:, :n], i.e. ``matrix = V[:, :n]^T`` (rows: dominant
    right singular vectors). Computed
    from the small Gram matrix X^H X. The input is not modified.
    """
    kspace = np.asarray(kspace)
    n_coils = kspace.shape[coil_axis]
    if not 1 <= n_virtual <= n_coils:
        raise ValueError(f"n_virtual must be between 1 and {n_coils}, got {n_virtual}.")
    samples = np.moveaxis(kspace, coil_axis, -1).reshape(-1, n_coils)
    gram = samples.conj().T @ samples
    eigenvalues, eigenvectors = np.linalg.eigh(gram)
    order = np.argsort(eigenvalues)[::-1]
    eigenvalues, eigenvectors = np.clip(eigenvalues[order], 0, None), eigenvectors[:, order]
    matrix = eigenvectors[:, :n_virtual].T
    total = eigenvalues.sum()
    energy = float(eigenvalues[:n_virtual].sum() / total) if total > 0 else 1.0
    return CoilCompression(apply_coil_matrix(matrix, kspace, coil_axis), matrix, energy)


def apply_coil_matrix(matrix: np.ndarray, data: np.ndarray, coil_axis: int = -2) -> np.ndarray:
    """Mix coils: out[..., v, ...] = Σ_c matrix[v, c] · data[..., c, ...] along ``coil_axis``."""
    moved = np.moveaxis(np.asarray(data), coil_axis, -1)
    return np.moveaxis(moved @ np.asarray(matrix).T, -1, coil_axis)


def root_sum_of_squares(coils: np.ndarray, coil_axis: int = -3) -> np.ndarray:
    """√(Σ_c |c|²) over ``coil_axis`` (default: coils (..., coils, ny, nx))."""
    return np.sqrt(np.sum(np.abs(coils) ** 2, axis=coil_axis))


def normalize_coils(coils: np.ndarray, coil_axis: int = -3) -> np.ndarray:
    """Coil maps scaled to root-sum-of-squares 1 per pixel (pixels with RSS 0 stay 0)."""
    rss = np.expand_dims(root_sum_of_squares(coils, coil_axis), coil_axis)
    return np.divide(coils, rss, out=np.zeros_like(coils, dtype=np.result_type(coils, float)),
                     where=rss > 0)
