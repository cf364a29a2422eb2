"""Threads per MPI rank: the ranks of one node share its cores.

Started by an MPI launcher (``mpiexec -n N``, ``srun``), every rank would otherwise run
OpenBLAS and OpenMP (finufft) with one thread per core, N × cores threads on the node, and
OpenBLAS's idle threads spin: measured on 2 cores, 2 ranks, thesis protocol at 192², an inner
iteration took as long on 2 ranks as on 1 (0.13 s).  :func:`share_cores` gives each rank
cores / (ranks on this node) threads, unless the user set a thread count.  It must run before
numpy (OpenBLAS) is first imported, hence at the top of :mod:`blochmap.service.cli`.
"""
from __future__ import annotations

import os

#: environment variables naming the number of ranks on this node (MPICH/Hydra, Open MPI,
#: MVAPICH, Slurm); the first one set wins
LOCAL_RANKS = ("MPI_LOCALNRANKS", "OMPI_COMM_WORLD_LOCAL_SIZE", "MV2_COMM_WORLD_LOCAL_SIZE",
               "SLURM_NTASKS_PER_NODE")
#: thread counts of the numerical libraries (OpenMP: finufft; OpenBLAS/MKL: numpy, scipy)
THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def local_ranks(environ) -> int:
    """Ranks of this job on this node from the launcher's environment (1 when not launched)."""
    for name in LOCAL_RANKS:
        value = environ.get(name, "")
        if value.split("(")[0].strip().isdigit():  # Slurm may write "2(x3)"
            return max(1, int(value.split("(")[0]))
    return 1


RANKS = ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK", "MV2_COMM_WORLD_RANK")
"""Launcher variables that hold this process's rank in an MPI job (MPICH/Hydra and Slurm's
--mpi=pmi2, Open MPI, PMIx, MVAPICH2).  Slurm's own SLURM_PROCID is not one: ``srun -n 4 blochmap
simulate … -o out_$SLURM_PROCID.h5`` runs four independent jobs."""


def job_rank(environ) -> int:
    """This process's rank in the launcher's job (0 when not launched by one)."""
    for name in RANKS:
        value = environ.get(name, "").strip()
        if value.isdigit():
            return int(value)
    return 0


def share_cores(environ=os.environ, cores: int | None = None) -> int:
    """Set each library's thread count to cores / local ranks where the user did not; returns
    the threads per rank (the cores when not launched by MPI: nothing is set then)."""
    cores = cores or os.cpu_count() or 1
    ranks = local_ranks(environ)
    threads = max(1, cores // ranks)
    if ranks > 1:
        for name in THREADS:
            environ.setdefault(name, str(threads))
    return threads
