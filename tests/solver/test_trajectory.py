"""Radial trajectories, spoke angles, density compensation and quick gridding."""

import numpy as np
import pytest

from blochmap.solver.fourier import NUFFT
from blochmap.solver.trajectory import (
    GOLDEN_RATIO,
    aligned_angles,
    golden_angles,
    grid_frames,
    radial_trajectory,
    ramlak_density,
    spoke_positions,
    tiny_golden_angles,
)


def test_oversampled_spoke_matches_ismrmrd_test_data_convention():
    """48 samples for N = 24: k from −12 to 11.5 in steps of 0.5, centre at sample 24."""
    positions = spoke_positions(48, 24)
    assert positions[0] == -12.0 and positions[-1] == 11.5 and positions[24] == 0.0
    np.testing.assert_allclose(np.diff(positions), 0.5)


def test_radial_trajectory_direction_and_shape():
    trajectory = radial_trajectory(np.array([[0.0, np.pi / 2]]), 4, 4)
    assert trajectory.shape == (1, 2, 4, 2)
    np.testing.assert_allclose(trajectory[0, 0, :, 0], [-2, -1, 0, 1])
    np.testing.assert_allclose(trajectory[0, 0, :, 1], 0, atol=1e-15)
    np.testing.assert_allclose(trajectory[0, 1, :, 1], [-2, -1, 0, 1])  # θ = 90°: along +ky


def test_tiny_golden_angles_match_formula():
    angles = tiny_golden_angles(400, 7)
    np.testing.assert_allclose(angles, np.arange(400) * np.pi / (GOLDEN_RATIO + 6))
    assert np.degrees(angles[1]) == pytest.approx(23.628, abs=1e-3)
    assert np.degrees(golden_angles(2)[1]) == pytest.approx(111.246, abs=1e-3)
    with pytest.raises(ValueError, match="at least 1"):
        tiny_golden_angles(3, 0)


def test_aligned_angles_one_per_inversion():
    np.testing.assert_allclose(aligned_angles(4), [0, np.pi / 2, np.pi, 3 * np.pi / 2])


def test_ramlak_density_is_area_per_sample():
    n_spokes, size = 64, 16
    trajectory = radial_trajectory(np.arange(n_spokes) * np.pi / n_spokes, 2 * size, size)
    density = ramlak_density(trajectory)
    assert density.shape == (n_spokes, 2 * size)
    assert density.sum() == pytest.approx(np.pi * (size / 2) ** 2, rel=0.05)
    assert np.all(density > 0)


def test_grid_frames_recovers_smooth_image():
    size, n_spokes = 24, 40
    y, x = np.meshgrid(np.arange(size) - 12, np.arange(size) - 12, indexing="ij")
    image = np.exp(-(x**2 + y**2) / 32.0).astype(complex)
    coils = np.stack([np.ones_like(image), 0.5j * np.ones_like(image)])
    angles = np.arange(2 * n_spokes).reshape(2, n_spokes) * np.pi / n_spokes
    trajectory = radial_trajectory(angles, 2 * size, size)
    nufft = NUFFT(trajectory.reshape(2, -1, 2), (2, 2, size, size))
    data = nufft(np.broadcast_to(coils * image, (2, 2, size, size)))
    data = data.reshape(2, 2, n_spokes, 2 * size)
    images = grid_frames(data, trajectory, (size, size))
    assert images.shape == (2, 2, size, size)
    np.testing.assert_allclose(images[:, 0], np.broadcast_to(image, (2, size, size)), atol=0.02)
    combined = grid_frames(data, trajectory, (size, size), combine_coils=True)
    expected = np.broadcast_to(np.sqrt(1.25) * np.abs(image), combined.shape)
    np.testing.assert_allclose(combined, expected, atol=0.03)


def test_grid_frames_rejects_mismatched_trajectory():
    with pytest.raises(ValueError, match="does not match data"):
        grid_frames(np.zeros((1, 1, 3, 8)), np.zeros((1, 2, 8, 2)), (4, 4))
