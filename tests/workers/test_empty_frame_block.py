"""A rank whose frame block is empty (more ranks than frames, workers/partition.py
``contiguous_blocks``) must still answer JᴴJ with zeros, as ToeplitzBlock.toeplitz does."""
import numpy as np

from blochmap.workers.fourier import ToeplitzBlock
from blochmap.workers.frames import FrameBlock


def test_a_block_without_frames_gives_zero_gradients():
    coils, ny, nx, params = 2, 4, 5, 2
    support = np.ones((ny, nx), bool)
    voxels = int(support.sum())
    toeplitz = ToeplitzBlock(np.zeros((0, 7, 2)), (0, coils, ny, nx))
    block = FrameBlock.at(toeplitz.toeplitz, np.zeros((0, voxels), complex),
                          np.zeros((params, 0, voxels), complex), np.ones(voxels, complex),
                          support, np.ones((coils, ny, nx), complex), 1.0)
    out = block.apply(np.ones((params, voxels), complex), np.ones(voxels, complex),
                      np.ones((coils, ny, nx), complex))
    assert out.shape == ((params + 1) * voxels + coils * ny * nx,) and not np.any(out)
