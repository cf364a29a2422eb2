"""The FFTs of the inner iterations, by ducc0 (the library whose older FFT code numpy.fft and
scipy.fft carry as pocketfft).

The temporal-subspace and Toeplitz convolutions, the coils' Sobolev weighting (even image
sizes; odd ones keep numpy's shifted transforms) and the high-frequency penalty run their FFTs
in every inner iteration (solver/subspace.py, solver/coils.py, solver/moba.py).
ducc0 does them 1.4–2.6× faster than scipy.fft (``python bench/fft.py``: the convolution's
pruned pair of 6–7 × 3 complex64 images on the 240² grid of a 119-pixel box 8.1–10.5 ms
against 11.5–14.6 ms; the 2-D pairs of 3 × 192² images 1.4 against 2.2 ms), so these go
through here, and so does the one-off crop of the Toeplitz spectra to the support's box
(solver/fourier.py ``BoxSpectra``); the spectra themselves keep numpy.
float32 and complex64 stay single precision; anything else is computed in double.
"""
from __future__ import annotations

import ducc0
import numpy as np

#: ducc0's ``inorm`` (0: none, 1: 1/√N, 2: 1/N) of (norm, inverse), numpy's names and meanings
_INORM = {("backward", False): 0, ("backward", True): 2, ("ortho", False): 1,
          ("ortho", True): 1, ("forward", False): 2, ("forward", True): 0}


def transform(x: np.ndarray, axes, inverse: bool = False, norm: str = "backward",
              out: np.ndarray | None = None, workers: int = 1) -> np.ndarray:
    """The DFT of ``x`` over ``axes`` (``inverse``: the inverse DFT), normalised as numpy's
    ``norm`` ("backward", "ortho" or "forward"); ``out`` may be ``x`` itself (in place; for
    a real ``x`` a new array is returned instead) or an array of the same shape and complex
    type that does not overlap it.  ``workers`` < 0 means all cores, as in scipy.fft."""
    if (norm, inverse) not in _INORM:
        raise ValueError(f"unknown FFT normalisation {norm!r}; choose backward, ortho or forward")
    x = np.asarray(x)
    if x.dtype != np.complex64 and x.dtype != np.complex128:
        if out is x:  # a real array cannot hold its own transform: a new one is returned
            out = None
        x = x.astype(np.complex64 if x.dtype == np.float32 else np.complex128)
    if x.size == 0:  # ducc0 refuses empty arrays (e.g. a rank without coils)
        return x.copy() if out is None else out
    # scipy.fft's workers < 0 count back from all cores; ducc0's 0 means all of them
    threads = 0 if workers < 0 else int(workers)
    return ducc0.fft.c2c(x, axes=tuple(axes), forward=not inverse, inorm=_INORM[norm, inverse],
                         out=out, nthreads=threads)


def fft2(x: np.ndarray, norm: str = "backward", workers: int = 1,
         out: np.ndarray | None = None) -> np.ndarray:
    """numpy.fft.fft2 of the last two axes (``out``: as :func:`transform`'s, e.g. ``x``)."""
    return transform(x, (-2, -1), False, norm, out, workers)


def ifft2(x: np.ndarray, norm: str = "backward", workers: int = 1,
          out: np.ndarray | None = None) -> np.ndarray:
    """numpy.fft.ifft2 of the last two axes (``out``: as :func:`transform`'s, e.g. ``x``)."""
    return transform(x, (-2, -1), True, norm, out, workers)


def padded_fft(images: np.ndarray, grid, workers: int = 1) -> np.ndarray:
    """FFT of (..., ny, nx) images zero-padded to (..., L_y, L_x) = ``grid``; the x pass runs
    on the ny non-zero rows only (pruned)."""
    ny, nx = images.shape[-2:]
    grid_y, grid_x = grid
    dtype = np.complex64 if np.result_type(images, np.complex64) == np.complex64 \
        else np.complex128
    out = np.zeros((*images.shape[:-2], grid_y, grid_x), dtype)
    rows = out[..., :ny, :]
    rows[..., :nx] = images
    transform(rows, (-1,), out=rows, workers=workers)
    return transform(out, (-2,), out=out, workers=workers)


def cropped_ifft(transformed: np.ndarray, ny: int, nx: int, workers: int = 1,
                 overwrite: bool = False) -> np.ndarray:
    """Inverse of :func:`padded_fft` cropped to (..., ny, nx); the x pass runs on the ny wanted
    rows only.  ``overwrite``: the column pass runs in place, in ``transformed`` (a temporary
    of the caller's), saving an allocation as large as the padded stack."""
    columns = transform(transformed, (-2,), inverse=True,
                        out=transformed if overwrite else None, workers=workers)
    return transform(columns[..., :ny, :], (-1,), inverse=True, workers=workers)[..., :nx]
