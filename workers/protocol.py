"""Messages between the coordinator (rank 0) and the worker ranks.

The coordinator sends :class:`Task` messages; a worker answers every task that expects an answer
with a :class:`Result` or, if it raised, an :class:`Error`.  Tasks are handled strictly in the
order sent, so answers need no sequence numbers beyond the one carried for checking.

Task kinds and payloads (arrays cover the worker's voxels, in the order of its tiles):

* ``open``: (BlochSetup) → no answer; creates the model ``model`` on the worker.
* ``linearize``: (r1 [1/s], r2 [1/s], b1, tile sizes, off-resonance [rad/s] or None) → signal
  (F, V_w).
* ``jvp``: direction (n_params, V_w) → (F, V_w).
* ``vjp``: residual (F, V_w) → (n_params, V_w).
* ``column_norms``: weights (V_w,) → squared column norms per tile (n_tiles_w, n_params).
* ``sensitivities``: () → ∂s/∂p of the worker's voxels (n_params, F, V_w).
* ``open_normal``: (trajectory block (F_w, n, 2), image block shape (F_w, C, ny, nx), weights
  (F_w, n) or None, spectrum (F_w, 1, 2ny, 2nx) float32 or None) → no answer; creates the
  frame block ``model`` of the distributed FᴴF (workers/fourier.py) on the worker.
* ``open_nufft``: (trajectory block (F_w, n, 2), image block shape (F_w, C, ny, nx), finufft
  tolerance) → no answer; creates the worker's frames of the NUFFT itself (workers/fourier.py
  ``NUFFTBlock``).
* ``nufft_forward``: coil images of the worker's frames (F_w, C, ny, nx) complex128 → their
  data (F_w, C, n).
* ``nufft_adjoint``: data of the worker's frames (F_w, C, n) → Fᴴ of them (F_w, C, ny, nx).
* ``model_forward``: (signals of the worker's frames (F_w, V), M0 (V), support (ny, nx),
  coil maps (C, ny, nx)) → F of its coil images M0·s_f·c_j, (F_w, C, n).
* ``model_adjoint``: (data of the worker's frames (F_w, C, n), their signals (F_w, V) and
  sensitivities (n_params, F_w, V), M0 (V), support, coil maps, c_F) → Dᴴ(c_F·Fᴴ data) summed
  over its frames (ODE gradients, M0 gradient, coil gradient), packed in one vector
  (workers/frames.py ``unpack``).
* ``toeplitz``: coil images of the worker's frames (F_w, C, ny, nx) complex64 → FᴴF of them,
  same shape and type.
* ``load_frames``: (signal (F_w, V), sensitivities (n_params, F_w, V), M0 (V), support
  (ny, nx), coils (C, ny, nx), c_F²) → no answer; the worker's frames of JᴴJ at the current
  Gauss–Newton point (workers/frames.py), kept by its Toeplitz block.
* ``frame_normal``: (ODE directions (n_params, V), dM0 (V), coil images W dĉ (C, ny, nx)) →
  the worker's partial JᴴJ, packed in one vector (workers/frames.py ``unpack``).
* ``subspace_kernels``: (rows of the temporal basis U of the worker's frames (F_w, K), the
  support box's shape (by, bx)) → its share of the subspace kernels Σ_f conj(U_fk) U_fl S_f
  on the box's convolution grid, (K, K, L_y·L_x) complex64, from its spectra re-embedded for
  the box once (solver/subspace.py, solver/fourier.py ``BoxSpectra``).
* ``load_subspace``: (σ (K, V), δ (n_params, K, V), M0 (V), the support on its bounding box
  (by, bx), the worker's coil maps on the box (C_w, by, bx), the box's kernels on its
  convolution grid (K, K, L_y·L_x), c_F², the box (two slices), the image shape (ny, nx), the coil
  weighting's (s, l)) → no answer; the worker's coils of the subspace JᴴJ at the current
  Gauss–Newton point (workers/frames.py).
* ``subspace_normal``: (ODE directions (n_params, V), dM0 (V), the worker's coil coefficients
  dĉ (C_w, ny, nx)) → its partial subspace JᴴJ (ODE and M0 gradients, Wᴴ of its coil
  gradient), packed in one vector (workers/frames.py ``pack``).
* ``subspace_solve``: (the worker's share of the right-hand side b (n_maps + C_w, ny, nx): map
  rows and its coils' rows, α, its share of Q, the penalty (solver/moba.py
  ``HighFrequencyPenalty``) or None, the CG iteration cap and tolerance, the preconditioner or
  None, the step's ``MapRows``, its rank and the rank count) → its coils' rows of the solution
  (C_w, ny, nx); meanwhile every CG iteration exchanges collective sums with the coordinator
  (workers/pool.py ``Pool.sum``, tag SUM; workers/solve.py).
* ``run_slice``: (slice raw data, config, its measured maps) → the whole serial reconstruction of
  one slice on the worker (the job function the service injects, workers/slices.py).
* ``close``: () → no answer; drops the model (sensitivities or Toeplitz block).
* ``shutdown``: (failed: bool) → answered with ``bye``; the worker loop ends.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

MODEL_TASKS = ("linearize", "jvp", "vjp", "column_norms", "sensitivities", "toeplitz",
               "load_frames", "frame_normal", "subspace_kernels", "load_subspace",
               "subspace_normal", "subspace_solve", "nufft_forward", "nufft_adjoint",
               "model_forward", "model_adjoint")
"""Tasks answered by a model method of the same name."""
OPEN_TASKS = ("open", "open_normal", "open_nufft")
"""Tasks creating a model on the worker (from the factory of the same name, workers/pool.serve)."""
JOB_TASKS = ("run_slice",)
"""Tasks answered by the job function of the same name (workers/pool.serve)."""
TASKS = (*OPEN_TASKS, "close", "shutdown", *MODEL_TASKS, *JOB_TASKS)
UNANSWERED = (*OPEN_TASKS, "close", "load_frames", "load_subspace")
"""Tasks the coordinator does not wait for."""


@dataclass(frozen=True)
class Task:
    """A request from the coordinator: ``kind`` (see :data:`TASKS`) for model ``model``."""

    kind: str
    model: int
    sequence: int
    payload: tuple = ()

    def __post_init__(self) -> None:
        if self.kind not in TASKS:
            raise ValueError(f"unknown task kind {self.kind!r}; choose one of {TASKS}")


@dataclass(frozen=True)
class Result:
    """A worker's answer to task ``sequence``."""

    rank: int
    sequence: int
    value: object = None


@dataclass(frozen=True)
class Error:
    """A worker's failure while handling task ``sequence`` of kind ``kind``.

    ``cause`` is one line (exception type and message); ``details`` the worker's traceback.
    """

    rank: int
    sequence: int
    kind: str
    cause: str
    details: str = ""

    def describe(self) -> str:
        """One sentence for the user naming the rank and the cause."""
        return f"rank {self.rank} failed during {self.kind}: {self.cause}"


BUFFER_BYTES = 16384
"""Arrays of at least this many bytes travel as raw MPI buffers after their (pickled) message."""


@dataclass(frozen=True)
class Buffer:
    """Placeholder in a message for an array sent right after it as a raw MPI buffer."""

    shape: tuple
    dtype: str


def _is_large_array(value) -> bool:
    return (isinstance(value, np.ndarray) and not value.dtype.hasobject
            and value.nbytes >= BUFFER_BYTES)


def detach(message):
    """(message with its large arrays replaced by :class:`Buffer`, those arrays in order).

    Large arrays are the items of a :class:`Task` payload and the value of a :class:`Result`;
    pickling them would copy them twice more than a raw MPI buffer does.
    """
    def placeholder(value):
        return Buffer(value.shape, value.dtype.str) if _is_large_array(value) else value
    if isinstance(message, Task):
        arrays = [np.ascontiguousarray(v) for v in message.payload if _is_large_array(v)]
        return replace(message, payload=tuple(map(placeholder, message.payload))), arrays
    if isinstance(message, Result) and _is_large_array(message.value):
        return replace(message, value=placeholder(message.value)), [
            np.ascontiguousarray(message.value)]
    return message, []


def buffers_of(message) -> list:
    """The :class:`Buffer` placeholders of a received message, in order."""
    if isinstance(message, Task):
        return [v for v in message.payload if isinstance(v, Buffer)]
    return [message.value] if isinstance(message, Result) and isinstance(message.value,
                                                                         Buffer) else []


def attach(message, arrays: list):
    """Put the received ``arrays`` back in place of the placeholders of ``message``."""
    if not arrays:
        return message
    if isinstance(message, Task):
        remaining = iter(arrays)
        return replace(message, payload=tuple(next(remaining) if isinstance(v, Buffer) else v
                                              for v in message.payload))
    return replace(message, value=arrays[0])


def payload_bytes(value) -> int:
    """Bytes of the arrays in a payload (what a message moves, ignoring pickle framing)."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, (tuple, list)):
        return sum(payload_bytes(item) for item in value)
    return 0


def round_trip(pool, kind: str, model: int, payload, local, stats, deliver: bool = True) -> list:
    """One coordinator round, the only send–compute–receive loop: task ``kind`` of ``model``
    goes to every worker with ``payload(rank)`` (a tuple), ``local()`` computes rank 0's own
    share meanwhile, and the answers come back in rank order: [local, rank 1, …].

    ``deliver`` completes the sends before the local share (large blocks reach the workers
    first); without it they complete while the answers are awaited.  ``stats`` (a mapping of
    floats, e.g. ``defaultdict(float)``) gains calls, seconds, send_seconds, local_seconds,
    receive_seconds, bytes_sent and bytes_received."""
    start = time.perf_counter()
    sequences = {}
    for rank in pool.workers:
        message = payload(rank)
        stats["bytes_sent"] += payload_bytes(message)
        sequences[rank] = pool.send(rank, kind, model, message)
    if deliver:
        pool.deliver()
    local_start = time.perf_counter()
    stats["send_seconds"] += local_start - start
    answers = [local()]
    receive_start = time.perf_counter()
    stats["local_seconds"] += receive_start - local_start
    for rank in pool.workers:
        answers.append(pool.receive(rank, sequences[rank]))
        stats["bytes_received"] += payload_bytes(answers[-1])
    stats["receive_seconds"] += time.perf_counter() - receive_start
    stats["calls"] += 1
    stats["seconds"] += time.perf_counter() - start
    return answers


def summed(answers: list) -> np.ndarray:
    """The arrays of a :func:`round_trip` added in rank order (the same bits for any timing),
    into the first: rank 0's own answer, an array its ``local()`` made for the round."""
    total = answers[0]
    for answer in answers[1:]:
        total += answer
    return total
