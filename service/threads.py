"""Threads per MPI rank: the ranks of one node share its cores.

Started by an MPI launcher (``mpiexec -n N``, ``srun``), every rank would otherwise run
OpenBLAS and OpenMP (finufft) with one thread per core, N × cores threads on the node, and
OpenBLAS's idle threads spin: measured on 2 cores, 2 ranks, thesis protocol at 192², an inner
iteration took as long on 2 ranks as on 1 (0.13 s).  :func:`share_cores` gives each rank
cores / (ranks on this node) threads (the cores of its CPU affinity: what a batch system leaves
it), unless the user set a thread count.  It must run before
numpy (OpenBLAS) is first imported, hence at the top of :mod:`blochmap.service.cli`.

Without a launcher the libraries keep one thread per core, but OpenBLAS's idle threads go to
sleep at once instead of spinning for 2^28 clock cycles (≈ 0.1 s) after every threaded BLAS
call (:data:`IDLE_TIMEOUT`): the spinning took the core that finufft's OpenMP threads wanted.
Measured on 2 cores, `blochmap reconstruct` of the 32² multi-inversion phantom (300 TRs,
4 coils), three interleaved runs each: 11.8–12.4 s (17–18 s of CPU) with the spinning,
10.4–10.7 s (11.8–12.2 s of CPU) without; at 192² (thesis protocol) 220 s either way, but 411
against 230 s of CPU — a core freed for whatever else the machine runs.
"""
from __future__ import annotations

import os

#: environment variables naming the number of ranks on this node (MPICH/Hydra, Open MPI,
#: MVAPICH, Slurm); the first one set wins
LOCAL_RANKS = ("MPI_LOCALNRANKS", "OMPI_COMM_WORLD_LOCAL_SIZE", "MV2_COMM_WORLD_LOCAL_SIZE",
               "SLURM_NTASKS_PER_NODE")
#: thread counts of the numerical libraries (OpenMP: finufft; OpenBLAS/MKL: numpy, scipy)
THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
IDLE_TIMEOUT = ("OPENBLAS_THREAD_TIMEOUT", "4")
"""OpenBLAS's idle threads spin 2^N clock cycles before they sleep (N clamped to 4…30, 28 by
default, OpenBLAS's blas_server.c); 4 sends them to sleep at once.  A value the user set is
kept."""
WAIT_POLICY = ("OMP_WAIT_POLICY", "PASSIVE")
"""OpenMP threads (finufft's, its own libgomp) that wait for work sleep instead of spinning.
libgomp's default spins up to 300 000 times at every barrier before it sleeps; on cores that
other processes also use, the spinning thread takes the core its partner needs, and a small
NUFFT (a frame of 4 spokes, 32²) took 31–60 ms instead of 0.9 ms (measured with three other
reconstructions on 2 cores; docs/scaling.md, "Threads on a busy machine").  A value the user
set is kept."""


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


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity (what a batch system's cgroup or
    ``taskset`` leaves it), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity on this platform
        return os.cpu_count() or 1


def share_cores(environ=os.environ, cores: int | None = None) -> int:
    """Set each library's thread count to cores / local ranks where the user did not, and
    OpenBLAS's and OpenMP's idle threads to sleep at once (:data:`IDLE_TIMEOUT`,
    :data:`WAIT_POLICY`); returns the threads per rank (the cores when not launched by MPI: no
    thread count is set then)."""
    environ.setdefault(*IDLE_TIMEOUT)
    environ.setdefault(*WAIT_POLICY)
    cores = cores or available_cores()
    ranks = local_ranks(environ)
    threads = max(1, cores // ranks)
    if ranks > 1:
        for name in THREADS:
            environ.setdefault(name, str(threads))
    return threads
