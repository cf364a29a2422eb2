"""Proximal operators of the map regularizers (projection, joint l1-wavelet).

Joint sparsity (Vasanawala et al. 2011; thesis sec. "Undersampled Data"):
R(x) = Σ_r sqrt(Σ_p |w_rp|²) over the detail wavelet coefficients w_rp of the maps p; its prox is
a joint soft-threshold of the coefficient vectors.  An orthogonal wavelet with periodic
extension keeps the prox exact.
"""
from __future__ import annotations

import numpy as np
import pywt

DEFAULT_WAVELET = "db4"


def _levels(shape, wavelet) -> int:
    length = pywt.Wavelet(wavelet).dec_len
    return max(1, min(pywt.dwt_max_level(n, length) for n in shape))


def joint_wavelet_shrink(maps: np.ndarray, threshold: float, wavelet: str = DEFAULT_WAVELET,
                         levels: int | None = None) -> np.ndarray:
    """prox_{threshold·R}(maps) for complex maps of shape (P, ny, nx); returns a new array."""
    if threshold <= 0:
        return maps.copy()
    levels = levels or _levels(maps.shape[-2:], wavelet)
    channels = np.concatenate([maps.real, maps.imag])  # (2P, ny, nx): joint over re/im too
    coefficients = [pywt.wavedec2(c, wavelet, mode="periodization", level=levels)
                    for c in channels]
    arrays = [pywt.coeffs_to_array(c)[0] for c in coefficients]
    _, slices = pywt.coeffs_to_array(coefficients[0])
    stack = np.stack(arrays)
    approximation = slices[0]
    detail = np.ones(stack.shape[1:], bool)
    detail[approximation] = False
    magnitude = np.sqrt(np.sum(stack ** 2, axis=0))
    factor = np.where(detail, np.maximum(1 - threshold / np.maximum(magnitude, 1e-300), 0), 1)
    stack = stack * factor
    rebuilt = [pywt.waverec2(pywt.array_to_coeffs(a, slices, output_format="wavedec2"),
                             wavelet, mode="periodization") for a in stack]
    rebuilt = np.stack(rebuilt)[:, : maps.shape[-2], : maps.shape[-1]]
    count = maps.shape[0]
    return rebuilt[:count] + 1j * rebuilt[count:]


def project_box(values: np.ndarray, lower: float, upper: float, real: bool) -> np.ndarray:
    """Clip to [lower, upper] (real part) and drop the imaginary part when ``real``."""
    if real:
        return np.clip(values.real, lower, upper).astype(values.dtype)
    return values
