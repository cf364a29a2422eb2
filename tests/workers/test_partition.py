"""Partitioning of support voxels into tiles and of tiles into rank shares (no MPI)."""
import numpy as np
import pytest

from blochmap.workers.partition import Partition, balanced_shares, interleaved_tiles, partition


@pytest.mark.parametrize("n_voxels, n_ranks, n_tiles", [(1, 1, None), (10, 3, None), (953, 2, None),
                                                        (100, 3, 6), (5, 4, 12), (0, 2, None)])
def test_every_voxel_in_exactly_one_tile_of_exactly_one_rank(n_voxels, n_ranks, n_tiles):
    part = partition(n_voxels, n_ranks, n_tiles)
    assert part.n_ranks == n_ranks
    for rank, share in enumerate(part.ranks):  # a rank's voxels are its tiles, in tile order
        expected = [part.tiles[t] for t in share]
        expected = np.concatenate(expected) if expected else np.zeros(0, int)
        assert np.array_equal(part.voxels_of(rank), expected)
    sizes = [len(t) for t in part.tiles]
    assert not sizes or max(sizes) - min(sizes) <= 1


def test_tiles_interleave_and_differ_by_at_most_one_voxel():
    tiles = interleaved_tiles(11, 3)
    assert [t.tolist() for t in tiles] == [[0, 3, 6, 9], [1, 4, 7, 10], [2, 5, 8]]


def test_shares_are_contiguous_and_balanced():
    assert balanced_shares(7, 3) == ((0, 1, 2), (3, 4), (5, 6))
    assert balanced_shares(2, 3) == ((0,), (1,), ())
    sizes = [len(s) for s in balanced_shares(12, 5)]
    assert max(sizes) - min(sizes) <= 1 and sum(sizes) == 12


def test_one_tile_per_rank_by_default_and_fixed_tiles_independent_of_ranks():
    assert len(partition(100, 3).tiles) == 3
    one, three = partition(100, 1, 6), partition(100, 3, 6)
    assert all(np.array_equal(a, b) for a, b in zip(one.tiles, three.tiles))
    assert three.tile_sizes_of(1) == (17, 17)


def test_one_rank_one_tile_keeps_the_voxel_order():
    assert np.array_equal(partition(9, 1).voxels_of(0), np.arange(9))


def test_partition_is_deterministic():
    a, b = partition(500, 3, 12), partition(500, 3, 12)
    assert all(np.array_equal(x, y) for x, y in zip(a.tiles, b.tiles))
    assert a.ranks == b.ranks


def test_invalid_partitions_are_rejected():
    with pytest.raises(ValueError):
        Partition(3, (np.array([0, 1]),), ((0,),))
    with pytest.raises(ValueError):
        Partition(2, (np.array([0, 1]),), ((0,), (0,)))
    with pytest.raises(ValueError):
        interleaved_tiles(5, 0)

