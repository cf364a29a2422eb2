"""Fourier operators against the explicit DFT of the project convention."""

import numpy as np
import pytest

from blochmap.solver.checks import adjoint_mismatch, random_complex
from blochmap.solver.fourier import NUFFT, CartesianFFT, ToeplitzNormal, kspace_coordinates
from blochmap.solver.operators import Diagonal

SHAPES = [(8, 8), (6, 10), (7, 9)]


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def pixel_coordinates(shape):
    """(ỹ, x̃) = (iy − Ny/2, ix − Nx/2), flattened."""
    ny, nx = shape
    y, x = np.meshgrid(np.arange(ny) - ny / 2, np.arange(nx) - nx / 2, indexing="ij")
    return y.ravel(), x.ravel()


def explicit_dft(image, kx, ky):
    """s(k) = Σ m(x̃) exp(−2πi (kx x̃/Nx + ky ỹ/Ny)), the project convention, slowly."""
    ny, nx = image.shape[-2:]
    y, x = pixel_coordinates((ny, nx))
    phase = np.exp(-2j * np.pi * (np.outer(kx, x) / nx + np.outer(ky, y) / ny))
    return image.reshape(*image.shape[:-2], -1) @ phase.T


def random_trajectory(rng, shape, leading, n_samples):
    half = min(shape) / 2
    return rng.uniform(-half, half, (*leading, n_samples, 2))


@pytest.mark.parametrize("shape", SHAPES)
def test_cartesian_fft_matches_explicit_dft(rng, shape):
    image = random_complex(rng, (2, *shape))
    ky, kx = np.meshgrid(kspace_coordinates(shape[0]), kspace_coordinates(shape[1]), indexing="ij")
    expected = explicit_dft(image, kx.ravel(), ky.ravel()).reshape(image.shape)
    np.testing.assert_allclose(CartesianFFT(image.shape)(image), expected, atol=1e-10)


@pytest.mark.parametrize("shape", SHAPES)
def test_cartesian_fft_adjoint_with_broadcast_mask(rng, shape):
    mask = rng.random((3, 1, *shape)) > 0.5
    operator = CartesianFFT((3, 2, *shape), mask)
    assert adjoint_mismatch(operator, rng) < 1e-12
    out = operator(random_complex(rng, operator.ishape))
    assert np.all(out[:, :, ~mask[0, 0]][0] == 0)


def test_cartesian_fft_is_inverted_by_scaled_adjoint(rng):
    operator = CartesianFFT((6, 8))
    image = random_complex(rng, (6, 8))
    np.testing.assert_allclose(operator.H(operator(image)) / 48, image, atol=1e-12)


def test_cartesian_mask_shape_error():
    with pytest.raises(ValueError, match="does not broadcast"):
        CartesianFFT((4, 4), np.ones((3, 4)))


@pytest.mark.parametrize("shape", SHAPES)
def test_nufft_matches_explicit_dft_per_frame_and_coil(rng, shape):
    trajectory = random_trajectory(rng, shape, (2,), 30)
    operator = NUFFT(trajectory, (2, 3, *shape))
    image = random_complex(rng, operator.ishape)
    data = operator(image)
    assert data.shape == (2, 3, 30)
    for frame in range(2):
        kx, ky = trajectory[frame, :, 0], trajectory[frame, :, 1]
        expected = explicit_dft(image[frame], kx, ky)
        np.testing.assert_allclose(data[frame], expected, rtol=0, atol=1e-7 * np.abs(expected).max())


def test_nufft_of_off_centre_point_is_phase_ramp(rng):
    shape, (iy, ix) = (16, 16), (3, 11)
    image = np.zeros(shape, complex)
    image[iy, ix] = 1
    trajectory = random_trajectory(rng, shape, (), 50)
    data = NUFFT(trajectory, shape)(image)
    x, y = ix - 8, iy - 8
    ramp = np.exp(-2j * np.pi * (trajectory[:, 0] * x + trajectory[:, 1] * y) / 16)
    np.testing.assert_allclose(data, ramp, atol=1e-8)


def test_nufft_on_grid_equals_cartesian_fft(rng):
    shape = (8, 8)
    ky, kx = np.meshgrid(kspace_coordinates(8), kspace_coordinates(8), indexing="ij")
    trajectory = np.stack([kx.ravel(), ky.ravel()], axis=-1)
    image = random_complex(rng, shape)
    expected = CartesianFFT(shape)(image).ravel()
    np.testing.assert_allclose(NUFFT(trajectory, shape)(image), expected, atol=1e-8)


@pytest.mark.parametrize("shape", SHAPES)
def test_nufft_adjoint(rng, shape):
    operator = NUFFT(random_trajectory(rng, shape, (3,), 40), (3, 2, *shape))
    assert adjoint_mismatch(operator, rng) < 1e-6


def test_nufft_rejects_inconsistent_shapes(rng):
    with pytest.raises(ValueError, match="must start with the trajectory's frame axes"):
        NUFFT(random_trajectory(rng, (8, 8), (3,), 10), (2, 8, 8))
    with pytest.raises(ValueError, match="n_samples, 2"):
        NUFFT(np.zeros((10, 3)), (8, 8))


@pytest.mark.parametrize("shape", SHAPES)
def test_toeplitz_normal_matches_nufft_normal(rng, shape):
    operator = NUFFT(random_trajectory(rng, shape, (2,), 60), (2, 3, *shape))
    toeplitz = operator.normal()
    assert isinstance(toeplitz, ToeplitzNormal)
    image = random_complex(rng, operator.ishape)
    expected = operator.H(operator(image))
    error = np.linalg.norm(toeplitz(image) - expected) / np.linalg.norm(expected)
    assert error < 1e-6
    assert adjoint_mismatch(toeplitz, rng) < 1e-6


def test_weighted_toeplitz_and_sense_normal(rng):
    shape = (8, 8)
    trajectory = random_trajectory(rng, shape, (), 50)
    operator = NUFFT(trajectory, (2, *shape))
    weights = rng.random(50)
    image = random_complex(rng, operator.ishape)
    expected = operator.H(weights * operator(image))
    result = ToeplitzNormal(operator, weights)(image)
    assert np.linalg.norm(result - expected) / np.linalg.norm(expected) < 1e-6
    coils = random_complex(rng, (2, *shape))
    sense = operator @ Diagonal(coils, (1, *shape))
    single = random_complex(rng, (1, *shape))
    reference = sense.H(sense(single))
    fast = sense.normal()(single)
    assert np.linalg.norm(fast - reference) / np.linalg.norm(reference) < 1e-6
