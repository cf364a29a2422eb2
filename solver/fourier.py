"""Fourier operators: centred Cartesian FFT with sampling mask, NUFFT (finufft), Toeplitz normal.

Convention (fixed by the project; docs/operators.md): images are ``img[..., iy, ix]`` with pixel
centres x = (ix − N/2)·FOV/N, y = (iy − N/2)·FOV/N. With pixel coordinates x̃ = ix − N/2 and
k in cycles per FOV the forward model is the *unnormalised* sum

    s(k) = Σ_x̃ m(x̃) · exp(−2πi (kx·x̃ / Nx + ky·ỹ / Ny)),

(thesis eq. "discrete_fourier_transformation" / Liang & Lauterbur ch. 6). The Cartesian grid is
k = j − ⌊N/2⌋, j = 0 … N−1: whole numbers in [−N/2, N/2). Both operators implement this formula
exactly (also for odd N, where pixel centres are half-integers); adjoints are exact (no 1/N²
factor).
"""

from __future__ import annotations

from typing import Sequence

import finufft
import numpy as np
import scipy.fft

from blochmap.solver import fft
from blochmap.solver.operators import LinearOperator, _as_shape

DEFAULT_TOLERANCE = 1e-9
"""Requested relative precision of finufft (with :data:`UPSAMPLING` 1.25 it reaches 2.2–2.5e-9;
the reconstruction asks for 1e-7, service/frames.py ``NUFFT_TOLERANCE``)."""
UPSAMPLING = 1.25
"""finufft's fine-grid factor σ (its ``upsampfac``; its default is 2).  The transforms of the
reconstruction are FFT-bound on the (σ·N)² grid: at 192² (one frame, 6 coils, tolerance 1e-7,
one thread) σ = 1.25 is 1.56–1.71× faster than σ = 2 (``python bench/fft.py``).  Against the
exact DFT (64², 2560 radial samples, also in ``bench/fft.py``) the relative l2 error at 1e-7
is 7.7–8.7e-8 against 7.0–7.4e-8 with σ = 2; at 1e-9 it is 2.2–2.5e-9 (σ = 2: 0.8e-9)."""


def kspace_coordinates(n: int) -> np.ndarray:
    """Cartesian k-space sample positions j − ⌊n/2⌋ [cycles per FOV], j = 0 … n−1: whole
    numbers in [−n/2, n/2), sample ⌊n/2⌋ at k = 0 (a scanner's centre line and centre sample,
    ISMRMRD ``center_sample``, for odd n too)."""
    return np.arange(n) - n // 2


def _centring_phases(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Phases (p_in, p_out) with s[j] = p_out[j] · FFT(p_in · m)[j] for the centred DFT
    s[j] = Σ_i m[i] exp(−2πi (j − a)(i − c)/n), pixel centres i − c (c = n/2) and frequencies
    j − a (a = ⌊n/2⌋, :func:`kspace_coordinates`).

    (j−a)(i−c) = ji − ai − cj + ac, hence p_in[i] = exp(2πi a i/n) and
    p_out[j] = exp(2πi (c j − a c)/n); a = c for even n.
    """
    index = np.arange(n)
    centre, zero = n / 2, n // 2
    phase_in = np.exp(2j * np.pi * zero * index / n)
    phase_out = np.exp(2j * np.pi * (centre * index - zero * centre) / n)
    return phase_in, phase_out


def _broadcasts_to(shape: tuple[int, ...], target: tuple[int, ...]) -> bool:
    """True if an array of ``shape`` broadcasts to ``target`` without enlarging it."""
    try:
        return np.broadcast_shapes(shape, target) == target
    except ValueError:
        return False


class CartesianFFT(LinearOperator):
    """Masked centred 2-D DFT over the last two axes, s = P · F m (unnormalised, exact adjoint).

    ``image_shape`` is the full input shape (..., ny, nx); ``mask`` (binary or weights) must
    broadcast to it, e.g. (ny, nx) or (frames, 1, ny, nx) for frame-dependent sampling with a
    coil axis. The output has the same shape as the input (unsampled points are zero).
    """

    def __init__(self, image_shape: Sequence[int], mask: np.ndarray | None = None):
        image_shape = _as_shape(image_shape)
        if len(image_shape) < 2:
            raise ValueError(f"CartesianFFT needs an image shape (..., ny, nx), got {image_shape}.")
        super().__init__(image_shape, image_shape)
        if mask is not None:
            mask = np.array(mask, copy=True)
            if not _broadcasts_to(mask.shape, image_shape):
                raise ValueError(
                    f"Sampling mask of shape {mask.shape} does not broadcast to {image_shape}."
                )
            mask.flags.writeable = False
        self.mask = mask
        in_y, out_y = _centring_phases(image_shape[-2])
        in_x, out_x = _centring_phases(image_shape[-1])
        self._phase_in = np.outer(in_y, in_x)
        self._phase_out = np.outer(out_y, out_x)
        if mask is not None:
            self._phase_out = self._phase_out * mask

    def _apply(self, x):
        return self._phase_out * np.fft.fft2(self._phase_in * x, axes=(-2, -1))

    def _adjoint(self, y):
        spectrum = np.conj(self._phase_out) * y
        return np.conj(self._phase_in) * np.fft.ifft2(spectrum, axes=(-2, -1), norm="forward")


class NUFFT(LinearOperator):
    """Non-uniform DFT s(k_j) = Σ m(x̃) exp(−2πi k_j·x̃/N) via finufft (type 2; adjoint type 1).

    ``trajectory`` has shape (*frame_shape, n_samples, 2) with columns (kx, ky) in cycles per FOV
    (|k| ≤ N/2). ``image_shape`` is (*frame_shape, *batch_shape, ny, nx): the leading axes equal
    to the trajectory's frame axes get their own trajectory each; the remaining leading axes
    (e.g. coils) share it and are batched with finufft's n_trans. Output shape:
    (*frame_shape, *batch_shape, n_samples). Example: image (frames, coils, ny, nx) with
    trajectory (frames, n, 2) → data (frames, coils, n).
    """

    def __init__(
        self,
        trajectory: np.ndarray,
        image_shape: Sequence[int],
        tolerance: float = DEFAULT_TOLERANCE,
        threads: int | None = None,
    ):
        trajectory = np.asarray(trajectory, dtype=float)
        image_shape = _as_shape(image_shape)
        self.frame_shape, self.batch_shape = _split_leading_axes(trajectory.shape, image_shape)
        n_samples = trajectory.shape[-2]
        super().__init__(image_shape, image_shape[:-2] + (n_samples,))
        self.trajectory = trajectory.copy()
        self.trajectory.flags.writeable = False
        self.tolerance = float(tolerance)
        #: finufft threads (None: its default, all cores); 1 where MPI ranks share the cores
        self.threads = threads
        self.n_modes = image_shape[-2:]
        flat = trajectory.reshape(-1, n_samples, 2)
        ny, nx = self.n_modes
        # finufft's first mode axis is our y axis (img[..., iy, ix]); points in radians.
        self._points_y = np.ascontiguousarray(2 * np.pi * flat[..., 1] / ny)
        self._points_x = np.ascontiguousarray(2 * np.pi * flat[..., 0] / nx)
        self._phase = _half_pixel_phase(flat, ny, nx)

    def _frames(self, array: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        """View ``array`` as (n_frames, n_batch, *tail) complex128, C-contiguous."""
        n_frames = self._points_x.shape[0]
        shaped = np.reshape(array, (n_frames, int(np.prod(self.batch_shape)), *tail))
        return np.ascontiguousarray(shaped, dtype=np.complex128)

    def _plans(self, kind: int) -> list:
        """finufft plans per frame (points set once), created on first use and reused."""
        cache = self.__dict__.setdefault("_plan_cache", {})
        if kind not in cache:
            n_trans = int(np.prod(self.batch_shape))
            isign = -1 if kind == 2 else 1
            plans = []
            for py, px in zip(self._points_y, self._points_x):
                plan = finufft.Plan(kind, self.n_modes, n_trans=n_trans, eps=self.tolerance,
                                    isign=isign, **self._options)
                plan.setpts(py, px)
                plans.append(plan)
            cache[kind] = plans
        return cache[kind]

    @property
    def _options(self) -> dict:
        """finufft options: :data:`UPSAMPLING` and the thread count when one is set."""
        options = {"upsampfac": UPSAMPLING}
        if self.threads is not None:
            options["nthreads"] = int(self.threads)
        return options

    def _apply(self, x):
        images = self._frames(x, self.n_modes)
        n_batch = images.shape[1]
        data = np.stack([
            plan.execute(frame if n_batch > 1 else frame[0]).reshape(n_batch, -1)
            for plan, frame in zip(self._plans(2), images)
        ])
        if self._phase is not None:
            data *= self._phase[:, None, :]
        return data.reshape(self.oshape)

    def _adjoint(self, y):
        data = self._frames(y, (self.oshape[-1],))
        if self._phase is not None:
            data = np.ascontiguousarray(data * np.conj(self._phase[:, None, :]))
        n_batch = data.shape[1]
        images = np.stack([
            plan.execute(frame if n_batch > 1 else frame[0]).reshape(n_batch, *self.n_modes)
            for plan, frame in zip(self._plans(1), data)
        ])
        return images.reshape(self.ishape)

    def normal(self) -> LinearOperator:
        """Toeplitz embedding of NUFFT.H @ NUFFT (see :class:`ToeplitzNormal`), built once."""
        if "_normal" not in self.__dict__:
            self._normal = ToeplitzNormal(self)
        return self._normal


def _split_leading_axes(trajectory_shape, image_shape):
    """(frame_shape, batch_shape) of the image's leading axes; ValueError if inconsistent."""
    if len(trajectory_shape) < 2 or trajectory_shape[-1] != 2:
        raise ValueError(
            f"Trajectory must have shape (..., n_samples, 2), got {trajectory_shape}."
        )
    frame_shape = tuple(trajectory_shape[:-2])
    leading = image_shape[:-2]
    if len(image_shape) < 2 or leading[: len(frame_shape)] != frame_shape:
        raise ValueError(
            f"Image shape {image_shape} must start with the trajectory's frame axes "
            f"{frame_shape} and end with (ny, nx)."
        )
    return frame_shape, leading[len(frame_shape):]


def _half_pixel_phase(trajectory: np.ndarray, ny: int, nx: int) -> np.ndarray | None:
    """Phase exp(−2πi k·δ/N) for odd N, where x̃ = (i − ⌊N/2⌋) + δ with δ = ⌊N/2⌋ − N/2.

    finufft's modes are i − ⌊N/2⌋; the project's pixel centres are i − N/2. None for even N.
    """
    shift_y, shift_x = ny // 2 - ny / 2, nx // 2 - nx / 2
    if shift_y == 0 and shift_x == 0:
        return None
    kx, ky = trajectory[..., 0], trajectory[..., 1]
    return np.exp(-2j * np.pi * (kx * shift_x / nx + ky * shift_y / ny))


class ToeplitzNormal(LinearOperator):
    """A^H W A of a NUFFT as a convolution on the 2× oversampled grid (Toeplitz embedding).

    (A^H W A m)(p) = Σ_q T(p − q) m(q) with the point-spread function
    T(d) = Σ_j w_j exp(+2πi k_j·d/N), d ∈ (−N, N), evaluated once with a type-1 NUFFT on
    2N × 2N modes (Wajer & Pruessmann 2001; Fessler et al. 2005). The circulant embedding is
    applied with zero-padded FFTs; T is Hermitian-symmetric so its spectrum is real.
    ``weights`` (shape (*frame_shape, n_samples), e.g. density compensation) default to 1.
    """

    def __init__(self, nufft: NUFFT, weights: np.ndarray | None = None, workers: int = 1):
        super().__init__(nufft.ishape, nufft.ishape)
        self.nufft = nufft
        n_frames, n_samples = nufft._points_x.shape
        if weights is None:
            weights = np.ones((n_frames, n_samples))
        weights = np.asarray(weights, dtype=np.complex128).reshape(n_frames, n_samples)
        ny, nx = nufft.n_modes
        psf = np.stack([
            finufft.nufft2d1(py, px, np.ascontiguousarray(w), n_modes=(2 * ny, 2 * nx),
                             eps=nufft.tolerance, isign=1, **nufft._options)
            for py, px, w in zip(nufft._points_y, nufft._points_x, weights)
        ])
        psf = np.fft.ifftshift(psf, axes=(-2, -1))
        self._spectrum = np.real(np.fft.fft2(psf, axes=(-2, -1)))[:, None]
        #: the real spectrum (F, 1, 2ny, 2nx) in single precision, as the convolution uses it
        self.spectrum32 = self._spectrum.astype(np.float32)
        #: the single-precision spectra re-embedded for a support box (subspace kernels)
        self.box_spectra = BoxSpectra(self.spectrum32)
        self.workers = workers

    def _apply(self, x):
        """The convolution of :func:`toeplitz_convolve` in single precision, (..., ny, nx)."""
        images = self.nufft._frames(x, self.nufft.n_modes).astype(np.complex64)
        result = toeplitz_convolve(images, self.spectrum32, self.workers)
        return result.astype(np.complex128).reshape(self.ishape)

    _adjoint = _apply

    def _build_adjoint(self) -> LinearOperator:
        return self

    def normal(self) -> LinearOperator:
        return self @ self



CHUNK_BYTES = 512 * 1024
"""Working set of the padded spectra per batch of frames in :func:`toeplitz_convolve` (bytes):
small enough to stay in a core's L2 cache, which makes the convolution ~1.7× faster than one
pass over all frames (measured 32×32, 30 frames, 4 coils)."""


def toeplitz_convolve(images: np.ndarray, spectrum: np.ndarray, workers: int = 1) -> np.ndarray:
    """Pruned zero-padded FFT convolution of complex64 ``images`` (F, B, ny, nx) with the real
    float32 ``spectrum`` (F, 1, 2ny, 2nx) of :class:`ToeplitzNormal` (≈2e-7 relative error).

    Only the ny non-zero rows are transformed along x, and only the ny wanted rows are
    transformed back, which saves a third of the work; complex64 halves the memory traffic.
    Frames are convolved in batches of :data:`CHUNK_BYTES`; every frame is computed on its own,
    so a block of frames gives the same values as the whole stack (the distributed FᴴF of
    workers/fourier.py relies on it).
    """
    n_frames, n_batch, ny, nx = images.shape
    result = np.empty(images.shape, np.complex64)
    chunk = max(1, CHUNK_BYTES // (n_batch * 4 * ny * nx * 8))
    for first in range(0, n_frames, chunk):
        frames = slice(first, first + chunk)
        transformed = _padded_fft(images[frames], workers)
        transformed *= spectrum[frames]
        result[frames] = _cropped_ifft(transformed, ny, nx, workers)
    return result


def _padded_fft(images: np.ndarray, workers: int = 1, grid=None) -> np.ndarray:
    """FFT of (..., ny, nx) images zero-padded to (..., 2ny, 2nx) (or to ``grid``), the x pass
    on the ny rows only (pruned; solver/fft.py)."""
    ny, nx = images.shape[-2:]
    return fft.padded_fft(images, grid or (2 * ny, 2 * nx), workers)


def convolution_grid(shape) -> tuple:
    """The smallest grid, of lengths the FFT handles fast (``scipy.fft.next_fast_len``), on
    which the circular convolution of images of ``shape`` (ny, nx), wanted on the same
    ny × nx pixels, is the linear one: 2n − 1 points hold the lags (−n, n).  A 238-point
    axis (2·119, 17 a factor) takes 1.4× longer to transform than 240."""
    return tuple(scipy.fft.next_fast_len(2 * n - 1) for n in shape)


def _lags(n: int, box: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the lags d ∈ (−box, box) on the circular grids of 2n and of ``length``
    (≥ 2·box − 1) points."""
    source = np.concatenate([np.arange(box), np.arange(2 * n - box + 1, 2 * n)])
    target = np.concatenate([np.arange(box), np.arange(length - box + 1, length)])
    return source, target


def crop_spectra(spectra: np.ndarray, image_shape, box_shape) -> np.ndarray:
    """Spectra (..., 2ny, 2nx) of convolutions on the 2× grid of an image of ``image_shape``
    re-embedded, (..., L_y·L_x) complex, for images that are zero outside a box of
    ``box_shape`` (by, bx) and wanted only inside it: such a convolution needs the kernel at
    the lags |d| < box only, so the circulant embedding shrinks from 2ny × 2nx to the
    :func:`convolution_grid` of the box (exact, not an approximation; linear in ``spectra``)."""
    (ny, nx), (by, bx) = image_shape, box_shape
    lead = spectra.shape[:-2]
    grid_y, grid_x = convolution_grid(box_shape)
    spread = fft.ifft2(np.asarray(spectra, complex))
    (source_y, target_y), (source_x, target_x) = _lags(ny, by, grid_y), _lags(nx, bx, grid_x)
    cropped = np.zeros((*lead, grid_y, grid_x), complex)
    cropped[..., target_y[:, None], target_x[None, :]] = spread[..., source_y[:, None],
                                                                source_x[None, :]]
    return fft.fft2(cropped, out=cropped).reshape(*lead, -1)


BOX_SPECTRA_CHUNK = 8
"""Frames re-embedded at once by :class:`BoxSpectra` (two complex (8, 1, 2ny, 2nx) temporaries:
38 MB at 192²)."""


class BoxSpectra:
    """The real per-frame Toeplitz spectra (F, 1, 2ny, 2nx) of a :class:`ToeplitzNormal` (or
    of one rank's frames of it) re-embedded for a support box by :func:`crop_spectra`, once
    per box shape (the last one is kept): (F, 1, L_y·L_x) float64, real as the whole grid's
    spectra are (the point-spread functions are Hermitian and the lags kept are symmetric).
    Any combination Σ_f w_f S_f of the frames — the subspace kernels of every Gauss–Newton
    step (solver/subspace.py) — then comes cropped without K² FFT pairs per step, and on
    fewer frequencies (240² instead of 384² at 192²)."""

    def __init__(self, spectrum: np.ndarray):
        self.spectrum = spectrum
        self._box, self._values = None, None

    @property
    def image_shape(self) -> tuple:
        return tuple(n // 2 for n in self.spectrum.shape[-2:])

    def __call__(self, box_shape) -> np.ndarray:
        box_shape = tuple(int(n) for n in box_shape)
        if box_shape != self._box:
            grid = convolution_grid(box_shape)
            values = np.empty((len(self.spectrum), 1, grid[0] * grid[1]))
            for first in range(0, len(values), BOX_SPECTRA_CHUNK):  # bounded temporaries
                part = slice(first, first + BOX_SPECTRA_CHUNK)
                values[part] = crop_spectra(self.spectrum[part], self.image_shape,
                                            box_shape).real
            self._box, self._values = box_shape, values
        return self._values


def _cropped_ifft(transformed: np.ndarray, ny: int, nx: int, workers: int = 1) -> np.ndarray:
    """Inverse of :func:`_padded_fft` cropped to (..., ny, nx), the x pass on ny rows only;
    ``transformed`` (the caller's temporary) is overwritten."""
    return fft.cropped_ifft(transformed, ny, nx, workers, overwrite=True)


MIX_CHUNK = 8192
"""Spatial frequencies per pass of the K × K mixing in :class:`SubspaceMixing` (the pieces
stay in cache: 2.5× faster than whole-array passes at 192², K = 6, 6 coils)."""
MATMUL_RANK = 12
"""From this K on the mixing multiplies a K × K matrix per spatial frequency (``np.matmul``,
BLAS) instead of K vectorised passes: 1.4–3.2× faster at K = 12–24 on boxes of 26–119 pixels,
0.44–0.86× at K = 6–8 and either way at K = 10 (``python bench/subspace_mix.py``)."""


class SubspaceMixing:
    """out_k(ω) = Σ_l T̃_kl(ω) z_l(ω) for the spectra ``kernels`` (K, K, W) complex64 at the W
    frequencies of the padded grid (``grid`` (L_y, L_x) with L_y·L_x = W, or None: twice the
    images' size): per output k one product over (K, B, chunk) summed over l, or, from
    :data:`MATMUL_RANK` on, a K × K matrix product per frequency (the kernels are then kept
    as (W, K, K), one copy either way)."""

    def __init__(self, kernels: np.ndarray, grid=None):
        kernels = np.asarray(kernels, np.complex64)
        self.rank, self.grid = kernels.shape[0], None if grid is None else tuple(grid)
        if self.grid is not None and kernels.shape[-1] != self.grid[0] * self.grid[1]:
            raise ValueError(f"kernels of {kernels.shape[-1]} frequencies on a {self.grid} grid")
        self.kernels, self.by_frequency = kernels, None
        if self.rank >= MATMUL_RANK:
            self.kernels, self.by_frequency = None, np.ascontiguousarray(
                kernels.transpose(2, 0, 1))

    def __call__(self, transformed: np.ndarray) -> np.ndarray:
        """The mixed spectra (K, B, W) of the coefficient spectra ``transformed`` (K, B, W)
        (complex64; a transposed view in the matrix case: copying it back in chunks to a
        contiguous array measured no faster with the inverse FFT that follows, 26- and
        119-pixel boxes at K = 13–24)."""
        if self.by_frequency is not None:
            columns = np.ascontiguousarray(transformed.transpose(2, 0, 1), np.complex64)
            return np.matmul(self.by_frequency, columns).transpose(1, 2, 0)
        rank, n_batch, n_frequencies = transformed.shape
        mixed = np.empty(transformed.shape, np.complex64)
        product = np.empty((rank, n_batch, min(MIX_CHUNK, n_frequencies)), np.complex64)
        for first in range(0, n_frequencies, MIX_CHUNK):
            part = slice(first, first + MIX_CHUNK)
            columns = transformed[:, :, part]
            scratch = product[:, :, : columns.shape[-1]]
            for k in range(rank):  # Σ_l in index order
                np.multiply(self.kernels[k, :, None, part], columns, out=scratch)
                scratch.sum(axis=0, out=mixed[k, :, part])
        return mixed


def subspace_convolve(images: np.ndarray, kernels, workers: int = 1) -> np.ndarray:
    """The K × K block convolution out_k = Σ_l T̃_kl * z_l of complex64 coefficient images
    ``images`` (K, B, ny, nx) with the spectra ``kernels`` (K, K, 2ny·2nx) complex64
    (solver/subspace.py; or their :class:`SubspaceMixing`, whose ``grid`` may be another
    embedding, e.g. :func:`convolution_grid`), by the same pruned zero-padded FFTs as
    :func:`toeplitz_convolve`.  The coils (B) are independent, so any block of them gives the
    same values."""
    mixing = kernels if isinstance(kernels, SubspaceMixing) else SubspaceMixing(kernels)
    rank, n_batch, ny, nx = images.shape
    grid = mixing.grid or (2 * ny, 2 * nx)
    transformed = _padded_fft(images, workers, grid).reshape(rank, n_batch, -1)
    mixed = mixing(transformed)
    return _cropped_ifft(mixed.reshape(rank, n_batch, *grid), ny, nx, workers)


def edge_weights(trajectory: np.ndarray, image_shape, taper: float) -> np.ndarray:
    """w(k) = 1 inside taper·k_max, Hann roll-off to 0 at k_max = N/2 (cycles/FOV)."""
    k_max = min(image_shape) / 2
    radius = np.linalg.norm(trajectory, axis=-1) / k_max
    ramp = np.clip((radius - taper) / (1 - taper), 0, 1)
    return np.cos(np.pi / 2 * ramp) ** 2


class WeightedNUFFT(LinearOperator):
    """√w·F: a NUFFT with per-sample data weights, normal FᴴwF by the Toeplitz embedding."""

    def __init__(self, nufft: NUFFT, weights: np.ndarray):
        super().__init__(nufft.ishape, nufft.oshape)
        self.nufft = nufft
        self.root = np.sqrt(weights)[:, None, :]
        self._normal = ToeplitzNormal(nufft, weights)

    def _apply(self, x):
        return self.root * self.nufft(x)

    def _adjoint(self, y):
        return self.nufft.adjoint(self.root * y)

    def normal(self) -> LinearOperator:
        return self._normal

    def weight_data(self, data: np.ndarray) -> np.ndarray:
        """√w·y."""
        return self.root * data
