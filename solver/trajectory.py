"""Radial trajectories in cycles per FOV, spoke angles, Ram-Lak density, quick gridding.

Convention (matches the ISMRMRD test data ../shared/data, see docs/operators.md): a spoke of
``n_samples`` samples for an N-pixel image has radial positions

    r_j = (j − n_samples/2) · N / n_samples,   j = 0 … n_samples − 1   [cycles per FOV],

so a 2× oversampled readout (n_samples = 2N) runs from −N/2 to N/2 − 1/2 in steps of 1/2 and
sample n_samples/2 is the k-space centre. The spoke at angle θ [rad] has
(kx, ky) = r_j · (cos θ, sin θ): θ = 0 is along +kx, θ grows from +kx towards +ky.
Trajectory arrays have shape (*angles.shape, n_samples, 2) with columns (kx, ky).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from blochmap.solver.fourier import NUFFT
from blochmap.solver.coils import root_sum_of_squares

GOLDEN_RATIO = (1.0 + np.sqrt(5.0)) / 2.0
"""τ = (1 + √5)/2."""


def spoke_positions(n_samples: int, image_size: int) -> np.ndarray:
    """Radial sample positions r_j = (j − n_samples/2)·N/n_samples [cycles per FOV]."""
    return (np.arange(n_samples) - n_samples / 2) * (image_size / n_samples)


def radial_trajectory(angles: np.ndarray, n_samples: int, image_size: int) -> np.ndarray:
    """Spokes at ``angles`` [rad]: shape (*angles.shape, n_samples, 2), columns (kx, ky)."""
    angles = np.asarray(angles, dtype=float)
    radius = spoke_positions(n_samples, image_size)
    direction = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    return radius[:, None] * direction[..., None, :]


def aligned_angles(n_inversions: int) -> np.ndarray:
    """θ = n_inv/N_inv · 2π [rad], one angle per inversion (thesis eq. fully_sampled_rotation_angle).

    Every TR of inversion n_inv uses this angle, so frame t collects one spoke per inversion.
    """
    return 2.0 * np.pi * np.arange(n_inversions) / n_inversions


def tiny_golden_angles(n_spokes: int, n_tiny: int) -> np.ndarray:
    """θ_n = π/(τ + N_tGA − 1) · n [rad], n = 0 … n_spokes−1 (thesis eq. single_shot_rotation_angle).

    Wundrak et al. 2016; N_tGA = 1 is the classic golden angle π/τ ≈ 111.25°. Angles are not
    wrapped (θ and θ + 2π are the same spoke).
    """
    if n_tiny < 1:
        raise ValueError(f"The tiny golden angle index must be at least 1, got {n_tiny}.")
    return np.pi / (GOLDEN_RATIO + n_tiny - 1) * np.arange(n_spokes)


def golden_angles(n_spokes: int) -> np.ndarray:
    """θ_n = n · π/τ (≈ 111.246° increment) [rad] (Winkelmann et al. 2007)."""
    return tiny_golden_angles(n_spokes, 1)


def ramlak_density(trajectory: np.ndarray) -> np.ndarray:
    """Ram-Lak density compensation: k-space area per sample [cycles per FOV]².

    ``trajectory`` has shape (..., n_spokes, n_samples, 2) (one frame of full spokes per leading
    index). A sample at radius r on one of n_spokes diameters covers π·|r|·Δr / n_spokes; the
    centre sample covers π(Δr/2)²/n_spokes, Δr being the spacing along the spoke. With these
    weights (1/(Nx·Ny)) · A^H (w · A m) ≈ m. Returns shape (..., n_spokes, n_samples).
    """
    trajectory = np.asarray(trajectory, dtype=float)
    if trajectory.ndim < 3 or trajectory.shape[-1] != 2:
        raise ValueError(
            f"Trajectory must have shape (..., n_spokes, n_samples, 2), got {trajectory.shape}."
        )
    n_spokes, n_samples = trajectory.shape[-3:-1]
    radius = np.linalg.norm(trajectory, axis=-1)
    spacing = np.linalg.norm(trajectory[..., 1, :] - trajectory[..., 0, :], axis=-1)[..., None]
    area = np.pi * radius * spacing / n_spokes
    centre = np.pi * (spacing / 2) ** 2 / n_spokes
    return np.where(radius < spacing / 2, np.broadcast_to(centre, area.shape), area)


def grid_frames(
    data: np.ndarray,
    trajectory: np.ndarray,
    image_shape: Sequence[int],
    combine_coils: bool = False,
) -> np.ndarray:
    """Density-compensated adjoint NUFFT per frame: m ≈ A^H(w · y)/(Nx·Ny).

    ``data`` (frames, coils, n_spokes, n_samples) and ``trajectory``
    (frames, n_spokes, n_samples, 2) [cycles per FOV]; ``image_shape`` (ny, nx). Returns
    (frames, coils, ny, nx), or the root-sum-of-squares (frames, ny, nx) if ``combine_coils``.
    For initial guesses and masks, not for quantification.
    """
    data = np.asarray(data)
    trajectory = np.asarray(trajectory, dtype=float)
    frames, coils, n_spokes, n_samples = data.shape
    if trajectory.shape != (frames, n_spokes, n_samples, 2):
        raise ValueError(
            f"Trajectory of shape {trajectory.shape} does not match data of shape {data.shape}."
        )
    ny, nx = image_shape
    density = ramlak_density(trajectory).reshape(frames, 1, n_spokes * n_samples)
    nufft = NUFFT(trajectory.reshape(frames, -1, 2), (frames, coils, ny, nx))
    images = nufft.adjoint(data.reshape(frames, coils, -1) * density) / (nx * ny)
    return root_sum_of_squares(images, coil_axis=1) if combine_coils else images
