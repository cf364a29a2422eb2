"""Messages between the coordinator (rank 0) and the worker ranks.

The coordinator sends :class:`Task` messages; a worker answers every task that expects an answer
with a :class:`Result` or, if it raised, an :class:`Error`.  Tasks are handled strictly in the
order sent, so answers need no sequence numbers beyond the one carried for checking.

Task kinds and payloads (arrays cover the worker's voxels, in the order of its tiles):

* ``open``: (BlochSetup) → no answer; creates the model ``model`` on the worker.
* ``linearize``: (r1 [1/s], r2 [1/s], b1, tile sizes) → signal (F, V_w).
* ``jvp``: direction (n_params, V_w) → (F, V_w).
* ``vjp``: residual (F, V_w) → (n_params, V_w).
* ``column_norms``: weights (V_w,) → squared column norms per tile (n_tiles_w, n_params).
* ``close``: () → no answer; drops the model and its sensitivities.
* ``shutdown``: (failed: bool) → answered with ``bye``; the worker loop ends.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODEL_TASKS = ("linearize", "jvp", "vjp", "column_norms")
"""Tasks answered by a model method of the same name."""
TASKS = ("open", "close", "shutdown", *MODEL_TASKS)
UNANSWERED = ("open", "close")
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


def payload_bytes(value) -> int:
    """Bytes of the arrays in a payload (what a message moves, ignoring pickle framing)."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, (tuple, list)):
        return sum(payload_bytes(item) for item in value)
    return 0
