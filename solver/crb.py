"""Cramér–Rao bounds and identifiability: which tissue parameters does a sequence encode?

For one voxel with signal s(θ) ∈ C^n (n readouts, or n frames) and real parameters
θ = (T1, T2, M0[, B1]), complex Gaussian noise of standard deviation σ in the real and in the
imaginary part of every sample (so E|noise|² = 2σ²) gives the Fisher information

    F = (2/σ²) · Re(Jᴴ J),   J = ∂s/∂θ  (n × P),

and the Cramér–Rao bound of an unbiased estimator, std(θ̂_k) ≥ CRB_k = sqrt((F⁻¹)_kk)
(Kay, Fundamentals of Statistical Signal Processing I, sec. 3.7 and 15.7; applied to MR
sequences by Zhao et al., IEEE TMI 2019; BART's simu/crb.c). J comes from the simulated
sensitivities with respect to R1 = 1/T1 and R2 = 1/T2 by the chain rule,
∂s/∂T1 = −R1²·∂s/∂R1 and ∂s/∂T2 = −R2²·∂s/∂R2; ∂s/∂M0 and ∂s/∂B1 are used as they are.

Identifiability does not depend on σ or on the units of θ: stack the real and imaginary parts,
A = [Re J; Im J] (2n × P), divide every column by its norm d_k (the normalised Jacobian Â) and
take its singular values s_j and right singular vectors v_j. Then F = (2/σ²)·D Âᵀ Â D with
D = diag(d), so

    CRB_k = σ/(√2 d_k) · sqrt(Σ_j v_kj² / s_j²),

and the smallest singular value s_min ∈ [0, 1] says how nearly the columns are dependent:
1 for orthogonal sensitivities, 0 for a parameter combination that leaves the signal unchanged
(its direction δθ ∝ D⁻¹ v_min). It is the number docs/reconstruction.md compares protocols by
(IR-bSSFP with a constant flip angle and B1 estimated: ~1e-5 on frames, a null direction).

Frames: with a frame-averaging matrix B (each frame the mean of its readouts, as the
reconstruction's model uses, blochmap.solver.bloch_model.binning_matrix) the frame means carry
noise σ/‖B_f‖ (σ/√count), so the frame Jacobian is whitened to diag(1/‖B_f‖)·B·J.

Pure numpy; no I/O. Vectorised over voxels: arrays carry voxels first.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from blochmap.solver.parameters import Param, Tissue


class Estimated(IntEnum):
    """Positions of the real parameters θ of the Cramér–Rao bound (B1 last, optional)."""

    T1 = 0  #: longitudinal relaxation time [s]
    T2 = 1  #: transverse relaxation time [s]
    M0 = 2  #: equilibrium magnetisation [a.u.]
    B1 = 3  #: relative flip-angle scale [1]


#: Normalised singular values below this are treated as exactly zero (and so are sensitivity
#: columns this much smaller than the largest): the simulated signals and sensitivities are
#: accurate to about 1e-7 relative with shaped pulses (CVODE rtol 1e-8, 3e-8 from an exact
#: propagation: blochmap.solver.cvode), so a smaller value cannot be told from zero and a
#: bound along it would only measure integration error.
NUMERICAL_NULL = 1e-6

#: Squared components of a singular vector below this are round-off (orthogonal parameters).
ROUND_OFF = 1e-12

#: Below this smallest normalised singular value a direction counts as (nearly) not encoded:
#: in docs/reconstruction.md, B1 estimation was 17 % off at 6e-4 … 3e-3 and 3.4 % off at 0.04.
WEAKLY_ENCODED = 1e-3


@dataclass(frozen=True)
class CramerRao:
    """Bounds and identifiability of V voxels for P = 3 (B1 fixed) or 4 estimated parameters.

    Attributes
    ----------
    parameters : the estimated parameters, in column order (``Estimated`` members).
    values : (V, P) the true θ [s, s, a.u., 1].
    bounds : (V, P) CRB = sqrt(diag F⁻¹) in the unit of each parameter; inf where the parameter
        has a component along an exactly null direction (not encoded).
    smallest_singular_value : (V,) of the normalised Jacobian, in [0, 1] (σ-independent).
    weakest_direction : (V, P) the relative parameter change δθ_k/θ_k that changes the signal
        least (right singular vector of s_min mapped back to θ), scaled to max |·| = 1.
    """

    parameters: tuple
    values: np.ndarray
    bounds: np.ndarray
    smallest_singular_value: np.ndarray
    weakest_direction: np.ndarray

    @property
    def relative(self) -> np.ndarray:
        """(V, P) CRB_k / θ_k [1]."""
        return self.bounds / np.abs(self.values)

    def efficiency(self, sigma: float, duration: float) -> np.ndarray:
        """(V, P) θ_k / (CRB_k · (M0/σ) · √duration) [1/√s]: precision per unit single-readout
        SNR and per square-root second of scan time (independent of σ and M0; larger is better)."""
        snr = np.abs(self.values[:, self.parameters.index(Estimated.M0)]) / sigma
        with np.errstate(divide="ignore", invalid="ignore"):  # a scan of 0 s, a bound of 0
            return 1.0 / (self.relative * snr[:, None] * np.sqrt(duration))


def parameters_for(estimate_b1: bool) -> tuple:
    """The estimated parameters: (T1, T2, M0) and B1 when it is estimated."""
    return tuple(Estimated) if estimate_b1 else (Estimated.T1, Estimated.T2, Estimated.M0)


def parameter_values(tissue: Tissue, parameters: tuple) -> np.ndarray:
    """(V, P) θ of every voxel: T1 = 1/R1, T2 = 1/R2 [s], M0, B1."""
    columns = {Estimated.T1: 1.0 / tissue.r1, Estimated.T2: 1.0 / tissue.r2,
               Estimated.M0: tissue.m0, Estimated.B1: tissue.b1}
    return np.stack([columns[p] for p in parameters], axis=-1)


def time_jacobian(sensitivity: np.ndarray, tissue: Tissue, parameters: tuple) -> np.ndarray:
    """(V, n, P) ∂s/∂θ from the simulated sensitivities (4, V, n) in ``Param`` order.

    Chain rule: ∂s/∂T1 = −R1²·∂s/∂R1, ∂s/∂T2 = −R2²·∂s/∂R2; M0 and B1 unchanged.
    """
    columns = {Estimated.T1: -(tissue.r1 ** 2)[:, None] * sensitivity[Param.R1],
               Estimated.T2: -(tissue.r2 ** 2)[:, None] * sensitivity[Param.R2],
               Estimated.M0: sensitivity[Param.M0], Estimated.B1: sensitivity[Param.B1]}
    return np.stack([columns[p] for p in parameters], axis=-1)


def frame_jacobian(jacobian: np.ndarray, binning: np.ndarray) -> np.ndarray:
    """(V, F, P) whitened frame Jacobian diag(1/‖B_f‖)·B·J for a binning (F, n) whose frames
    use disjoint readouts, so that the frame noise is again σ per real and imaginary part."""
    row_norms = np.linalg.norm(binning, axis=1)
    if np.any(row_norms == 0):
        raise ValueError("every frame needs at least one readout")
    return np.einsum("fn,vnp->vfp", binning / row_norms[:, None], jacobian)


def fisher_information(jacobian: np.ndarray, sigma: float) -> np.ndarray:
    """(V, P, P) F = (2/σ²)·Re(Jᴴ J) for J (V, n, P) and noise σ per real/imaginary part."""
    _check_sigma(sigma)
    return (2.0 / sigma ** 2) * np.einsum("vnp,vnq->vpq", jacobian.conj(), jacobian).real


def normalised_jacobian(jacobian: np.ndarray, values: np.ndarray | None = None):
    """(Â (V, 2n, P), d (V, P)): [Re J; Im J] with unit columns and the column norms.

    A column that is zero (the signal does not depend on that parameter) stays zero, and so,
    given θ = ``values``, does one whose effect on the signal, ‖∂s/∂ln θ_k‖ = d_k·|θ_k|, is
    below ``NUMERICAL_NULL`` times the largest (round-off, e.g. T1 in an ideal CPMG train).
    """
    stacked = np.concatenate([jacobian.real, jacobian.imag], axis=1)
    norms = np.linalg.norm(stacked, axis=1)
    if values is not None:
        effect = norms * np.abs(values)
        norms = np.where(effect < NUMERICAL_NULL * effect.max(axis=1, keepdims=True), 0.0, norms)
    scale = np.divide(1.0, norms, out=np.zeros_like(norms), where=norms > 0)
    return stacked * scale[:, None, :], norms


def cramer_rao(jacobian: np.ndarray, values: np.ndarray, sigma: float,
               parameters: tuple) -> CramerRao:
    """Cramér–Rao bounds and identifiability from J (V, n, P) at θ = ``values`` (V, P).

    Uses the SVD of the normalised Jacobian (module docstring), so a singular Fisher matrix
    gives inf for the parameters along its null space and finite bounds for the others
    (pseudo-inverse), instead of failing.
    """
    _check_sigma(sigma)
    values = np.asarray(values, dtype=float)
    normalised, norms = normalised_jacobian(jacobian, values)
    _, singular, right = np.linalg.svd(normalised, full_matrices=False)  # right: (V, P, P) rows
    null = singular < NUMERICAL_NULL
    inverse_squares = np.divide(1.0, singular ** 2, out=np.zeros_like(singular), where=~null)
    components = right.transpose(0, 2, 1) ** 2  # (V, P parameters, P singular vectors)
    in_null = np.einsum("vkj,vj->vk", components, null.astype(float)) > ROUND_OFF
    variance_normalised = np.einsum("vkj,vj->vk", components, inverse_squares)
    with np.errstate(divide="ignore", invalid="ignore"):
        bounds = sigma / np.sqrt(2.0) * np.sqrt(variance_normalised) / norms
    bounds = np.where(in_null | (norms == 0), np.inf, bounds)
    return CramerRao(tuple(parameters), values, bounds, singular[:, -1],
                     _relative_direction(right[:, -1], norms, values))


def _relative_direction(vector: np.ndarray, norms: np.ndarray, values: np.ndarray) -> np.ndarray:
    """δθ_k/θ_k of the normalised direction ``vector`` (V, P): v_k/(d_k θ_k), max |·| = 1,
    sign such that the largest component is positive; a zero column (norm 0) dominates."""
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = vector / (norms * np.abs(values))
    huge = np.finfo(float).max
    relative = np.nan_to_num(relative, nan=0.0, posinf=huge, neginf=-huge)
    largest = np.take_along_axis(relative, np.abs(relative).argmax(axis=1)[:, None], axis=1)
    return relative / largest


def _check_sigma(sigma: float) -> None:
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"the noise standard deviation must be positive, got {sigma}")
