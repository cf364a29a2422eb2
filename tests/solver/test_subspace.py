"""The temporal-subspace normal operator (solver/subspace.py): basis, kernels, JᴴJ."""
import numpy as np
import pytest
from helpers.moba_problem import small_problem

from blochmap.solver.fourier import (BOX_SPECTRA_CHUNK, MATMUL_RANK, MIX_CHUNK, NUFFT,
                                     BoxSpectra, SubspaceMixing, ToeplitzNormal,
                                     convolution_grid, crop_spectra, subspace_convolve,
                                     toeplitz_convolve)
from blochmap.solver.moba import _Normal
from blochmap.solver.subspace import (SubspaceNormal, subspace_kernels,
                                      subspace_normal, support_box, temporal_basis)


def _complex(rng, *shape):
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


def test_basis_has_the_rank_of_the_curves_and_meets_the_tolerance():
    rng = np.random.default_rng(0)
    frames, voxels = 30, 50
    generators = _complex(rng, frames, 3)
    signal = generators @ _complex(rng, 3, voxels)
    sensitivity = np.stack([generators @ _complex(rng, 3, voxels) for _ in range(2)])
    basis = temporal_basis(signal, sensitivity, 1e-6)
    assert basis.shape == (frames, 3)
    np.testing.assert_allclose(basis.conj().T @ basis, np.eye(3), atol=1e-12)
    noisy = signal + 1e-2 * _complex(rng, frames, voxels) * np.abs(signal).mean()
    for tolerance in (0.3, 0.05):
        basis = temporal_basis(noisy, sensitivity, tolerance)
        curves = np.concatenate([noisy, *sensitivity], axis=1)
        residual = curves - basis @ (basis.conj().T @ curves)
        worst = np.max(np.linalg.norm(residual, axis=0) / np.linalg.norm(curves, axis=0))
        assert worst <= tolerance
        smaller = basis[:, :-1]
        residual = curves - smaller @ (smaller.conj().T @ curves)
        assert np.max(np.linalg.norm(residual, axis=0) / np.linalg.norm(curves, axis=0)) \
            > tolerance  # the smallest rank that meets it
    assert temporal_basis(_complex(rng, 8, 40), _complex(rng, 2, 8, 40), 1e-9).shape == (8, 8)
    assert temporal_basis(signal, sensitivity, 1e-6, minimum=5).shape == (frames, 5)
    assert temporal_basis(signal[:4], sensitivity[:, :4], 1e-6, minimum=5).shape == (4, 4)


def test_subspace_convolution_with_a_complete_basis_is_the_frame_convolution():
    """With U = I (K = F) the K × K kernels are diagonal: Σ_f conj(U_fk) U_fl S_f = δ_kl S_k."""
    rng = np.random.default_rng(1)
    frames, coils, ny, nx = 4, 2, 6, 5
    spectrum = rng.uniform(0, 1, (frames, 1, 2 * ny, 2 * nx))
    images = _complex(rng, frames, coils, ny, nx).astype(np.complex64)
    unitary = np.linalg.qr(_complex(rng, frames, frames))[0]
    kernels = subspace_kernels(np.eye(frames), spectrum)
    expected = toeplitz_convolve(images, spectrum.astype(np.float32))
    np.testing.assert_allclose(subspace_convolve(images, kernels), expected, atol=1e-5)
    # any complete basis: convolving the coefficients Uᴴz and mapping back with U is the same
    kernels = subspace_kernels(unitary, spectrum)
    coefficients = np.einsum("fk,fcyx->kcyx", unitary.conj(), images).astype(np.complex64)
    mapped = np.einsum("fk,kcyx->fcyx", unitary, subspace_convolve(coefficients, kernels))
    np.testing.assert_allclose(mapped, expected, atol=1e-5)


@pytest.mark.parametrize("rank", [5, MATMUL_RANK - 1, MATMUL_RANK, 20])
def test_subspace_mixing_is_the_sum_over_the_kernels(rank):
    """Both ways of mixing (K vectorised passes below MATMUL_RANK, a K × K matrix product per
    frequency from it on) give Σ_l T̃_kl z_l, also across MIX_CHUNK pieces."""
    rng = np.random.default_rng(rank)
    coils, n = 3, MIX_CHUNK + 37
    kernels = _complex(rng, rank, rank, n).astype(np.complex64)
    spectra = _complex(rng, rank, coils, n).astype(np.complex64)
    mixing = SubspaceMixing(kernels)
    assert (mixing.by_frequency is not None) == (rank >= MATMUL_RANK)
    expected = np.einsum("klw,lbw->kbw", kernels.astype(complex), spectra.astype(complex))
    np.testing.assert_allclose(mixing(spectra), expected, rtol=0,
                               atol=2e-6 * rank * np.abs(expected).max())


@pytest.mark.parametrize("rank", [3, MATMUL_RANK])
@pytest.mark.parametrize("rows, columns", [((2, 7), (3, 9)), ((0, 11), (0, 10)),
                                           ((4, 5), (6, 7))])
def test_cropped_kernels_convolve_box_images_exactly(rank, rows, columns):
    """Images zero outside the support's box, wanted inside it: the embedding on the box's
    convolution grid (2·box − 1 or more points, here 9 × 11 for a 5 × 6 box, 21 × 20 for the
    whole 11 × 10 image — 21 rows, fewer than 2·N — and 1 × 1 for one pixel) gives the values of the
    2·N one, with both ways of mixing; the box's kernels summed from the frames' spectra cropped
    once (BoxSpectra, as the normals build them)."""
    rng = np.random.default_rng(5)
    ny, nx, coils = 11, 10, 2
    support = np.zeros((ny, nx), bool)
    (y0, y1), (x0, x1) = rows, columns
    support[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < 0.7
    support[y0, x0] = support[y1 - 1, x1 - 1] = True
    box = support_box(support)
    assert box == (slice(*rows), slice(*columns))
    box_shape = (y1 - y0, x1 - x0)
    spectrum = rng.uniform(0, 1, (2 * rank, 1, 2 * ny, 2 * nx))
    basis = np.linalg.qr(_complex(rng, 2 * rank, rank))[0]
    kernels = subspace_kernels(basis, spectrum)
    box_kernels = subspace_kernels(basis, BoxSpectra(spectrum)(box_shape))
    images = np.zeros((rank, coils, ny, nx), np.complex64)
    images[..., support] = _complex(rng, rank, coils, support.sum())
    full = subspace_convolve(images, kernels)[(Ellipsis, *box)]
    grid = convolution_grid(box_shape)
    assert grid == {(5, 6): (9, 11), (11, 10): (21, 20), (1, 1): (1, 1)}[box_shape]
    cropped = subspace_convolve(np.ascontiguousarray(images[(Ellipsis, *box)]),
                                SubspaceMixing(box_kernels, grid))
    np.testing.assert_allclose(cropped, full, atol=2e-5 * np.abs(full).max())
    assert support_box(np.zeros((4, 5), bool)) == (slice(0, 4), slice(0, 5))
    with pytest.raises(ValueError, match="frequencies"):  # kernels of another grid
        SubspaceMixing(box_kernels, (2 * (y1 - y0) + 2, 1))


def test_box_spectra_give_the_cropped_kernels_of_any_basis():
    """Σ_f w_f crop(S_f) = crop(Σ_f w_f S_f): the frames' spectra cropped once per box give
    every step's box kernels; cropped, a Toeplitz spectrum stays real (Hermitian PSF, the
    symmetric lags kept); a new box shape re-crops, the same one reuses."""
    rng = np.random.default_rng(7)
    frames, n = BOX_SPECTRA_CHUNK + 3, 12  # more frames than one chunk of the crop
    trajectory = (rng.random((frames, 40, 2)) - 0.5) * n
    spectrum = ToeplitzNormal(NUFFT(trajectory, (frames, 1, n, n))).spectrum32
    spectra = BoxSpectra(spectrum)
    basis = np.linalg.qr(_complex(rng, frames, 4))[0]
    for box_shape in ((7, 5), (12, 12), (1, 3)):
        cropped = spectra(box_shape)
        grid = convolution_grid(box_shape)
        assert cropped.shape == (frames, 1, grid[0] * grid[1]) and cropped.dtype == float
        assert spectra(box_shape) is cropped
        expected = crop_spectra(subspace_kernels(basis, spectrum).reshape(4, 4, 2 * n, 2 * n),
                                (n, n), box_shape)
        np.testing.assert_allclose(subspace_kernels(basis, cropped), expected,
                                   atol=1e-6 * np.abs(expected).max())
    full = crop_spectra(spectrum, (n, n), (7, 5))  # all frames at once, complex
    assert np.abs(full.imag).max() <= 1e-6 * np.abs(full.real).max()  # real up to float32
    np.testing.assert_allclose(BoxSpectra(spectrum)((7, 5))[:, 0], full[:, 0].real,
                               atol=1e-6 * np.abs(full).max())


@pytest.mark.parametrize("estimate_b1", [False, True])
def test_subspace_normal_is_self_adjoint_and_close_to_the_exact_normal(estimate_b1):
    rng = np.random.default_rng(2)
    problem, x = small_problem(rng, estimate_b1)
    _, derivative = problem.operator().linearize(x)
    spectra = problem.fourier_normal.box_spectra
    exact = _Normal(derivative)
    u, v = _complex(rng, *x.shape), _complex(rng, *x.shape)
    for tolerance, accuracy in ((1e-9, 1e-5), (1e-3, 1e-2)):
        normal = subspace_normal(derivative, spectra, tolerance) or SubspaceNormal(
            derivative, temporal_basis(derivative.signal,
                                       derivative.pointwise.products.frame_sensitivities(),
                                       tolerance), spectra)
        left, right = np.vdot(u, normal(v)), np.vdot(normal(u), v)
        assert abs(left - right) <= 1e-5 * abs(left)
        assert np.vdot(v, normal(v)).real > 0
        error = np.linalg.norm(normal(v) - exact(v)) / np.linalg.norm(exact(v))
        assert error < accuracy, (tolerance, normal.rank, error)


def test_the_jacobian_uses_the_subspace_only_when_asked_and_small_enough():
    rng = np.random.default_rng(3)
    problem, x = small_problem(rng)
    _, derivative = problem.operator().linearize(x)
    assert isinstance(derivative.normal(), _Normal) and derivative.subspace_rank is None
    problem.subspace_tolerance = 1e-2
    _, derivative = problem.operator().linearize(x)
    assert isinstance(derivative.normal(), SubspaceNormal)
    assert derivative.normal() is derivative.normal()
    assert 1 <= derivative.subspace_rank <= derivative.signal.shape[0] // 2
    problem.subspace_tolerance = 1e-12  # needs (nearly) every frame: the exact normal pays
    _, derivative = problem.operator().linearize(x)
    assert isinstance(derivative.normal(), _Normal)
