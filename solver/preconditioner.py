"""Pixel block-Jacobi preconditioner for the inner CG of model-based reconstruction.

The inner problem of a Gauss–Newton step is (JᴴJ + αQ + P)·dx = b.  Its worst conditioning is
local: at one pixel the maps R1, R2 and M0 enter the signal through frame curves that are
nearly parallel (the weak T1/T2/M0 combinations), and pixels differ by |M0|² and by the coils'
power.  Ignoring the point-spread function's side lobes, JᴴJ restricted to the map rows of one
pixel v is

    B_v = Σ_c |c_c(v)|² · Σ_f κ_f · d_f(v)ᴴ d_f(v),
    d_f(v) = (M0·∂s_f/∂p · s_p for p = R1, R2, …;  s_f · s_M0)   (s_p the column scales),

with κ_f = c_F²·‖F_f δ‖² the energy of frame f's sampling for a point (the zero lag of its
point-spread function).  The preconditioner is M = blockdiag(B_v + αQ + diag P, γ·I): per pixel
the P′ × P′ block of the untransformed map rows, plus α and the exact diagonal of the
high-frequency penalty μ·H W H (|g|² ⋆ w with g the filter's kernel); the coil coefficients and
a transformed B1 row keep CG's unpreconditioned metric relative to the maps, γ the median of
the blocks' mean diagonal on the support.  M is Hermitian positive definite for α > 0.
"""
from __future__ import annotations

import numpy as np

from blochmap.solver.parameters import Param


def point_energy(fourier, fourier_scale: float) -> np.ndarray:
    """κ_f = c_F²·‖F_f δ‖² per frame (F,) for a unit point at the image centre, averaged over
    coils (each coil sees the same sampling)."""
    shape = fourier.ishape
    delta = np.zeros(shape, complex)
    delta[..., shape[-2] // 2, shape[-1] // 2] = 1.0
    data = np.asarray(fourier(delta))
    energy = np.abs(data.reshape(shape[0], -1)) ** 2
    return fourier_scale ** 2 * energy.sum(axis=1) / shape[1]


def penalty_diagonal(filter_: np.ndarray, pixel_weights: np.ndarray) -> np.ndarray:
    """Diagonal of H·diag(w)·H for H the real, even high-pass filter ``filter_`` on the FFT grid:
    Σ_u |g(u − v)|²·w(u) = (|g|² ⋆ w)(v), per row of ``pixel_weights`` (rows, ny, nx)."""
    kernel = np.abs(np.fft.ifft2(filter_)) ** 2
    return np.fft.ifft2(np.fft.fft2(pixel_weights) * np.conj(np.fft.fft2(kernel))).real


class PixelPreconditioner:
    """z ↦ M⁻¹z (module docstring) for one Gauss–Newton step of a :class:`MobaProblem`."""

    def __init__(self, problem, derivative, alpha: float, energy: np.ndarray):
        layout, support = problem.layout, derivative.operator.support
        scales = derivative.operator.scales
        pointwise = derivative.pointwise
        self.rows = [layout.row(p) for p in layout.maps if p not in problem.transforms]
        directions = []
        sensitivities = None
        for row in self.rows:
            param = layout.maps[row]
            if param == Param.M0:
                directions.append(pointwise.signal * scales[row])
                continue
            if sensitivities is None:
                sensitivities = pointwise.products.frame_sensitivities()
            index = layout.ode_parameters.index(param)
            directions.append(pointwise.m0 * sensitivities[index] * scales[row])
        d = np.stack(directions)  # (P', F, V)
        coil_power = np.sum(np.abs(pointwise.coils[:, support]) ** 2, axis=0)
        blocks_support = np.einsum("f,afv,bfv->vab", energy, np.conj(d), d) * coil_power[:, None, None]
        n, shape = len(self.rows), support.shape
        blocks = np.zeros((shape[0] * shape[1], n, n), complex)
        blocks[support.reshape(-1)] = blocks_support
        mask = problem.l2_mask.reshape(-1)
        for i, row in enumerate(self.rows):
            blocks[:, i, i] += alpha * mask[row]
        for row, weights in problem.penalty_diagonal().items():
            if row in self.rows:
                i = self.rows.index(row)
                blocks[:, i, i] += weights.reshape(-1)
        self.inverse = np.linalg.inv(blocks)  # (pixels, P', P')
        mean_diagonal = np.einsum("vii->v", blocks_support).real / n
        self.gamma = float(np.median(mean_diagonal)) + alpha if mean_diagonal.size else 1.0
        self.shape = shape

    def __call__(self, z: np.ndarray) -> np.ndarray:
        out = z / self.gamma
        maps = z[self.rows].reshape(len(self.rows), -1)
        out[self.rows] = np.einsum("vab,bv->av", self.inverse, maps).reshape(
            len(self.rows), *self.shape)
        return out
