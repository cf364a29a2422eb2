"""The Bloch signal model spread over MPI ranks: a :class:`~blochmap.solver.bloch_model.BlochModel`
like ``BlochSignalModel``, except that the sensitivities of a linearization stay on the ranks
and are valid only until the next one (:class:`DistributedSensitivities`).

The support voxels are split into tiles (workers/partition.py); every rank, the coordinator
included, simulates its tiles with :func:`blochmap.solver.bloch_model.simulate_frames` and keeps their
sensitivities.  ``jvp``/``vjp`` scatter the direction/residual columns of each rank's voxels and
gather the pointwise products; sensitivities never leave their rank (thesis sec. "Derivative
Operator and Its Adjoint": J and Jᴴ are pointwise in the voxels).  ``column_norms`` sums the
per-tile squared norms in tile order, so the reduction does not depend on the rank count.

Per call the coordinator sends, for a worker holding V_w voxels, F frames and P parameters
(complex128, 16 bytes): linearize 3·8·V_w (4·8·V_w with a B0 map) and receives 16·F·V_w; jvp 16·P·V_w → 16·F·V_w;
vjp 16·F·V_w → 16·P·V_w; column_norms 8·V_w → 8·P·(tiles).
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np

from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel
from blochmap.workers.partition import partition
from blochmap.workers.protocol import round_trip


class TileModel:
    """One rank's share: the tiles are simulated one by one (each one CVODE system) and their
    :class:`~blochmap.solver.bloch_model.FrameSensitivities` kept for jvp/vjp."""

    def __init__(self, setup: BlochSetup):
        self.setup = setup
        self._tiles = []
        self._bounds = np.zeros(1, int)

    def linearize(self, r1, r2, b1, tile_sizes, off_resonance=None) -> np.ndarray:
        """Simulate every tile (r1, r2 [1/s], b1 and off-resonance [rad/s, or None] for this
        rank's voxels); signal (F, V_w)."""
        self._bounds = np.concatenate([[0], np.cumsum(tile_sizes, dtype=int)])
        model = BlochSignalModel(self.setup)
        results = [model.linearize(r1[a:b], r2[a:b], b1[a:b],
                                   None if off_resonance is None else off_resonance[a:b])
                   for a, b in zip(self._bounds[:-1], self._bounds[1:])]
        self._tiles = [products for _, products in results]
        return self._columns([signal for signal, _ in results], self.setup.n_frames)

    def jvp(self, direction: np.ndarray) -> np.ndarray:
        """Σ_p ∂s/∂p·d_p per voxel of this rank, (n_params, V_w) → (F, V_w)."""
        return self._columns([tile.jvp(part) for tile, part in self._split(direction)],
                             self.setup.n_frames)

    def vjp(self, residual: np.ndarray) -> np.ndarray:
        """Σ_f conj(∂s_f/∂p)·r_f per voxel of this rank, (F, V_w) → (n_params, V_w)."""
        return self._columns([tile.vjp(part) for tile, part in self._split(residual)],
                             len(self.setup.parameters))

    def sensitivities(self) -> np.ndarray:
        """∂s_f/∂p of this rank's voxels, (n_params, F, V_w)."""
        parts = [products.frame_sensitivities() for products in self._tiles]
        if not parts:
            return np.zeros((len(self.setup.parameters), self.setup.n_frames, 0), complex)
        return np.concatenate(parts, axis=-1)

    def column_norms(self, weights: np.ndarray) -> np.ndarray:
        """Squared weighted column norms of every tile, (n_tiles_w, n_params)."""
        rows = [tile.column_norms(part) ** 2 for tile, part in self._split(weights)]
        return np.array(rows, float).reshape(len(rows), len(self.setup.parameters))

    def _split(self, values: np.ndarray):
        return [(tile, values[..., a:b])
                for tile, a, b in zip(self._tiles, self._bounds[:-1], self._bounds[1:])]

    @staticmethod
    def _columns(parts, rows: int) -> np.ndarray:
        return np.concatenate(parts, axis=-1) if parts else np.zeros((rows, 0), complex)


class DistributedSensitivities:
    """The sensitivities of one :meth:`DistributedBlochModel.linearize`, held on the ranks: valid
    until the model is linearized again (then using them raises, never answers stale)."""

    def __init__(self, model: "DistributedBlochModel", generation: int):
        self.model, self.generation = model, generation
        self._gathered = None

    def _current(self) -> "DistributedBlochModel":
        if self.model.generation != self.generation:
            raise RuntimeError("these sensitivities were replaced by a later linearize() of "
                               "the distributed Bloch model")
        return self.model

    def jvp(self, direction: np.ndarray) -> np.ndarray:
        """Σ_p ∂s/∂p · d_p for d of shape (n_params, V) → (F, V)."""
        return self._current().jvp(direction)

    def vjp(self, residual: np.ndarray) -> np.ndarray:
        """Σ_f conj(∂s_f/∂p) · r_f for r of shape (F, V) → (n_params, V)."""
        return self._current().vjp(residual)

    def column_norms(self, weights: np.ndarray) -> np.ndarray:
        """Weighted column norms, summed per tile in tile order."""
        return self._current().column_norms(weights)

    def frame_sensitivities(self) -> np.ndarray:
        """All ∂s_f/∂p (n_params, F, V), gathered from the ranks once (the subspace and the
        preconditioner of a Gauss–Newton step both use them)."""
        model = self._current()
        if self._gathered is None:
            self._gathered = model.frame_sensitivities()
        return self._gathered


class DistributedBlochModel:
    """``BlochSignalModel`` semantics with the voxels spread over the ranks of ``pool``.

    ``n_tiles`` None: one tile per rank (fastest); a fixed count makes the values independent
    of the number of ranks (bit for bit).  ``stats`` counts, per method, calls, wall seconds,
    seconds of the coordinator's own share ("local") and the array bytes sent and received.
    """

    def __init__(self, setup: BlochSetup, pool, n_tiles: int | None = None):
        self.setup = setup
        self.pool = pool
        self.n_tiles = n_tiles
        self.local = TileModel(setup)
        self.model = pool.new_model_id()
        self.stats = defaultdict(lambda: defaultdict(float))
        self._partition = None
        #: counts the linearizations; :class:`DistributedSensitivities` of an older one raise
        self.generation = 0
        for rank in pool.workers:
            pool.send(rank, "open", self.model, (setup,))

    @property
    def n_frames(self) -> int:
        """Frames per voxel."""
        return self.setup.n_frames

    def linearize(self, r1, r2, b1, off_resonance=None) -> tuple[np.ndarray, DistributedSensitivities]:
        """Simulate on all ranks, keep the sensitivities there: (signals (F, V), a handle to
        the sensitivities); ``off_resonance`` [rad/s] per voxel or None (on resonance)."""
        r1, r2, b1, dw = (np.asarray(v, float) for v in np.broadcast_arrays(
            np.atleast_1d(r1), np.atleast_1d(r2), np.atleast_1d(b1),
            np.atleast_1d(0.0 if off_resonance is None else off_resonance)))
        self._partition = partition(r1.size, self.pool.size, self.n_tiles)
        part = self._partition

        def payload(rank):
            voxels = part.voxels_of(rank)
            return (r1[voxels], r2[voxels], b1[voxels], part.tile_sizes_of(rank),
                    None if off_resonance is None else dw[voxels])
        self.generation += 1  # first: if the exchange fails, older handles are stale too
        signal = self._scatter_gather("linearize", payload, self.n_frames)
        return signal, DistributedSensitivities(self, self.generation)

    def jvp(self, direction: np.ndarray) -> np.ndarray:
        """Σ_p ∂s/∂p · d_p for d of shape (n_params, V) → (F, V)."""
        direction = np.asarray(direction)
        return self._scatter_gather(
            "jvp", lambda rank: (direction[:, self._partition.voxels_of(rank)],), self.n_frames)

    def vjp(self, residual: np.ndarray) -> np.ndarray:
        """Σ_f conj(∂s_f/∂p) · r_f for r of shape (F, V) → (n_params, V)."""
        residual = np.asarray(residual)
        return self._scatter_gather(
            "vjp", lambda rank: (residual[:, self._partition.voxels_of(rank)],),
            len(self.setup.parameters))

    def column_norms(self, weights: np.ndarray) -> np.ndarray:
        """sqrt(Σ_v w_v Σ_f |∂s_f(v)/∂p|²) per parameter, summed per tile in tile order."""
        weights = np.asarray(weights)
        part = self._partition
        squared = self._exchange(
            "column_norms", lambda rank: (weights[part.voxels_of(rank)],))
        per_tile = np.zeros((len(part.tiles), len(self.setup.parameters)))
        for rank, rows in enumerate(squared):
            per_tile[list(part.ranks[rank])] = rows
        return np.sqrt(np.sum(per_tile, axis=0))

    def frame_sensitivities(self) -> np.ndarray:
        """All sensitivities ∂s_f/∂p (n_params, F, V), gathered from the ranks (once per
        Gauss–Newton step, to be redistributed by frames: workers/frames.py)."""
        answers = self._exchange("sensitivities", lambda rank: ())
        out = np.empty((len(self.setup.parameters), self.n_frames, self._partition.n_voxels),
                       complex)
        for rank, values in enumerate(answers):
            out[..., self._partition.voxels_of(rank)] = values
        return out

    def close(self) -> None:
        """Drop the sensitivities on every rank."""
        for rank in self.pool.workers:
            self.pool.send(rank, "close", self.model)
        self.local = TileModel(self.setup)

    def _scatter_gather(self, kind: str, payload, rows: int) -> np.ndarray:
        """Run ``kind`` on every rank's voxels and place the answers in (rows, V)."""
        answers = self._exchange(kind, payload)
        out = np.empty((rows, self._partition.n_voxels), complex)
        for rank, values in enumerate(answers):
            out[:, self._partition.voxels_of(rank)] = values
        return out

    def _exchange(self, kind: str, payload) -> list:
        """Run ``kind`` with ``payload(rank)`` on every rank (rank 0: :class:`TileModel`
        ``self.local``); the answers in rank order."""
        local = getattr(self.local, kind)
        return round_trip(self.pool, kind, self.model, payload, lambda: local(*payload(0)),
                          self.stats[kind], deliver=False)
