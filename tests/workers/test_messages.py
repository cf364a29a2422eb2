"""Frame blocks of the distributed FᴴF and large arrays out of band in messages (no MPI)."""
import numpy as np
import pytest

from blochmap.workers.partition import contiguous_blocks as frame_blocks
from blochmap.workers.protocol import BUFFER_BYTES, Buffer, Result, Task, attach, buffers_of, detach


@pytest.mark.parametrize("n_frames, n_ranks", [(30, 2), (7, 3), (2, 3), (1, 1)])
def test_frame_blocks_are_contiguous_cover_every_frame_and_differ_by_at_most_one(n_frames,
                                                                                 n_ranks):
    blocks = frame_blocks(n_frames, n_ranks)
    assert len(blocks) == n_ranks
    assert np.array_equal(np.concatenate([np.arange(n_frames)[b] for b in blocks]),
                          np.arange(n_frames))
    sizes = [b.stop - b.start for b in blocks]
    assert max(sizes) - min(sizes) <= 1


def test_large_arrays_are_detached_and_attached_in_order():
    large = np.arange(BUFFER_BYTES // 8, dtype=np.complex64)
    small = np.ones(3)
    task = Task("toeplitz", 1, 5, (large, small, "x", large[::-1]))
    sent, arrays = detach(task)
    assert [type(v) for v in sent.payload] == [Buffer, np.ndarray, str, Buffer]
    assert [b.shape for b in buffers_of(sent)] == [large.shape, large.shape]
    received = attach(sent, [a.copy() for a in arrays])
    assert np.array_equal(received.payload[0], large)
    assert np.array_equal(received.payload[3], large[::-1])
    assert received.payload[1] is small


def test_a_large_result_value_travels_out_of_band_and_small_ones_stay():
    value = np.zeros((4, BUFFER_BYTES), np.float32)
    sent, arrays = detach(Result(1, 2, value))
    assert isinstance(sent.value, Buffer) and sent.value.dtype == value.dtype.str
    assert attach(sent, arrays).value is arrays[0]
    assert detach(Result(1, 2, "bye")) == (Result(1, 2, "bye"), [])
