"""The model's forward and Jᴴ by frame blocks (workers/fourier.py ``NUFFTBlock.model_forward``
/ ``model_adjoint``, ``FrameSplitNUFFT``) and the kernels cropped per block
(``ToeplitzBlock.subspace_kernels`` with a box), serially: the blocks' answers against the
whole-image operators (the MPI run of the same is tests/workers/mpi_checks.py)."""
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from blochmap.solver.bloch_model import FrameSensitivities
from blochmap.solver.fourier import NUFFT, convolution_grid, crop_spectra
from blochmap.solver.moba import PointwiseDerivative, _splits_frames
from blochmap.solver.subspace import subspace_kernels
from blochmap.workers.fourier import FrameSplitNUFFT, NUFFTBlock, ToeplitzBlock
from blochmap.workers.frames import unpack
from blochmap.workers.partition import contiguous_blocks

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from helpers.pools import SingleRankPool  # noqa: E402

FRAMES, COILS, N, PARAMS = 5, 2, 8, 3


def _complex(rng, *shape):
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


def _trajectory(rng):
    return rng.uniform(-N / 2, N / 2, (FRAMES, 24, 2))


def _pointwise(rng):
    support = np.zeros((N, N), bool)
    support[2:7, 1:6] = True
    voxels = int(support.sum())
    return PointwiseDerivative(_complex(rng, FRAMES, voxels), _complex(rng, voxels), support,
                               _complex(rng, COILS, N, N),
                               FrameSensitivities(_complex(rng, PARAMS, FRAMES, voxels)))


def test_frame_blocks_give_the_forward_and_the_adjoint_of_all_frames():
    rng = np.random.default_rng(0)
    trajectory, pointwise = _trajectory(rng), _pointwise(rng)
    nufft = NUFFT(trajectory, (FRAMES, COILS, N, N))
    data = _complex(rng, FRAMES, COILS, 24)
    scale = 0.7
    forward, total = [], 0
    for block in contiguous_blocks(FRAMES, 3) + [slice(FRAMES, FRAMES)]:  # and an empty one
        part = NUFFTBlock(trajectory[block], (block.stop - block.start, COILS, N, N), 1e-9)
        signal = pointwise.signal[block]
        sensitivity = pointwise.products.frame_sensitivities()[:, block]
        forward.append(part.model_forward(signal, pointwise.m0, pointwise.support,
                                          pointwise.coils))
        total = total + part.model_adjoint(data[block], signal, sensitivity, pointwise.m0,
                                           pointwise.support, pointwise.coils, scale)
    np.testing.assert_array_equal(np.concatenate(forward), nufft(pointwise.coil_images()))
    expected = pointwise.adjoint(scale * nufft.adjoint(data))
    for got, want in zip(unpack(total, PARAMS, pointwise.m0.size, pointwise.coils.shape),
                         expected):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_split_nufft_on_one_rank_and_its_fallback():
    rng = np.random.default_rng(1)
    trajectory, pointwise = _trajectory(rng), _pointwise(rng)
    nufft = NUFFT(trajectory, (FRAMES, COILS, N, N))
    pool = SingleRankPool()
    split = FrameSplitNUFFT(nufft, pool, contiguous_blocks(FRAMES, 1), None,
                            defaultdict(lambda: defaultdict(float)))
    assert _splits_frames(split, pointwise) and not _splits_frames(nufft, pointwise)
    np.testing.assert_array_equal(split.forward_pointwise(pointwise),
                                  nufft(pointwise.coil_images()))
    data = _complex(rng, *nufft.oshape)
    for got, want in zip(split.adjoint_pointwise(data, pointwise, 0.5),
                         pointwise.adjoint(0.5 * nufft.adjoint(data))):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    other = NUFFT(trajectory[:-1], (FRAMES - 1, COILS, N, N))  # not the Bloch frames
    assert not _splits_frames(FrameSplitNUFFT(other, pool, contiguous_blocks(FRAMES - 1, 1),
                                              None, defaultdict(lambda: defaultdict(float))),
                              pointwise)


def test_cropped_kernel_shares_add_up_to_the_cropped_sum():
    rng = np.random.default_rng(2)
    trajectory = _trajectory(rng)
    basis = np.linalg.qr(_complex(rng, FRAMES, 2))[0]
    box = (5, 4)
    blocks = contiguous_blocks(FRAMES, 2) + [slice(FRAMES, FRAMES)]
    whole = ToeplitzBlock(trajectory, (FRAMES, COILS, N, N))
    expected = crop_spectra(subspace_kernels(basis, whole.spectrum).reshape(2, 2, 2 * N, 2 * N),
                            (N, N), box)
    shares = [ToeplitzBlock(trajectory[block], (block.stop - block.start, COILS, N, N))
              .subspace_kernels(basis[block], box) for block in blocks]
    grid = convolution_grid(box)
    assert all(share.shape == (2, 2, grid[0] * grid[1]) for share in shares)
    assert not np.any(shares[-1])  # the block without frames
    np.testing.assert_allclose(sum(shares), expected, rtol=0,
                               atol=1e-5 * np.abs(expected).max())
