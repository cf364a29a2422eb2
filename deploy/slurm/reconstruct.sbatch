#!/usr/bin/env bash
# blochmap reconstruction on a Slurm cluster: rank 0 coordinates (I/O, IRGNM-FISTA); every rank
# simulates the Bloch + sensitivity ODEs of its share of the support voxels and applies the
# Gauss-Newton normal operator JᴴJ (D, Toeplitz FᴴF, Dᴴ) to its block of frames.
#
#   sbatch deploy/slurm/reconstruct.sbatch RAW.h5 MAPS.h5 [blochmap reconstruct options...]
#   bash   deploy/slurm/reconstruct.sbatch RAW.h5 MAPS.h5 --steps 2     # locally: mpiexec -n 2
#
# Environment set-up (once per cluster account):
#   python3 -m venv ~/blochmap-venv && . ~/blochmap-venv/bin/activate
#   pip install /path/to/blochmap          # pulls mpi4py and the mpich wheel (bundled mpiexec)
# To use the cluster's own MPI instead of the wheel (needed for InfiniBand across nodes), build
# mpi4py against it: `module load mpich` (or openmpi), then
#   pip install --no-binary=mpi4py --force-reinstall mpi4py && pip uninstall -y mpich
# and launch with srun (PMI from Slurm) — set BLOCHMAP_LAUNCHER="srun --mpi=pmi2" or pmix.
#
# Picking the rank count (docs/scaling.md): the ODE part splits by voxels and JᴴJ by frames, so
# useful ranks ≤ min(support voxels / 200, frames); rank 0's serial share (coil weighting, FISTA
# vector updates, NUFFT once per Gauss-Newton step) bounds the speed-up. One node with 2-16
# ranks is the usual choice.
# Environment knobs: BLOCHMAP_VENV (venv to activate), BLOCHMAP_RANKS (local rank count),
# BLOCHMAP_MPI_TIMEOUT (seconds of silence before a rank counts as dead; default 30).
#
#SBATCH --job-name=blochmap
#SBATCH --nodes=1
#SBATCH --ntasks=4
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=blochmap-%j.log
set -euo pipefail

if [ $# -lt 2 ]; then
    echo "usage: $0 RAW.h5 MAPS.h5 [blochmap reconstruct options...]" >&2
    exit 2
fi
input=$1
output=$2
shift 2

if [ -n "${BLOCHMAP_VENV:-}" ]; then
    # shellcheck disable=SC1091
    . "$BLOCHMAP_VENV/bin/activate"
fi
# One BLAS/OpenMP thread per rank: the ranks are the parallelism.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

if [ -n "${SLURM_JOB_ID:-}" ] && [ -n "${SLURM_NTASKS:-}" ]; then
    # Inside an allocation: srun starts one task per rank on every allocated node; a task that
    # dies takes the step down (--kill-on-bad-exit), blochmap's own heartbeat covers hangs.
    launcher=${BLOCHMAP_LAUNCHER:-srun --kill-on-bad-exit=1}
    # shellcheck disable=SC2086
    exec $launcher blochmap reconstruct "$input" -o "$output" "$@"
fi

# Locally (bash deploy/slurm/reconstruct.sbatch ...): the mpich wheel's mpiexec next to python.
python_bin=$(dirname "$(command -v python)")
mpiexec=${MPIEXEC:-$python_bin/mpiexec}
exec "$mpiexec" -n "${BLOCHMAP_RANKS:-2}" blochmap reconstruct "$input" -o "$output" "$@"
