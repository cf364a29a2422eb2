"""Split the support voxels into tiles and the tiles into per-rank shares (pure, no MPI).

The Bloch model sees the support voxels as one vector of length V (the row-major order of the
support mask).  A *tile* is the set of voxels one CVODE system integrates together; tile t takes
every K-th voxel starting at t (interleaved), so each tile samples the whole image and tiles cost
about the same.  Ranks receive contiguous blocks of tiles whose sizes differ by at most one tile.

Results depend on the tiling only through CVODE's shared step control within a tile (≈1e-9
relative): with the same tile count K the maps are bit-identical for any number of ranks that
divides the work, and the reductions (column norms) are summed per tile in tile order.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Partition:
    """Voxel tiles and their assignment to ranks.

    Attributes
    ----------
    n_voxels : support voxels V.
    tiles : voxel indices (into 0..V−1) of every tile, in tile order.
    ranks : for every rank, the indices of its tiles (contiguous, in tile order).
    """

    n_voxels: int
    tiles: tuple
    ranks: tuple

    def __post_init__(self) -> None:
        every = np.sort(np.concatenate(self.tiles)) if self.tiles else np.zeros(0, int)
        if not np.array_equal(every, np.arange(self.n_voxels)):
            raise ValueError("tiles must cover every voxel exactly once")
        assigned = sorted(t for share in self.ranks for t in share)
        if assigned != list(range(len(self.tiles))):
            raise ValueError("every tile must belong to exactly one rank")

    @property
    def n_ranks(self) -> int:
        """Number of ranks the tiles are spread over."""
        return len(self.ranks)

    @cached_property
    def _rank_voxels(self) -> tuple:
        return tuple(np.concatenate([self.tiles[t] for t in share]) if share
                     else np.zeros(0, int) for share in self.ranks)

    def voxels_of(self, rank: int) -> np.ndarray:
        """Voxel indices of ``rank``: its tiles concatenated in tile order (computed once)."""
        return self._rank_voxels[rank]

    def tile_sizes_of(self, rank: int) -> tuple:
        """Sizes of the tiles of ``rank`` (how its voxel vector splits into tiles)."""
        return tuple(int(self.tiles[t].size) for t in self.ranks[rank])


def interleaved_tiles(n_voxels: int, n_tiles: int) -> tuple:
    """Tile t = voxels t, t+K, t+2K, … for K = min(n_tiles, V) tiles (sizes differ by ≤ 1)."""
    if n_voxels < 0 or n_tiles < 1:
        raise ValueError("need n_voxels >= 0 and n_tiles >= 1")
    count = max(1, min(n_tiles, n_voxels))
    return tuple(np.arange(t, n_voxels, count) for t in range(count))


def balanced_shares(n_tiles: int, n_ranks: int) -> tuple:
    """Contiguous blocks of tile indices, one per rank, sizes differing by at most one.

    Earlier ranks get the extra tiles; a rank gets no tile when there are more ranks than tiles.
    """
    if n_ranks < 1 or n_tiles < 0:
        raise ValueError("need n_ranks >= 1 and n_tiles >= 0")
    bounds = [(r * n_tiles) // n_ranks for r in range(n_ranks + 1)]
    sizes = np.diff(bounds)[::-1]  # larger blocks first
    starts = np.concatenate([[0], np.cumsum(sizes)])
    return tuple(tuple(range(int(starts[r]), int(starts[r + 1]))) for r in range(n_ranks))


def partition(n_voxels: int, n_ranks: int, n_tiles: int | None = None) -> Partition:
    """Tiles of the V support voxels over ``n_ranks`` ranks.

    ``n_tiles`` None gives one tile per rank (fastest: one CVODE system per rank); a fixed
    ``n_tiles`` (e.g. 6) makes the simulated values independent of the rank count.
    """
    tiles = interleaved_tiles(n_voxels, n_ranks if n_tiles is None else n_tiles)
    return Partition(n_voxels, tiles, balanced_shares(len(tiles), n_ranks))


def contiguous_blocks(n_items: int, n_ranks: int) -> list[slice]:
    """Contiguous slices of ``n_items`` (frames of FᴴF, coils of the subspace JᴴJ), one per
    rank in rank order, sizes differing by at most one (some empty if n_items < n_ranks)."""
    shares = balanced_shares(n_items, n_ranks)
    starts = np.cumsum([0] + [len(share) for share in shares])
    return [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]
