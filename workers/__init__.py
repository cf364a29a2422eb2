"""Bloch simulation and the normal operator JᴴJ over MPI ranks (coordinator rank 0, workers > 0).

Use from a command::

    with bloch_world() as world:
        if world.is_worker:
            return world.serve()          # ranks > 0: answer tasks until shutdown
        ... reconstruct(raw, config, bloch_factory=world.bloch_factory,
                        normal_factory=world.normal_factory) ...

Without an MPI launcher (plain ``blochmap``) or with one rank, mpi4py is not touched, the Bloch
factory is the single-process :class:`blochmap.solver.bloch_model.BlochSignalModel` and the normal
factory None (the Fourier operator's own Toeplitz normal).  Leaving the block
with an exception shuts the workers down with exit status 1, or 2 for one of
``usage_errors`` (bad input: the status the command itself exits with).
"""
from __future__ import annotations

from contextlib import contextmanager
from functools import partial

from blochmap.solver.bloch_model import BlochSignalModel
from blochmap.workers.pool import WorkerFailure, launched_by_mpi

USAGE_STATUS = 2
"""Exit status of every rank when the coordinator stops on bad input (``usage_errors``)."""

__all__ = ["World", "WorkerFailure", "bloch_world"]


class World:
    """This process's role in the job and the Bloch model and FᴴF factories for rank 0."""

    def __init__(self, link=None, n_tiles: int | None = None, slice_job=None):
        from blochmap.workers import pool

        self.slice_job = slice_job
        self.link = link
        self.rank = 0 if link is None else link.rank
        self.size = 1 if link is None else link.size
        self.pool = pool.Pool(link) if link is not None and self.rank == 0 else None
        self.n_tiles = n_tiles

    @property
    def is_worker(self) -> bool:
        """True on ranks > 0."""
        return self.rank != 0

    @property
    def bloch_factory(self):
        """``factory(setup)`` → Bloch model (distributed when there are several ranks)."""
        if self.pool is None or self.size == 1:
            return BlochSignalModel
        from blochmap.workers.distributed import DistributedBlochModel

        return partial(DistributedBlochModel, pool=self.pool, n_tiles=self.n_tiles)

    @property
    def normal_factory(self):
        """``factory(fourier)`` → FᴴF (and JᴴJ) split by frames over the ranks; None on one rank."""
        if self.pool is None or self.size == 1:
            return None
        from blochmap.workers.fourier import distributed_normal

        return partial(distributed_normal, pool=self.pool)

    @property
    def slice_runner(self):
        """``runner(slices, config, fixed_maps)`` → one result per slice, whole slices spread over
        the ranks (workers/slices.py); None on one rank or without a slice job."""
        from blochmap.workers.slices import slice_runner

        return slice_runner(self.pool, self.slice_job)

    def serve(self) -> int:
        """Worker loop (ranks > 0); returns the exit status (0, or 1 when the job failed)."""
        from blochmap.workers.distributed import TileModel
        from blochmap.workers.fourier import NUFFTBlock, ToeplitzBlock
        from blochmap.workers.pool import WorkerSum, serve

        factories = {"open": TileModel,
                     "open_normal": partial(ToeplitzBlock, summer=WorkerSum(self.link)),
                     "open_nufft": NUFFTBlock}
        if self.slice_job is not None:
            factories["run_slice"] = self.slice_job
        return serve(self.link, factories)

    def close(self, status: int) -> None:
        """Coordinator: shut the workers down (their exit ``status``: 0 when the job went
        well); worker: stop the heartbeat."""
        if self.pool is not None:
            self.pool.close(status)
        elif self.link is not None:
            self.link.close()


@contextmanager
def bloch_world(n_tiles: int | None = None, timeout: float | None = None, slice_job=None,
                usage_errors: tuple = ()):
    """Join the MPI job if launched by one (see the module docstring); yields a :class:`World`.

    ``usage_errors``: exception types of bad input, for which every rank exits with status 2
    (the coordinator's own status for them) instead of 1, so the launcher reports 2.

    ``timeout`` [s]: silence after which a peer counts as dead (default: environment
    ``BLOCHMAP_MPI_TIMEOUT`` or 30 s).  ``slice_job(raw, config, fixed)``: the serial
    reconstruction of one slice, run on every rank for multi-slice data (workers/slices.py).
    """
    if not launched_by_mpi():
        yield World(None, n_tiles, slice_job)
        return
    from blochmap.workers.pool import connect

    world = World(connect(timeout), n_tiles, slice_job)
    try:
        yield world
    except BaseException as error:
        world.close(USAGE_STATUS if isinstance(error, usage_errors) else 1)
        raise
    world.close(0)
