"""Whole slices spread over the MPI ranks: each rank reconstructs its slices serially.

A multi-slice scan is several independent 2D problems, so the cheapest parallelism is one
slice per rank: nothing is exchanged during the iterations, only the slice's raw data on the
way out and its maps on the way back (for a slice of A acquisitions × C coils × S samples:
8·A·C·S bytes sent, about 4·(4 + 2·C)·ny·nx bytes of maps received).  Slice k goes to rank
k mod size (rank 0 keeps its share and works while the workers do); ranks beyond the slice
count stay idle, so run as many ranks as slices.

The job (a serial reconstruction of one slice) is injected by the service, so this package
does not import the service (dependencies flow service → workers → solver).
"""
from __future__ import annotations

from typing import Callable, Protocol, Sequence


class SliceJob(Protocol):
    """``job(raw, config, fixed)`` → the reconstruction of one slice (picklable result);
    ``fixed``: the slice's measured maps (B1, B0), passed through as the service made them."""

    def __call__(self, raw, config, fixed): ...


def assignment(n_slices: int, size: int) -> list[int]:
    """The rank of every slice: slice k on rank k mod size."""
    return [index % size for index in range(n_slices)]


def run_slices(slices: Sequence, config, fixed_maps: Sequence, *, pool, job: SliceJob) -> list:
    """One result per slice, in order: workers get theirs first, then rank 0 runs its own.

    A failing or silent worker raises :class:`blochmap.workers.pool.WorkerFailure` (pool semantics).
    """
    ranks = assignment(len(slices), pool.size)
    pending = {index: pool.send(rank, "run_slice", 0, (slices[index], config, fixed_maps[index]))
               for index, rank in enumerate(ranks) if rank != 0}
    pool.deliver()  # every worker has its data before rank 0 starts computing
    results = {index: job(slices[index], config, fixed_maps[index])
               for index, rank in enumerate(ranks) if rank == 0}
    for index, sequence in pending.items():
        results[index] = pool.receive(ranks[index], sequence)
    return [results[index] for index in range(len(slices))]


def slice_runner(pool, job: SliceJob | None) -> Callable | None:
    """The runner for :func:`blochmap.service.pipeline.reconstruct_slices`, or None without a job."""
    if job is None or pool is None or pool.size == 1:
        return None
    return lambda slices, config, fixed_maps: run_slices(slices, config, fixed_maps, pool=pool,
                                                         job=job)
