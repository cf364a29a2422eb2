"""The FFTs of the inner iterations (solver/fft.py) against numpy's."""
import numpy as np
import pytest

from blochmap.solver import fft


def _complex(rng, shape, dtype=np.complex128):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)


@pytest.mark.parametrize("norm", ["backward", "ortho", "forward"])
def test_two_dimensional_transforms_match_numpy(norm):
    x = _complex(np.random.default_rng(0), (3, 12, 10))
    np.testing.assert_allclose(fft.fft2(x, norm), np.fft.fft2(x, norm=norm), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fft.ifft2(x, norm), np.fft.ifft2(x, norm=norm), rtol=0, atol=1e-13)


def test_precision_follows_the_input():
    rng = np.random.default_rng(1)
    single = _complex(rng, (8, 8), np.complex64)
    assert fft.fft2(single).dtype == np.complex64
    assert fft.fft2(single.real.astype(np.float32)).dtype == np.complex64
    real = rng.standard_normal((8, 8))
    assert fft.fft2(real).dtype == np.complex128
    np.testing.assert_allclose(fft.fft2(real), np.fft.fft2(real), atol=1e-12)
    np.testing.assert_allclose(fft.fft2(single), np.fft.fft2(single.astype(complex)),
                               atol=1e-4)


def test_in_place_transform_of_a_strided_view():
    x = _complex(np.random.default_rng(2), (2, 9, 16))
    expected = np.fft.fft(x[:, :5, :], axis=-1)
    rows = x[:, :5, :]
    fft.transform(rows, (-1,), out=rows)
    np.testing.assert_allclose(x[:, :5, :], expected, atol=1e-12)


def test_empty_arrays_pass_through():
    empty = np.zeros((0, 8, 6), np.complex64)
    assert fft.fft2(empty).shape == (0, 8, 6)
    assert fft.cropped_ifft(fft.padded_fft(empty, (16, 12)), 8, 6).shape == (0, 8, 6)


def test_unknown_normalisation_is_refused():
    with pytest.raises(ValueError, match="normalisation"):
        fft.transform(np.zeros(4, complex), (0,), norm="unitary")


@pytest.mark.parametrize("dtype, atol", [(np.complex128, 1e-12), (np.complex64, 1e-4)])
def test_padded_and_cropped_transforms_are_the_zero_padded_ones(dtype, atol):
    rng = np.random.default_rng(3)
    images = _complex(rng, (2, 3, 7, 6), dtype)
    grid = (15, 12)
    padded = np.zeros((2, 3, *grid), complex)
    padded[..., :7, :6] = images
    spectrum = fft.padded_fft(images, grid)
    assert spectrum.dtype == dtype
    np.testing.assert_allclose(spectrum, np.fft.fft2(padded), atol=atol * 10)
    weights = rng.standard_normal(grid)
    product = spectrum * weights.astype(np.float32 if dtype == np.complex64 else np.float64)
    kept = product.copy()
    expected = np.fft.ifft2(np.fft.fft2(padded) * weights)[..., :7, :6]
    np.testing.assert_allclose(fft.cropped_ifft(product, 7, 6), expected, atol=atol)
    np.testing.assert_array_equal(product, kept)  # left as it was unless overwrite
    np.testing.assert_allclose(fft.cropped_ifft(product, 7, 6, overwrite=True), expected,
                               atol=atol)
