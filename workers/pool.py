"""The MPI pool: coordinator side (rank 0) and the worker loop (ranks > 0).

The only module that imports mpi4py.  Messages (workers/protocol.py) travel pickled over a
duplicate of COMM_WORLD, their large arrays (≥ ``protocol.BUFFER_BYTES``) right after them as
raw MPI buffers (no pickling copies); a second duplicate carries heartbeats: every rank's
background thread sends one every :data:`HEARTBEAT_INTERVAL` seconds to its peers (the
coordinator to every worker, a worker to the coordinator), so a waiting rank can tell a busy
peer from a dead one.  Waits shorter than :data:`SPIN_SECONDS` poll without sleeping.

Collective sums (:meth:`Pool.sum` on rank 0, :class:`WorkerSum` on the workers; the inner CG
that all ranks run together, workers/solve.py) travel as raw complex128 buffers with their own
tag through rank 0, which adds the parts in rank order and sends every worker the total.

Failure semantics:

* a worker that raises answers with an :class:`~blochmap.workers.protocol.Error`; the coordinator raises
  :class:`WorkerFailure` naming the rank and the cause, then shuts every worker down (exit 1);
* a peer silent (no message, no heartbeat) for ``timeout`` seconds is taken as dead: the
  coordinator raises :class:`WorkerFailure` and aborts the job after reporting it; a worker whose
  coordinator fell silent reports it and aborts the job (``MPI_Abort``);
* inside a collective sum, a worker's error answer reaches the coordinator in place of the
  worker's part (:class:`WorkerFailure`), and a task reaching a worker in place of the total
  (the coordinator gave up and shuts down) makes the worker drop the computation
  (:class:`Abandoned`, answered as an error the coordinator discards);
* nothing blocks without a deadline: receives poll ``Iprobe``/``Test``, sends are ``isend``
  completed while polling (``Link.deliver`` waits for them, with the same silence limit).

Environment: ``BLOCHMAP_MPI_TIMEOUT`` [s] overrides the default silence limit;
``BLOCHMAP_TEST_FAIL_RANK=r`` makes worker r raise in its first ``linearize`` and
``BLOCHMAP_TEST_KILL_RANK=r`` makes it kill itself there, ``BLOCHMAP_TEST_STOP_RANK=r`` stop
itself (SIGSTOP, continued 10 s later: alive for the launcher, silent for its peers) — for the failure tests;
``BLOCHMAP_TEST_FAIL_TASK=kind`` moves the injection from ``linearize`` to that task kind.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import traceback

import numpy as np

from blochmap.workers.protocol import (JOB_TASKS, MODEL_TASKS, OPEN_TASKS, UNANSWERED, Error, Result, Task,
                              attach, buffers_of, detach)

COORDINATOR = 0
HEARTBEAT_INTERVAL = 0.5  #: seconds between heartbeats
DEFAULT_TIMEOUT = 30.0  #: seconds of silence after which a peer counts as dead
TIMEOUT_ENV = "BLOCHMAP_MPI_TIMEOUT"
FAIL_ENV = "BLOCHMAP_TEST_FAIL_RANK"
KILL_ENV = "BLOCHMAP_TEST_KILL_RANK"
STOP_ENV = "BLOCHMAP_TEST_STOP_RANK"
FAIL_TASK_ENV = "BLOCHMAP_TEST_FAIL_TASK"
TASK_TAG, ANSWER_TAG, HEARTBEAT_TAG, DATA_TAG, SUM_TAG = 11, 12, 13, 14, 15
_LAUNCHER_VARIABLES = ("PMI_RANK", "PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE")


class WorkerFailure(RuntimeError):
    """A rank failed or fell silent; ``str(error)`` is one sentence naming rank and cause."""


class PeerLost(WorkerFailure):
    """A peer sent nothing (not even a heartbeat) within the timeout."""


class Abandoned(RuntimeError):
    """A worker waiting inside a collective sum got a new task instead: the coordinator left
    the collective computation (it failed); the worker drops it and handles the task."""


def launched_by_mpi(environ=None) -> bool:
    """True when an MPI launcher (mpiexec, srun with PMI) started this process."""
    environ = os.environ if environ is None else environ
    return any(name in environ for name in _LAUNCHER_VARIABLES)


def timeout_from_environment(default: float = DEFAULT_TIMEOUT) -> float:
    """Silence limit [s] from ``BLOCHMAP_MPI_TIMEOUT`` (positive number) or the default."""
    text = os.environ.get(TIMEOUT_ENV)
    if not text:
        return default
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{TIMEOUT_ENV} must be a positive number of seconds, "
                         f"got {text!r}") from None
    if not value > 0:
        raise ValueError(f"{TIMEOUT_ENV} must be a positive number of seconds, got {text!r}")
    return value


SPIN_SECONDS = 0.03
"""Waits shorter than this poll without sleeping (a sleep costs ≥ 0.1 ms, a CG or FISTA iteration has
six message hops of a few ms)."""


def _pause(waited: float) -> None:
    """Pause between polls after ``waited`` seconds of waiting: none for :data:`SPIN_SECONDS`
    (gaps between inner iterations), then 1 ms, 5 ms after 0.5 s (idle ranks cost ~1 % of a core)."""
    if waited >= SPIN_SECONDS:
        time.sleep(1e-3 if waited < 0.5 else 5e-3)


class _Heartbeat(threading.Thread):
    """Background thread sending an empty message to every peer each ``interval`` seconds."""

    def __init__(self, comm, peers, interval: float):
        super().__init__(name="blochmap-heartbeat", daemon=True)
        self.comm, self.peers, self.interval = comm, tuple(peers), interval
        self._stopping = threading.Event()
        self._requests = []

    def run(self) -> None:
        while not self._stopping.wait(self.interval):
            self._requests = [r for r in self._requests if not r.Test()]
            self._requests += [self.comm.isend(None, dest=peer, tag=HEARTBEAT_TAG)
                               for peer in self.peers]

    def stop(self) -> None:
        self._stopping.set()
        self.join()


class Link:
    """Point-to-point messages with deadlines between this rank and its peers."""

    def __init__(self, comm, heartbeat_comm, timeout: float):
        from mpi4py import MPI

        self._mpi = MPI  # looked up once: _progress runs on every poll
        self.comm, self.heartbeat_comm, self.timeout = comm, heartbeat_comm, timeout
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        self._pending = []
        self._last_seen = {}
        peers = range(1, self.size) if self.rank == COORDINATOR else (COORDINATOR,)
        self._heartbeat = _Heartbeat(heartbeat_comm, peers, HEARTBEAT_INTERVAL)
        self._heartbeat.start()

    def post(self, dest: int, message, tag: int) -> None:
        """Send without blocking; completion is driven by later polling.

        Large arrays of the message follow it as raw buffers (protocol ``detach``).
        """
        message, arrays = detach(message)
        self._pending.append((self.comm.isend(message, dest=dest, tag=tag), dest, None))
        self._pending += [(self.comm.Isend(array, dest=dest, tag=DATA_TAG), dest, array)
                          for array in arrays]
        self._progress()

    def deliver(self) -> None:
        """Wait until every posted send has completed; :class:`PeerLost` if a peer fell silent.

        MPI moves a large message only while both sides call into MPI, so a rank about to
        compute for a while delivers first.
        """
        for dest in sorted({sent[1] for sent in self._pending}):
            self._wait_for(lambda: all(sent[1] != dest for sent in self._pending), dest)

    def receive(self, source: int, tag: int):
        """The next message from ``source`` (arrays attached); :class:`PeerLost` after silence."""
        self._wait_for(lambda: self.comm.Iprobe(source=source, tag=tag), source)
        message = self.comm.recv(source=source, tag=tag)
        arrays = []
        for buffer in buffers_of(message):
            arrays.append(np.empty(buffer.shape, np.dtype(buffer.dtype)))
            request = self.comm.Irecv(arrays[-1], source=source, tag=DATA_TAG)
            self._wait_for(request.Test, source)
        return attach(message, arrays)

    def post_array(self, dest: int, array: np.ndarray, tag: int) -> None:
        """Send a complex128 vector as one raw buffer (no pickling), without blocking."""
        array = np.ascontiguousarray(array, np.complex128)
        self._pending.append((self.comm.Isend(array, dest=dest, tag=tag), dest, array))

    def receive_array(self, source: int, tag: int, other_tag: int):
        """The next complex128 vector (:meth:`post_array`) with ``tag`` from ``source``, or None
        when a message with ``other_tag`` from it comes first (that one stays queued)."""
        status = self._mpi.Status()

        def arrived():
            return (self.comm.Iprobe(source=source, tag=tag, status=status)
                    or self.comm.Iprobe(source=source, tag=other_tag))
        self._wait_for(arrived, source)
        if not self.comm.Iprobe(source=source, tag=tag, status=status):
            return None
        out = np.empty(status.Get_count(self._mpi.BYTE) // 16, np.complex128)
        self.comm.Recv(out, source=source, tag=tag)
        return out

    def _wait_for(self, ready, source: int) -> None:
        """Poll ``ready()`` until True; :class:`PeerLost` after ``timeout`` of silence."""
        start = time.monotonic()
        while True:
            if ready():
                self._last_seen[source] = time.monotonic()
                return
            self._progress()
            now = time.monotonic()
            silent = now - max(start, self._last_seen.get(source, start))
            if silent > self.timeout:
                raise PeerLost(f"rank {source} sent nothing for {silent:.0f} s "
                               f"(killed or hung); giving up")
            _pause(now - start)

    def _progress(self) -> None:
        """Complete finished sends and note heartbeats received."""
        if self._pending:
            self._pending = [sent for sent in self._pending if not sent[0].Test()]
        any_source = self._mpi.ANY_SOURCE
        while self.heartbeat_comm.Iprobe(source=any_source, tag=HEARTBEAT_TAG):
            status = self._mpi.Status()
            self.heartbeat_comm.recv(source=any_source, tag=HEARTBEAT_TAG, status=status)
            self._last_seen[status.Get_source()] = time.monotonic()

    def flush(self, seconds: float) -> bool:
        """Wait up to ``seconds`` for posted sends to complete; False if some did not."""
        start = time.monotonic()
        while self._pending and time.monotonic() < start + seconds:
            self._progress()
            _pause(time.monotonic() - start)
        return not self._pending

    def close(self) -> None:
        """Stop the heartbeat thread and drain what it left."""
        self._heartbeat.stop()
        self._progress()

    def abort(self, code: int = 1) -> None:
        """End every rank of the job (last resort when a peer is dead or hung)."""
        sys.stderr.flush()
        sys.stdout.flush()
        self.comm.Abort(code)


class Pool:
    """Coordinator side: sends tasks to the workers and collects their answers."""

    def __init__(self, link: Link):
        self.link = link
        self.size = link.size
        self.failed = False
        self.lost = False
        self._sequence = 0
        self._models = 0

    @property
    def workers(self) -> range:
        """Worker ranks (1 … size−1)."""
        return range(1, self.size)

    def new_model_id(self) -> int:
        """A fresh id for a distributed model."""
        self._models += 1
        return self._models

    def send(self, rank: int, kind: str, model: int, payload: tuple = ()) -> int:
        """Post a task to ``rank``; returns its sequence number."""
        self._sequence += 1
        self.link.post(rank, Task(kind, model, self._sequence, payload), TASK_TAG)
        return self._sequence

    def deliver(self) -> None:
        """Wait until the posted tasks have reached their workers (see :meth:`Link.deliver`)."""
        try:
            self.link.deliver()
        except PeerLost:
            self.failed = self.lost = True
            raise

    def receive(self, rank: int, sequence: int):
        """The value answered by ``rank`` for task ``sequence``; raises :class:`WorkerFailure`."""
        try:
            answer = self.link.receive(rank, ANSWER_TAG)
        except PeerLost:
            self.failed = self.lost = True
            raise
        if isinstance(answer, Error):
            self.failed = True
            raise WorkerFailure(answer.describe())
        if not isinstance(answer, Result) or answer.sequence != sequence:
            self.failed = True
            raise WorkerFailure(f"rank {rank} answered out of order (protocol error)")
        return answer.value

    def sum(self, values: np.ndarray) -> np.ndarray:
        """The coordinator's side of a collective sum (:class:`WorkerSum`): ``values`` of
        every rank added in rank order, the total sent back to every worker, so all ranks
        hold the same bits.  A worker that fails meanwhile raises :class:`WorkerFailure`."""
        total = np.array(values, np.complex128)
        for rank in self.workers:
            try:
                part = self.link.receive_array(rank, SUM_TAG, ANSWER_TAG)
            except PeerLost:
                self.failed = self.lost = True
                raise
            if part is None:  # an answer instead: the worker's solve failed
                self.receive(rank, -1)  # raises WorkerFailure for an Error
                self.failed = True
                raise WorkerFailure(f"rank {rank} left a collective sum (protocol error)")
            total += part
        for rank in self.workers:
            self.link.post_array(rank, total, SUM_TAG)
        return total

    def close(self, status: int = 0) -> None:
        """Shut every worker down with exit ``status`` (1 after a worker failed); abort if one
        does not answer."""
        code = 1 if self.failed else status
        for rank in self.workers:
            self.send(rank, "shutdown", 0, (code,))
        for rank in self.workers:
            if not self._await_bye(rank):
                self.lost = True
        self.link.flush(self.link.timeout)
        self.link.close()
        if self.lost:
            print("blochmap: aborting the MPI job (a rank stopped answering)", file=sys.stderr)
            self.link.abort(1)

    def _await_bye(self, rank: int) -> bool:
        """Discard answers still in flight from ``rank`` until its ``bye``; False if silent."""
        if self.lost:
            return False
        try:
            while True:
                answer = self.link.receive(rank, ANSWER_TAG)
                if isinstance(answer, Result) and answer.value == "bye":
                    return True
        except PeerLost:
            return False


class WorkerSum:
    """A worker's side of :meth:`Pool.sum`: ``sum(values)`` posts this rank's values to the
    coordinator and returns the total of all ranks (the same bits on every rank).  A task
    arriving instead of the total means the coordinator left: :class:`Abandoned`."""

    def __init__(self, link: Link):
        self.link = link

    def sum(self, values: np.ndarray) -> np.ndarray:
        self.link.post_array(COORDINATOR, values, SUM_TAG)
        try:
            total = self.link.receive_array(COORDINATOR, SUM_TAG, TASK_TAG)
        except PeerLost as lost:
            print(f"blochmap: error: rank {self.link.rank}: coordinator lost ({lost}); "
                  f"aborting", file=sys.stderr)
            self.link.abort(1)
        if total is None:
            raise Abandoned("the coordinator left the collective sum")
        return total


def serve(link: Link, factories: dict) -> int:
    """Worker loop: handle tasks until shutdown; the exit status the coordinator sends (0, 1
    if the job failed, 2 when it stopped on bad input).

    ``factories[kind](*payload)`` builds the per-rank model of an ``open`` or ``open_normal``
    task (methods named as in MODEL_TASKS), or computes the answer of a JOB_TASKS task.
    """
    models = {}
    while True:
        try:
            task = link.receive(COORDINATOR, TASK_TAG)
        except PeerLost as lost:
            print(f"blochmap: error: rank {link.rank}: coordinator lost ({lost}); aborting",
                  file=sys.stderr)
            link.abort(1)
        if task.kind == "shutdown":
            link.post(COORDINATOR, Result(link.rank, task.sequence, "bye"), ANSWER_TAG)
            link.flush(link.timeout)
            return int(task.payload[0])  # the coordinator's exit status
        try:
            answer = Result(link.rank, task.sequence, _handle(task, models, factories, link.rank))
        except Exception as error:  # reported to the coordinator, which tells the user
            cause = f"{type(error).__name__}: {error}"
            answer = Error(link.rank, task.sequence, task.kind, cause, traceback.format_exc())
        if task.kind not in UNANSWERED or isinstance(answer, Error):
            link.post(COORDINATOR, answer, ANSWER_TAG)


def _handle(task: Task, models: dict, factories: dict, rank: int):
    """Run one task on this worker's models."""
    if task.kind in OPEN_TASKS:
        models[task.model] = factories[task.kind](*task.payload)
        return None
    if task.kind == "close":
        models.pop(task.model, None)
        return None
    if task.kind == os.environ.get(FAIL_TASK_ENV, "linearize"):
        _injected_failure(rank)
    if task.kind in JOB_TASKS:
        if task.kind not in factories:
            raise ValueError(f"this worker was started without a {task.kind!r} job")
        return factories[task.kind](*task.payload)
    if task.kind not in MODEL_TASKS:
        raise ValueError(f"unexpected task {task.kind!r}")
    return getattr(models[task.model], task.kind)(*task.payload)


def _injected_failure(rank: int) -> None:
    """Failure injection for the tests (see the module docstring)."""
    if os.environ.get(KILL_ENV) == str(rank):
        os.kill(os.getpid(), signal.SIGKILL)
    if os.environ.get(STOP_ENV) == str(rank):
        # continued 10 s later, long after the coordinator has noticed the silence: a stopped
        # process ignores the launcher's SIGTERM after MPI_Abort, which hung mpiexec at times
        subprocess.Popen(["sh", "-c", f"sleep 10; kill -CONT {os.getpid()}"],
                         start_new_session=True)
        os.kill(os.getpid(), signal.SIGSTOP)
    if os.environ.get(FAIL_ENV) == str(rank):
        raise RuntimeError(f"injected failure ({FAIL_ENV}={rank})")


def connect(timeout: float | None = None) -> Link:
    """Join the MPI job: duplicate COMM_WORLD for tasks and heartbeats (collective)."""
    from mpi4py import MPI

    world = MPI.COMM_WORLD
    comm, heartbeat_comm = world.Dup(), world.Dup()
    return Link(comm, heartbeat_comm, timeout_from_environment() if timeout is None else timeout)
