"""Bloch model-based reconstruction problem: maps + coils → multi-coil k-space (thesis ch.
"Model-based Quantification", sec. "Chaining NLINV into Bloch Model Reconstruction").

Unknown x (complex, shape (n_maps + n_coils, ny, nx)): scaled parameter maps x̃_p = p/s_p
(layout :class:`MapLayout`, e.g. R1, R2, M0[, B1]) followed by Sobolev-weighted coil
coefficients ĉ_j with coils c_j = W ĉ_j (Uecker et al. 2008).  Forward model per frame f and
coil j, on the support voxels (zero elsewhere):

    y_fj = c_F · F_f( c_j · M0 · s_f(R1, R2, B1) )

with s_f the Bloch frame signal and c_F a constant normalising ‖F_fᴴF_f‖ to 1.  J = c_F·F∘D with
D the pointwise derivative (:class:`PointwiseDerivative`: the Bloch sensitivities plus the coil
terms, frame by frame); JᴴJ = Dᴴ(c_F²FᴴF)D with the Fourier operator's (Toeplitz) normal, or,
when that normal is split by frames over MPI ranks (a :class:`FrameSplitNormal`), the same
D, FᴴF, Dᴴ over each rank's frames (workers/frames.py).

Automatic scaling: before each Gauss–Newton step the columns of the Jacobian of the ODE
parameters are balanced against the M0 column, s_p = s_M0·‖∂m/∂M0‖/‖∂m/∂p‖ (norms over frames
and support voxels, weighted by |M0|²), so no dataset-specific ``pscale`` is needed.
"""
from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from blochmap.solver import fft
from blochmap.solver.bloch_model import BlochModel
from blochmap.solver.coils import SobolevWeighting, root_sum_of_squares
from blochmap.solver.fourier import ToeplitzNormal
from blochmap.solver.operators import LinearOperator, NonlinearOperator
from blochmap.solver.parameters import Param
from blochmap.solver.preconditioner import PixelPreconditioner, penalty_diagonal, point_energy
from blochmap.solver.proximal import joint_wavelet_shrink
from blochmap.solver.subspace import SubspaceOperator, subspace_normal

#: Physical bounds of the real parameters (R1, R2 in 1/s; B1 relative).
BOUNDS = {Param.R1: (1 / 20.0, 1 / 0.005), Param.R2: (1 / 20.0, 1 / 0.001),
          Param.B1: (0.1, 3.0)}
#: Initial values used when no better initial guess is given (T1 1 s, T2 0.1 s, B1 1).
DEFAULT_INITIAL = {Param.R1: 1.0, Param.R2: 10.0, Param.M0: 1.0, Param.B1: 1.0}
REGULARIZERS = ("l2", "wavelet")
WEAK_FRACTION = 1 / 3
"""The support refinement keeps a voxel below its threshold t, down to this fraction of t, where
the data's own gridded image shows signal there (above :data:`EVIDENCE_LEVEL`): weak tissue
(docs/reconstruction.md, "Support")."""
EVIDENCE_LEVEL = 0.15
"""Gridded magnitude (the larger of the two halves' images, each over its 99th percentile) above
which a weak voxel counts as signal: weak tubes 0.16–0.38 (10th–90th percentile), the blurred
edge and background voxels that a lower t keeps 0.02–0.13 (BART's tubes, independent 32² data;
the 32² multi-inversion phantom's empty background 0.05–0.21)."""
PRECONDITIONERS = ("none", "pixel")


@dataclass(frozen=True)
class MapLayout:
    """Which parameter maps are unknowns, in which order (M0 always, B1 optionally; R2 not for a
    sequence that does not encode it, e.g. FLASH, whose R2 stays fixed)."""

    maps: tuple = (Param.R1, Param.R2, Param.M0)

    def __post_init__(self) -> None:
        if Param.M0 not in self.maps or len(set(self.maps)) != len(self.maps):
            raise ValueError("the map layout needs M0 and no repeated parameter")

    @property
    def ode_parameters(self) -> tuple:
        """The parameters whose sensitivities the Bloch model integrates."""
        return tuple(p for p in self.maps if p != Param.M0)

    def row(self, param: Param) -> int:
        """Row of ``param`` in x."""
        return self.maps.index(param)

    @property
    def size(self) -> int:
        """Number of maps."""
        return len(self.maps)


@dataclass(frozen=True)
class RegularizationSettings:
    """Map regularization: "l2" (Tikhonov towards the initial maps) or joint "wavelet"."""

    kind: str = "l2"
    wavelet_weight: float = 1.0  #: λ = α_k · wavelet_weight
    wavelet: str = "db4"
    #: μ of the fixed high-frequency penalty μ/2 Σ_p ‖H x̃_p‖² on the pointwise maps (see
    #: :func:`high_frequency_weights`); 0 switches it off.
    smoothing: float = 0.0
    #: Edge-preserving form μ/2 Σ_p ‖W_p^½ H x̃_p‖²: at every Gauss–Newton step the pixel
    #: weights become W_p = 1/√(1 + |H g_p|²/δ_p²), g_p the 3×3 median of x̃_p and δ_p =
    #: edge_threshold × the median |x̃_p| on the support; 0 keeps W = 1 (quadratic).
    edge_threshold: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in REGULARIZERS:
            raise ValueError(f"unknown regularization {self.kind!r}; choose {REGULARIZERS}")
        if not self.wavelet_weight >= 0:
            raise ValueError("wavelet_weight must be >= 0")
        if not self.smoothing >= 0:
            raise ValueError("smoothing must be >= 0")
        if not self.edge_threshold >= 0:
            raise ValueError("edge_threshold must be >= 0")


def high_frequency_weights(shape) -> np.ndarray:
    """|H(k)|² = (|k|/k_max)^8 on the unshifted FFT grid, k_max = 1/2 cycle per pixel.

    Radial data sample the disc |k| ≤ k_max only, and sparsely towards its edge; the k-space
    corners (up to |k|²/k_max² = 2, weight 16), where a map's pixel-to-pixel checkerboard lives,
    are not measured at all.  The penalty leaves the well-sampled low frequencies free (weight
    < 0.004 below k_max/2) and damps what the data cannot determine, without pulling uniform
    regions towards any reference value.
    """
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.fftfreq(shape[1])[None, :]
    return ((kx ** 2 + ky ** 2) / 0.25) ** 4


def high_pass(maps: np.ndarray, filter_: np.ndarray) -> np.ndarray:
    """H applied to each map (..., ny, nx) for the real, even filter ``filter_`` on the FFT grid
    (so H = Hᴴ), by the FFTs of solver/fft.py."""
    spectrum = fft.fft2(maps, norm="ortho")
    spectrum *= filter_
    return fft.ifft2(spectrum, "ortho", out=spectrum)


@dataclass(frozen=True)
class HighFrequencyPenalty:
    """P: x ↦ μ Hᴴ W H x on the rows ``rows`` of x (zero elsewhere), the gradient of the
    high-frequency penalty μ/2 Σ_p ‖W_p^½ H x̃_p‖² (:func:`high_frequency_weights`; ``pixels``
    W per row, ``filter_`` √|H|²).  Plain data, so an MPI rank can apply its share of the rows
    (:meth:`rows_gradient`)."""

    rows: tuple
    filter_: np.ndarray
    pixels: np.ndarray
    smoothing: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros_like(x)
        out[list(self.rows)] = self.rows_gradient(x, range(len(self.rows)))
        return out

    def rows_gradient(self, x: np.ndarray, which) -> np.ndarray:
        """(P x)[rows[i]] for i in ``which`` from x (at least the map rows), (len(which), ny, nx)."""
        which = list(which)
        weighted = self.pixels[which] * high_pass(x[[self.rows[i] for i in which]], self.filter_)
        return self.smoothing * high_pass(weighted, self.filter_)


class PointwiseDerivative:
    """D and Dᴴ at one Gauss–Newton point over a range of frames (pure numpy, no MPI).

    ``signal`` (F, V) frame signals s_f of the support voxels, ``m0`` (V,), ``support`` (ny, nx)
    bool, ``coils`` (C, ny, nx) and ``products`` the Bloch sensitivities' pointwise products
    (``jvp`` (P, V) → (F, V), ``vjp`` (F, V) → (P, V): the
    :class:`~blochmap.solver.bloch_model.SensitivityProducts` of a Bloch model's linearization
    for all frames, or :class:`~blochmap.solver.bloch_model.FrameSensitivities` of a block).  With the
    image m_f = M0·s_f on the support:

        D(d, dM0, dc)_fj = (s_f·dM0 + M0·Σ_p ∂s_f/∂p·d_p)·c_j + m_f·dc_j
        Dᴴ(g) = (Σ_f conj(∂s_f/∂p)·conj(M0)·r_f,  Σ_f conj(s_f)·r_f,  Σ_f conj(m_f)·g_f),
        r_f = Σ_j conj(c_j)·g_fj on the support,

    the frame sums running over this object's frames only (a block's partial sums add up).
    """

    def __init__(self, signal, m0, support, coils, products):
        self.signal, self.m0, self.products = signal, m0, products
        self.support, self.coils = np.asarray(support, bool), coils
        #: flat indices of the support: faster than the boolean mask, which numpy turns into
        #: indices on every use
        self.pixels = np.flatnonzero(self.support)
        dtype = np.result_type(signal, m0, np.complex64)  # complex64 stays single
        self.image = np.zeros((signal.shape[0], *self.support.shape), dtype)
        self.image[:, self.support] = m0 * signal
        self._conjugates = None  # conj of coils, signal, M0: on the first Dᴴ

    def coil_images(self) -> np.ndarray:
        """The forward model's coil images M0·s_f·c_j (F, C, ny, nx) at this point."""
        return self.image[:, None] * self.coils[None]

    def images(self, direction, dm0, dcoils) -> np.ndarray:
        """D: ODE directions (P, V), dM0 (V) and coil images (C, ny, nx) → (F, C, ny, nx)."""
        n_frames = self.image.shape[0]
        dimage = np.zeros_like(self.image)
        dimage.reshape(n_frames, self.support.size)[:, self.pixels] = (
            self.signal * dm0 + self.m0 * self.products.jvp(direction))
        out = dimage[:, None] * self.coils[None]
        second = self.image[:, None] * dcoils[None]
        if np.result_type(out, second) != out.dtype:  # complex64 maps, complex128 dcoils
            return out + second
        out += second
        return out

    def adjoint(self, g: np.ndarray) -> tuple:
        """Dᴴ: coil images (F, C, ny, nx) → (ODE gradients (P, V), M0 gradient (V), coil
        gradient (C, ny, nx)).  One product buffer serves both coil sums, and the conjugates of
        the coils, signals and M0 are formed once; the image's is not kept (F × ny × nx of the
        whole image where D spans all frames: +350 MB per rank at 192²).  20–27 % faster on
        the subspace boxes of 32² and 192² images, the same values."""
        if self._conjugates is None:
            self._conjugates = tuple(np.conj(a) for a in (self.coils, self.signal, self.m0))
        coils, signal, m0 = self._conjugates
        product = coils[None] * g
        residual = product.sum(axis=1).reshape(len(g), self.support.size)[:, self.pixels]
        if np.result_type(self.image, g) == product.dtype:
            np.multiply(np.conj(self.image)[:, None], g, out=product)
        else:  # mixed precision: the promotion of the plain product
            product = np.conj(self.image)[:, None] * g
        coil_gradient = product.sum(axis=0)
        m0_gradient = np.sum(signal * residual, axis=0)
        return self.products.vjp(m0 * residual), m0_gradient, coil_gradient


class FrameSplitNormal(LinearOperator):
    """An FᴴF whose frames are spread over MPI ranks (what workers/fourier.py provides): it
    can build the whole Gauss–Newton normal JᴴJ over the same split of the frames."""

    @abstractmethod
    def jacobian_normal(self, derivative: "_Derivative") -> LinearOperator | None:
        """JᴴJ of ``derivative`` split by frames, or None when the split frames are not the
        Bloch frames (then JᴴJ is the serial :class:`_Normal` around this FᴴF)."""


class MobaProblem:
    """The IRGNM problem (see :mod:`blochmap.solver.optimize`) of Bloch model-based reconstruction."""

    def __init__(self, bloch: BlochModel, fourier: LinearOperator, data: np.ndarray, support: np.ndarray,
                 coil_weighting: LinearOperator, layout: MapLayout, initial: dict,
                 regularization: RegularizationSettings = RegularizationSettings(),
                 fixed_b1: np.ndarray | None = None, manual_scales: dict | None = None,
                 fourier_scale: float = 1.0, support_refinement: tuple | None = None,
                 fourier_normal: LinearOperator | None = None, subspace_tolerance: float = 0.0,
                 fixed_r2: np.ndarray | None = None, preconditioning: str = "none",
                 off_resonance: np.ndarray | None = None,
                 support_evidence: np.ndarray | None = None):
        self.bloch = bloch
        if preconditioning not in PRECONDITIONERS:
            raise ValueError(f"unknown preconditioner {preconditioning!r}; choose one of "
                             f"{PRECONDITIONERS}")
        #: CG preconditioner: "none" or "pixel" (solver/preconditioner.py)
        self.preconditioning = preconditioning
        self._point_energy = None
        #: ε of the temporal-subspace JᴴJ of the inner solver (solver/subspace.py); 0: exact
        self.subspace_tolerance = float(subspace_tolerance)
        self.fourier = fourier
        self.fourier_scale = float(fourier_scale)
        #: FᴴF used in every inner (CG or FISTA) iteration; a distributed version (a
        #: :class:`FrameSplitNormal`) may replace the Fourier operator's own (Toeplitz) normal.
        self.fourier_normal = fourier.normal() if fourier_normal is None else fourier_normal
        self.data = self.fourier_scale * np.asarray(data)
        self.support = np.asarray(support, bool)
        self.coil_weighting = coil_weighting
        self.layout = layout
        self.regularization = regularization
        self.n_coils = coil_weighting.ishape[0]
        self.image_shape = self.support.shape
        self.fixed_b1 = np.ones(self.image_shape) if fixed_b1 is None else fixed_b1
        #: off-resonance Δω [rad/s] per pixel (a measured B0 map, fixed); None: on resonance,
        #: which keeps the Bloch model's faster (y, z)-plane form (docs/physics.md)
        self.off_resonance = None if off_resonance is None else np.broadcast_to(
            np.asarray(off_resonance, float), self.image_shape)
        #: R2 [1/s] used when R2 is not an unknown of the layout (FLASH family)
        self.fixed_r2 = np.broadcast_to(DEFAULT_INITIAL[Param.R2] if fixed_r2 is None
                                        else np.asarray(fixed_r2, float), self.image_shape)
        self.manual_scales = dict(manual_scales or {})
        self.scales = np.array([self.manual_scales.get(p, 1.0) for p in layout.maps])
        self.shape = (layout.size + self.n_coils, *self.image_shape)
        self.initial = {p: np.broadcast_to(np.asarray(initial[p], complex), self.image_shape)
                        for p in layout.maps}
        #: maps represented through a linear transform: map = offset + s·T(x_row).  B1 is a
        #: smooth map, B1 = B1_fixed + s·W b̂ with the coils' Sobolev weighting W.
        self.transforms = {}
        self.offsets = {}
        if Param.B1 in layout.maps:
            self.transforms[Param.B1] = SobolevWeighting(self.image_shape)
            self.offsets[Param.B1] = self.fixed_b1
            self.initial[Param.B1] = np.zeros(self.image_shape, complex)
        self._physical_reference = self._stack_maps(self.initial)
        self.l2_mask = np.ones((self.shape[0], 1, 1))
        self._wavelet_rows = [self.layout.row(p) for p in layout.maps if p not in self.transforms]
        if regularization.kind == "wavelet":
            self.l2_mask[self._wavelet_rows] = 0.0
        self._penalty_rows = tuple(self.layout.row(p) for p in layout.ode_parameters
                                   if p not in self.transforms)
        self._penalty_filter = np.sqrt(high_frequency_weights(self.image_shape))
        #: pixel weights of the edge-preserving penalty per penalised row (1: quadratic)
        self._penalty_pixels = np.ones((len(self._penalty_rows), *self.image_shape))
        #: (Gauss–Newton step, threshold): at that step the support shrinks to the voxels whose
        #: coil-combined |M0| exceeds threshold × its 99th percentile (streaks and noise of the
        #: first gridded mask are dropped once coils and M0 are known), or a third of it where
        #: ``support_evidence`` shows signal (:data:`WEAK_FRACTION`)
        self.support_refinement = support_refinement
        #: the data's gridded image (ny, nx) over its 99th percentile, or None
        self.support_evidence = support_evidence
        self.derivative = None

    # -- unknowns ---------------------------------------------------------------------------
    def _stack_maps(self, maps: dict) -> np.ndarray:
        return np.stack([maps[p] for p in self.layout.maps]).astype(complex)

    def initial_guess(self) -> np.ndarray:
        """x_0: initial maps (scaled) and zero coils."""
        x = np.zeros(self.shape, complex)
        x[: self.layout.size] = self._physical_reference / self.scales[:, None, None]
        return x

    @property
    def reference(self) -> np.ndarray:
        """x_ref of the Tikhonov term in the current scaling."""
        x = np.zeros(self.shape, complex)
        x[: self.layout.size] = self._physical_reference / self.scales[:, None, None]
        return x

    def physical_maps(self, x: np.ndarray) -> dict:
        """Parameter maps in physical units (R1, R2 [1/s], M0, B1) from x (current scaling)."""
        return self.operator().physical_maps(x)

    def coils(self, x: np.ndarray) -> np.ndarray:
        """Coil maps c = W ĉ, shape (coils, ny, nx)."""
        return self.coil_weighting(x[self.layout.size:])

    def operator(self) -> "MobaOperator":
        """The forward map at the current scaling and support (a snapshot, pure)."""
        return MobaOperator(self, self.scales, self.support)

    # -- IRGNM interface --------------------------------------------------------------------
    def preconditioner(self, derivative: "_Derivative", alpha: float):
        """M⁻¹ of the pixel block-Jacobi preconditioner at this step, or None ("none")."""
        if self.preconditioning == "none":
            return None
        if self._point_energy is None:
            self._point_energy = point_energy(self.fourier, self.fourier_scale)
        return PixelPreconditioner(self, derivative, alpha, self._point_energy)

    @property
    def penalty_norm(self) -> float:
        """A bound of ‖μ Hᴴ W H‖ (added to the Lipschitz constant of FISTA)."""
        return float(self.regularization.smoothing * self._penalty_filter.max() ** 2
                     * self._penalty_pixels.max(initial=1.0))

    @property
    def penalty(self) -> "HighFrequencyPenalty | None":
        """x ↦ μ Hᴴ W H x on the R1/R2 rows (zero elsewhere), the gradient of the
        high-frequency penalty (W of the current Gauss–Newton step); None when it is switched
        off (μ = 0)."""
        if not self.regularization.smoothing:
            return None
        return HighFrequencyPenalty(self._penalty_rows, self._penalty_filter,
                                    self._penalty_pixels, self.regularization.smoothing)

    def penalty_diagonal(self) -> dict:
        """{row: diagonal image} of the penalty operator (μ Hᴴ W H on its rows; {} when off)."""
        if self.penalty is None:
            return {}
        diagonal = self.regularization.smoothing * penalty_diagonal(self._penalty_filter,
                                                                    self._penalty_pixels)
        return dict(zip(self._penalty_rows, diagonal))

    def _high_pass(self, maps: np.ndarray) -> np.ndarray:
        """H applied to each map (the filter is real and even, so H = Hᴴ)."""
        return high_pass(maps, self._penalty_filter)

    def _reweight_penalty(self, x: np.ndarray) -> None:
        """Pixel weights w = 1/√(1 + |H g_p|²/δ_p²) of the edge-preserving penalty at x, with g_p
        the 3×3 median of the map x̃_p (an isolated outlier is no edge and keeps w ≈ 1; a tube's
        rim is) and δ_p = edge_threshold × the median |x̃_p| on the support."""
        threshold = self.regularization.edge_threshold
        if not threshold or not self._penalty_rows:
            return
        rows = self._penalty_rows
        guide = np.stack([ndimage.median_filter(x[row].real, size=3) for row in rows])
        high = np.abs(self._high_pass(guide))
        levels = np.array([np.median(np.abs(x[row][self.support])) for row in rows])
        delta = threshold * np.maximum(levels, np.finfo(float).tiny)[:, None, None]
        self._penalty_pixels = 1.0 / np.sqrt(1.0 + (high / delta) ** 2)

    def refined_support(self, x: np.ndarray, threshold: float,
                        voxels: int | None = None) -> np.ndarray:
        """The support that :meth:`refine_support` would keep at x (the current one if the rule
        keeps no voxel).  With ``voxels``, at most that many of them (more only when the
        brightest values are tied beyond that count): those whose dilated image is brightest,
        i.e. the same rule at a higher threshold (a voxel survives the dilation of
        ``image > t`` exactly when the maximum of the image over its cross-shaped neighbourhood
        exceeds t; NaN counts as below every t), what the ETA costs a refinement on while the
        images are still sharpening (service/reconstruct.py ``Progress``)."""
        magnitude = np.abs(x[self.layout.row(Param.M0)]) * root_sum_of_squares(self.coils(x), 0)
        level = np.percentile(magnitude[self.support], 99)
        if self.support_evidence is not None:  # weak tissue the gridded image shows counts 3×
            magnitude = np.where(self.support_evidence > EVIDENCE_LEVEL,
                                 magnitude / WEAK_FRACTION, magnitude)
        keep = ndimage.binary_dilation(magnitude > threshold * level) & self.support
        if voxels is not None and 0 < voxels < np.count_nonzero(keep):
            cross = ndimage.generate_binary_structure(2, 1)  # binary_dilation's default
            spread = ndimage.maximum_filter(np.where(np.isnan(magnitude), -np.inf, magnitude),
                                            footprint=cross, mode="nearest")
            cut = np.sort(spread[keep])[::-1][voxels]
            brightest = keep & (spread > cut)
            keep = brightest if brightest.any() else keep & (spread >= cut)  # the top tied
        return keep if keep.any() else self.support

    def refine_support(self, x: np.ndarray, threshold: float) -> None:
        """Shrink the support to voxels with |M0|·rss(coils) > threshold × 99th percentile."""
        self.support = self.refined_support(x, threshold)

    def refine(self, x: np.ndarray, step: int) -> np.ndarray:
        """IRGNM step ``step`` begins: at the step of ``support_refinement`` the support shrinks
        (:meth:`refine_support`); x is returned unchanged."""
        if self.support_refinement and step == self.support_refinement[0]:
            self.refine_support(x, self.support_refinement[1])
        return x

    def support_forecast(self, x: np.ndarray, step: int,
                         voxels: int | None = None) -> tuple | None:
        """(step, support) of the refinement still to come after Gauss–Newton step ``step``
        began — the refinement's step and the support it would keep if it came at x (with
        ``voxels``: the level set of the same image that keeps at most that many,
        :meth:`refined_support`) — or None (none configured, or already done at the start of
        ``step`` or before): what the ETA needs to cost the steps after it
        (service/reconstruct.py)."""
        if not self.support_refinement or step >= self.support_refinement[0]:
            return None
        refine_step, threshold = self.support_refinement
        return refine_step, self.refined_support(x, threshold, voxels)

    def rescale(self, x: np.ndarray, derivative: "_Derivative") -> tuple:
        """Balance the Jacobian columns at the linearization ``derivative`` of x (module
        docstring): new scales s_p, x in the new scaling (the same physical maps) and the same
        Jacobian expressed in it (no new simulation); then the penalty weights at that x."""
        pointwise = derivative.pointwise
        new = self._balanced_scales(pointwise.m0, pointwise.signal, pointwise.products)
        x = x.copy()
        x[: self.layout.size] *= (self.scales / new)[:, None, None]
        self.scales = new
        self._reweight_penalty(x)
        #: the Jacobian of the current step (its normal tells the subspace rank for the log)
        self.derivative = _Derivative(self.operator(), pointwise)
        return x, self.derivative

    def _balanced_scales(self, m0: np.ndarray, signal: np.ndarray, products) -> np.ndarray:
        scales = self.scales.copy()
        m0_row = self.layout.row(Param.M0)
        m0_norm = np.linalg.norm(signal) * scales[m0_row]
        norms = products.column_norms(np.abs(m0) ** 2)
        for param, norm in zip(self.layout.ode_parameters, norms):
            if param in self.manual_scales or norm == 0:
                continue
            scales[self.layout.row(param)] = m0_norm / norm
        return scales

    def prox(self, z: np.ndarray, step: float, alpha: float) -> np.ndarray:
        """Wavelet shrinkage of the maps (if chosen), then bounds and realness."""
        z = z.copy()
        if self.regularization.kind == "wavelet":
            threshold = step * alpha * self.regularization.wavelet_weight
            rows = self._wavelet_rows
            z[rows] = joint_wavelet_shrink(z[rows], threshold, self.regularization.wavelet)
        for param in self.transforms:
            z[self.layout.row(param)] = hermitian_part(z[self.layout.row(param)])
        for param, (low, high) in BOUNDS.items():
            if param in self.layout.maps and param not in self.transforms:
                row = self.layout.row(param)
                z[row] = np.clip(z[row].real, low / self.scales[row], high / self.scales[row])
        return z


class MobaOperator(NonlinearOperator):
    """x ↦ c_F·F(c·M0·s(R1, R2, B1)) on the support (module docstring) for the scaling
    ``scales`` and ``support`` it was made with (copies: later changes of the problem do not
    reach it).  ``forward``, ``derivative`` and ``linearize`` are pure: each simulates at its x
    and keeps nothing, so :func:`blochmap.solver.checks.derivative_mismatch` tests the model
    itself.  ``problem`` supplies the fixed parts (layout, transforms, Bloch model, Fourier
    operator and its normal, coil weighting)."""

    def __init__(self, problem: MobaProblem, scales: np.ndarray, support: np.ndarray):
        super().__init__(problem.shape, problem.fourier.oshape)
        self.problem = problem
        self.scales = np.array(scales, float)
        self.support = np.array(support, bool)
        self.layout, self.transforms = problem.layout, problem.transforms
        self.bloch, self.fourier, self.fourier_scale = (problem.bloch, problem.fourier,
                                                        problem.fourier_scale)
        self.fourier_normal, self.coil_weighting = problem.fourier_normal, problem.coil_weighting
        self.subspace_tolerance = problem.subspace_tolerance

    def physical_maps(self, x: np.ndarray) -> dict:
        """Parameter maps in physical units (R1, R2 [1/s], M0, B1) from x."""
        p = self.problem
        maps = {q: x[self.layout.row(q)] * self.scales[self.layout.row(q)]
                for q in self.layout.maps}
        for param, transform in self.transforms.items():
            maps[param] = p.offsets[param] + transform(maps[param])
        if Param.B1 not in maps:
            maps[Param.B1] = p.fixed_b1
        if Param.R2 not in maps:
            maps[Param.R2] = p.fixed_r2
        return maps

    def linearize(self, x: np.ndarray) -> tuple:
        """(F(x), J(x)) from one Bloch simulation of the support voxels at x."""
        maps = self.physical_maps(x)
        voxels = self.support
        off_resonance = self.problem.off_resonance
        signal, products = self.bloch.linearize(
            np.real(maps[Param.R1][voxels]), np.real(maps[Param.R2][voxels]),
            np.real(maps[Param.B1][voxels]),
            None if off_resonance is None else off_resonance[voxels])
        pointwise = PointwiseDerivative(signal, maps[Param.M0][voxels], voxels,
                                        self.coil_weighting(x[self.layout.size:]), products)
        if _splits_frames(self.fourier, pointwise):  # the ranks form their frames' images
            value = self.fourier_scale * self.fourier.forward_pointwise(pointwise)
        else:
            value = self.fourier_scale * self.fourier(pointwise.coil_images())
        return value, _Derivative(self, pointwise)

    def forward(self, x: np.ndarray) -> np.ndarray:
        return self.linearize(x)[0]

    def derivative(self, x0: np.ndarray) -> LinearOperator:
        return self.linearize(x0)[1]


def _splits_frames(fourier, pointwise: PointwiseDerivative) -> bool:
    """Whether ``fourier`` runs the model's forward and Jᴴ by frames itself (a NUFFT spread
    over MPI ranks, workers/fourier.py ``FrameSplitNUFFT``, whose frames are the Bloch
    frames): then the coil images of all frames are never formed in one place."""
    return hasattr(fourier, "splits_frames_of") and fourier.splits_frames_of(pointwise)


def hermitian_part(coefficients: np.ndarray) -> np.ndarray:
    """Projection of centred k-space coefficients onto those of real images: (ĉ + conj ĉ(−k))/2."""
    flipped = np.flip(coefficients, axis=(-2, -1))
    for axis, n in ((-2, coefficients.shape[-2]), (-1, coefficients.shape[-1])):
        if n % 2 == 0:
            flipped = np.roll(flipped, 1, axis=axis)
    return (coefficients + np.conj(flipped)) / 2


@dataclass(frozen=True)
class MapRows:
    """The map rows of an unknown at one scaling and support: their pointwise directions (the
    scales s_p and the transforms, e.g. B1's smooth basis, applied; restricted to the support)
    and the adjoint, from pointwise gradients back to rows.  Plain data, so MPI ranks holding a
    share of the coils can form the directions of the replicated map rows themselves."""

    layout: MapLayout
    scales: np.ndarray
    support: np.ndarray
    transforms: dict

    def directions(self, maps: np.ndarray) -> tuple:
        """Map rows (n_maps, ny, nx) → (ODE directions (P, V), dM0 (V))."""
        layout, support = self.layout, self.support
        scaled = maps * self.scales[:, None, None]
        for param, transform in self.transforms.items():
            scaled[layout.row(param)] = transform(scaled[layout.row(param)])
        direction = np.stack([scaled[layout.row(q)][support] for q in layout.ode_parameters])
        return direction, scaled[layout.row(Param.M0)][support]

    def gather(self, gradients, m0_gradient) -> np.ndarray:
        """Adjoint of :meth:`directions`: (ODE gradients (P, V), M0 gradient (V)) → map rows."""
        layout, support = self.layout, self.support
        out = np.zeros((layout.size, *support.shape), complex)
        out[layout.row(Param.M0)][support] = m0_gradient
        for param, values in zip(layout.ode_parameters, gradients):
            out[layout.row(param)][support] = values
        for param, transform in self.transforms.items():
            out[layout.row(param)] = transform.adjoint(out[layout.row(param)])
        out *= self.scales[:, None, None]
        return out


class _Derivative(LinearOperator):
    """J = c_F·F∘D of ``operator`` (a :class:`MobaOperator`: its scaling and support) at one
    point; D (:class:`PointwiseDerivative`) maps the pointwise parts of (dmaps, dĉ) to coil
    images."""

    def __init__(self, operator: MobaOperator, pointwise: PointwiseDerivative):
        super().__init__(operator.ishape, operator.oshape)
        self.operator = operator
        self.pointwise = pointwise
        #: the map rows' part of D and Dᴴ (plain data: MPI ranks get a copy)
        self.map_rows = MapRows(operator.layout, operator.scales, operator.support,
                                dict(operator.transforms))
        self._fourier_normal = operator.fourier_normal
        self._normal = None

    @property
    def signal(self) -> np.ndarray:
        """Frame signals s_f (F, V) of the support voxels at this point."""
        return self.pointwise.signal

    def directions(self, dx: np.ndarray):
        """The pointwise parts of dx: ODE directions (P, V), dM0 (V) and coils W dĉ."""
        return (*self.map_directions(dx), self.operator.coil_weighting(self.coil_rows(dx)))

    def map_directions(self, dx: np.ndarray):
        """The maps' pointwise parts of dx: ODE directions (P, V) and dM0 (V)."""
        return self.map_rows.directions(dx[: self.operator.layout.size])

    def coil_rows(self, x: np.ndarray) -> np.ndarray:
        """The coil coefficients ĉ (C, ny, nx) of an unknown-shaped array."""
        return x[self.operator.layout.size:]

    def images(self, dx: np.ndarray) -> np.ndarray:
        """D dx: coil images (frames, coils, ny, nx)."""
        return self.pointwise.images(*self.directions(dx))

    def images_adjoint(self, g: np.ndarray) -> np.ndarray:
        """Dᴴ g for coil images g (frames, coils, ny, nx)."""
        return self.gather(*self.pointwise.adjoint(g))

    def gather(self, gradients, m0_gradient, coil_gradient) -> np.ndarray:
        """Dᴴ from its pointwise parts (adjoint of :meth:`directions`): ODE gradients (P, V),
        M0 gradient (V) and coil-image gradient (C, ny, nx) → (n_maps + n_coils, ny, nx)."""
        return self.gather_maps(gradients, m0_gradient,
                                self.operator.coil_weighting.adjoint(coil_gradient))

    def gather_maps(self, gradients, m0_gradient, coil_rows) -> np.ndarray:
        """:meth:`gather` with the coil rows already in coefficients (Wᴴ applied)."""
        out = np.empty(self.operator.ishape, complex)
        out[: self.operator.layout.size] = self.map_rows.gather(gradients, m0_gradient)
        out[self.operator.layout.size:] = coil_rows
        return out

    def _apply(self, dx):
        return self.operator.fourier_scale * self.operator.fourier(self.images(dx))

    def _adjoint(self, y):
        fourier, scale = self.operator.fourier, self.operator.fourier_scale
        if _splits_frames(fourier, self.pointwise):  # each rank's frames, partial sums back
            return self.gather(*fourier.adjoint_pointwise(y, self.pointwise, scale))
        return self.images_adjoint(scale * fourier.adjoint(y))

    def normal(self) -> LinearOperator:
        """JᴴJ: split over the ranks when the FᴴF in use is a :class:`FrameSplitNormal` that
        can split it; in a temporal subspace (solver/subspace.py) when the operator's
        ``subspace_tolerance`` is set, FᴴF is a Toeplitz normal of the Bloch frames and the
        subspace is small enough; else the exact :class:`_Normal`."""
        if self._normal is not None:
            return self._normal
        normal, fourier_normal = None, self._fourier_normal
        tolerance = self.operator.subspace_tolerance
        if isinstance(fourier_normal, FrameSplitNormal):
            normal = fourier_normal.jacobian_normal(self)
        elif (tolerance and isinstance(fourier_normal, ToeplitzNormal)
              and len(fourier_normal.spectrum32) == self.signal.shape[0]):
            normal = subspace_normal(self, fourier_normal.box_spectra, tolerance)
        self._normal = _Normal(self) if normal is None else normal
        return self._normal

    @property
    def subspace_rank(self) -> int | None:
        """K of the temporal-subspace JᴴJ once :meth:`normal` built one, else None."""
        return self._normal.rank if isinstance(self._normal, SubspaceOperator) else None


class _Normal(LinearOperator):
    """JᴴJ = Dᴴ (c_F² FᴴF) D with the Fourier operator's fast normal."""

    def __init__(self, derivative: _Derivative):
        super().__init__(derivative.ishape, derivative.ishape)
        self.derivative = derivative

    def _apply(self, dx):
        d = self.derivative
        images = d._fourier_normal(d.images(dx)) * d.operator.fourier_scale ** 2
        return d.images_adjoint(images)

    _adjoint = _apply

    def _build_adjoint(self) -> LinearOperator:
        return self
