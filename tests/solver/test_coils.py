"""Coil operators: Sobolev weighting, SVD coil compression, RSS normalisation."""

import numpy as np
import pytest

from blochmap.solver.checks import adjoint_mismatch, power_iteration, random_complex
from blochmap.solver.coils import (
    SobolevWeighting,
    apply_coil_matrix,
    normalize_coils,
    root_sum_of_squares,
    sobolev_weights,
    svd_coil_compression,
)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_sobolev_weights_formula():
    weights = sobolev_weights((4, 8), s=220.0, l=16.0)
    assert weights.shape == (4, 8)
    assert weights[2, 4] == 1.0  # k = 0 at index N/2
    k_squared = (1 / 4) ** 2 + (-4 / 8) ** 2  # ky = (3 − 2)/4, kx = (0 − 4)/8 cycles per pixel
    assert weights[3, 0] == pytest.approx((1 + 220.0 * k_squared) ** -8)


@pytest.mark.parametrize("shape", [(3, 8, 8), (2, 7, 9)])
def test_sobolev_weighting_adjoint_and_norm(rng, shape):
    operator = SobolevWeighting(shape)
    assert adjoint_mismatch(operator, rng) < 1e-12
    assert power_iteration(operator.normal(), shape, 20, rng) == pytest.approx(1.0, rel=1e-6)


def test_sobolev_weighted_coils_are_smooth(rng):
    """White coefficients map to coils whose roughness is far below the white noise's."""
    shape = (4, 24, 24)
    coefficients = random_complex(rng, shape)
    coils = SobolevWeighting(shape)(coefficients)

    def roughness(maps):
        gradient = np.diff(maps, axis=-1)
        return np.linalg.norm(gradient) / np.linalg.norm(maps)

    assert roughness(coils) < 0.2 * roughness(coefficients)
    assert roughness(coils) < 0.5


def test_svd_compression_keeps_energy_of_low_rank_data(rng):
    n_coils, rank = 8, 3
    mixing = random_complex(rng, (n_coils, rank))
    sources = random_complex(rng, (5, rank, 200))
    kspace = np.einsum("cr,frs->fcs", mixing, sources)
    kspace = kspace + 1e-3 * random_complex(rng, kspace.shape)
    kept = kspace.copy()
    result = svd_coil_compression(kspace, rank)
    np.testing.assert_array_equal(kspace, kept)
    assert result.data.shape == (5, rank, 200)
    assert result.matrix.shape == (rank, n_coils)
    assert result.energy_retained >= 0.99
    total = np.sum(np.abs(kspace) ** 2)
    assert np.sum(np.abs(result.data) ** 2) / total == pytest.approx(result.energy_retained)
    np.testing.assert_allclose(result.matrix @ result.matrix.conj().T, np.eye(rank), atol=1e-12)
    np.testing.assert_allclose(apply_coil_matrix(result.matrix, kspace), result.data)


def test_svd_compression_rejects_bad_count(rng):
    with pytest.raises(ValueError, match="n_virtual"):
        svd_coil_compression(random_complex(rng, (3, 10)), 4)


def test_normalize_coils_gives_unit_rss(rng):
    coils = random_complex(rng, (2, 3, 5, 5))
    coils[:, :, 0, 0] = 0
    normalized = normalize_coils(coils)
    rss = root_sum_of_squares(normalized)
    assert rss[:, 0, 0] == pytest.approx(0)
    np.testing.assert_allclose(rss[:, 1:, 1:], 1.0)


def test_sobolev_dc_coefficient_gives_constant_coil():
    for shape in [(8, 8), (7, 9)]:
        coefficients = np.zeros(shape, complex)
        coefficients[shape[0] // 2, shape[1] // 2] = 1.0
        coil = SobolevWeighting(shape)(coefficients)
        np.testing.assert_allclose(coil, np.full(shape, 1 / np.sqrt(np.prod(shape))), atol=1e-12)
