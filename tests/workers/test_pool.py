"""The MPI pool of workers/pool.py without MPI: pure helpers, and Link/Pool/serve over an
in-process stand-in communicator.

No mpiexec is started and mpi4py is never initialised: ``FakeComm`` implements the few calls the
pool makes (isend/Isend/Iprobe/recv/Irecv/Abort) on thread-safe in-process mailboxes that keep
MPI's non-overtaking order, and the ``from mpi4py import MPI`` inside the pool is answered by a
stand-in module.  A worker rank is a thread running :func:`serve`.
"""
import pickle
import sys
import threading
import time
import types
from collections import defaultdict, deque

import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.workers import pool
from blochmap.workers.pool import (COORDINATOR, DATA_TAG, DEFAULT_TIMEOUT, HEARTBEAT_TAG,
                                   SPIN_SECONDS, TASK_TAG, TIMEOUT_ENV, Link, PeerLost, Pool,
                                   WorkerFailure, launched_by_mpi, serve,
                                   timeout_from_environment)
from blochmap.workers.protocol import BUFFER_BYTES, Error, Result, Task

ANY_SOURCE = -1


class Aborted(Exception):
    """MPI_Abort does not return; the stand-in raises this instead."""


class Status:
    def __init__(self):
        self.source = None

    def Get_source(self):
        return self.source


class Done:
    def Test(self):
        return True


class Never:
    def Test(self):
        return False


class FakeWorld:
    """Mailboxes (communicator, destination, source, tag) → messages in sending order."""

    def __init__(self, size):
        self.size = size
        self.lock = threading.Lock()
        self.boxes = defaultdict(deque)
        self.aborted = []
        self.sent_tags = []

    def comm(self, name, rank, stuck=False):
        return FakeComm(self, name, rank, stuck)


class FakeComm:
    """The communicator calls the pool makes; ``stuck``: isend never completes."""

    def __init__(self, world, name, rank, stuck=False):
        self.world, self.name, self.rank, self.stuck = world, name, rank, stuck

    def Get_rank(self):
        return self.rank

    def Get_size(self):
        return self.world.size

    def _put(self, dest, tag, item):
        with self.world.lock:
            self.world.boxes[self.name, dest, self.rank, tag].append(item)
            self.world.sent_tags.append((self.name, tag))

    def _key(self, source, tag):
        for (name, dest, sender, box_tag), items in self.world.boxes.items():
            if (name == self.name and dest == self.rank and box_tag == tag and items
                    and source in (sender, ANY_SOURCE)):
                return name, dest, sender, box_tag
        return None

    def isend(self, obj, dest, tag):
        if self.stuck:
            return Never()
        self._put(dest, tag, pickle.dumps(obj))
        return Done()

    def Isend(self, array, dest, tag):
        self._put(dest, tag, np.array(array, copy=True))
        return Done()

    def Iprobe(self, source, tag):
        with self.world.lock:
            return self._key(source, tag) is not None

    def recv(self, source, tag, status=None):
        with self.world.lock:
            key = self._key(source, tag)
            assert key is not None, "recv without a message (the pool probes first)"
            item = self.world.boxes[key].popleft()
        if status is not None:
            status.source = key[2]
        return pickle.loads(item)

    def Irecv(self, array, source, tag):
        comm = self

        class Receive:
            def Test(self):
                with comm.world.lock:
                    key = comm._key(source, tag)
                    if key is None:
                        return False
                    array[...] = comm.world.boxes[key].popleft()
                return True
        return Receive()

    def Abort(self, code):
        self.world.aborted.append((self.rank, code))
        raise Aborted(code)


@pytest.fixture(autouse=True)
def no_mpi(monkeypatch):
    """The pool's ``from mpi4py import MPI`` gets a stand-in; no failure injection."""
    monkeypatch.setitem(sys.modules, "mpi4py", types.SimpleNamespace(
        MPI=types.SimpleNamespace(ANY_SOURCE=ANY_SOURCE, Status=Status)))
    for name in (pool.FAIL_ENV, pool.KILL_ENV, pool.STOP_ENV, pool.FAIL_TASK_ENV, TIMEOUT_ENV):
        monkeypatch.delenv(name, raising=False)


def link(world, rank, timeout=5.0, stuck=False):
    return Link(world.comm("tasks", rank, stuck), world.comm("heartbeats", rank), timeout)


# --- pure functions --------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["PMI_RANK", "PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE"])
def test_a_launcher_variable_means_launched_by_mpi(name):
    assert launched_by_mpi({name: "0"})
    assert launched_by_mpi({"PATH": "/usr/bin", name: ""})


def test_no_launcher_variable_means_a_plain_process(monkeypatch):
    assert not launched_by_mpi({})
    assert not launched_by_mpi({"SLURM_JOB_ID": "12", "OMP_NUM_THREADS": "1"})
    for name in ("PMI_RANK", "PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    assert not launched_by_mpi()
    monkeypatch.setenv("PMI_RANK", "3")
    assert launched_by_mpi()  # None: os.environ


def test_timeout_defaults_without_the_variable(monkeypatch):
    assert timeout_from_environment() == DEFAULT_TIMEOUT
    assert timeout_from_environment(7.0) == 7.0
    monkeypatch.setenv(TIMEOUT_ENV, "")
    assert timeout_from_environment(7.0) == 7.0


@pytest.mark.parametrize("text, seconds", [("12.5", 12.5), ("3", 3.0), ("1e-2", 0.01)])
def test_timeout_from_a_positive_number(monkeypatch, text, seconds):
    monkeypatch.setenv(TIMEOUT_ENV, text)
    assert timeout_from_environment() == seconds


@pytest.mark.parametrize("text", ["0", "-5", "nan"])
def test_a_timeout_that_is_not_positive_is_refused_naming_the_variable(monkeypatch, text):
    monkeypatch.setenv(TIMEOUT_ENV, text)
    with pytest.raises(ValueError) as error:
        timeout_from_environment()
    assert_readable(error, TIMEOUT_ENV, "positive", repr(text))


def test_a_timeout_that_is_not_a_number_is_refused_naming_the_variable(monkeypatch):
    monkeypatch.setenv(TIMEOUT_ENV, "soon")
    with pytest.raises(ValueError) as error:
        timeout_from_environment()
    assert_readable(error, TIMEOUT_ENV, "'soon'")


@pytest.mark.parametrize("waited, pause", [(0.0, None), (SPIN_SECONDS * 0.99, None),
                                           (SPIN_SECONDS, 1e-3), (0.49, 1e-3), (0.5, 5e-3),
                                           (60.0, 5e-3)])
def test_pause_spins_then_sleeps_one_then_five_milliseconds(monkeypatch, waited, pause):
    sleeps = []
    monkeypatch.setattr(pool, "time", types.SimpleNamespace(sleep=sleeps.append,
                                                            monotonic=time.monotonic))
    pool._pause(waited)
    assert sleeps == ([] if pause is None else [pause])


# --- Link over the stand-in communicator --------------------------------------------------------

def test_messages_and_their_large_arrays_arrive_in_order():
    """Small values ride in the pickled message, large arrays follow as raw buffers (DATA_TAG);
    the receiver gets equal arrays in place of the placeholders."""
    world = FakeWorld(2)
    coordinator, worker = link(world, 0), link(world, 1)
    try:
        large = np.arange(BUFFER_BYTES // 8 + 5, dtype=float)
        other = (np.arange(BUFFER_BYTES // 16 + 1) * 1j)[::-1]
        first = Task("jvp", 1, 1, (large, np.ones(3), "text", other))
        coordinator.post(1, first, TASK_TAG)
        coordinator.post(1, Task("close", 1, 2), TASK_TAG)
        coordinator.deliver()
        assert [tag for name, tag in world.sent_tags if name == "tasks"].count(DATA_TAG) == 2
        received = worker.receive(COORDINATOR, TASK_TAG)
        assert (received.kind, received.sequence, received.payload[2]) == ("jvp", 1, "text")
        assert np.array_equal(received.payload[0], large)
        assert np.array_equal(received.payload[1], np.ones(3))
        assert np.array_equal(received.payload[3], other)
        assert worker.receive(COORDINATOR, TASK_TAG) == Task("close", 1, 2)
        worker.post(COORDINATOR, Result(1, 1, large * 2), pool.ANSWER_TAG)
        answer = coordinator.receive(1, pool.ANSWER_TAG)
        assert answer.sequence == 1 and np.array_equal(answer.value, large * 2)
    finally:
        coordinator.close()
        worker.close()


def test_a_silent_peer_is_lost_after_the_timeout():
    world = FakeWorld(2)
    coordinator = link(world, 0, timeout=0.2)
    try:
        start = time.monotonic()
        with pytest.raises(PeerLost) as error:
            coordinator.receive(1, pool.ANSWER_TAG)
        elapsed = time.monotonic() - start
        assert 0.2 <= elapsed < 1.5
        assert_readable(error, "rank 1", "sent nothing")
        assert isinstance(error.value, WorkerFailure)
    finally:
        coordinator.close()


def test_heartbeats_keep_a_busy_peer_alive(monkeypatch):
    """A worker computing for 3× the timeout is not lost: its heartbeats arrive meanwhile."""
    monkeypatch.setattr(pool, "HEARTBEAT_INTERVAL", 0.02)
    world = FakeWorld(2)
    coordinator, worker = link(world, 0, timeout=0.4), link(world, 1, timeout=5.0)
    try:
        late = threading.Timer(1.2, lambda: worker.post(COORDINATOR, Result(1, 1, "done"),
                                                        pool.ANSWER_TAG))
        late.start()
        assert coordinator.receive(1, pool.ANSWER_TAG) == Result(1, 1, "done")
        late.join()
        assert ("heartbeats", HEARTBEAT_TAG) in world.sent_tags
    finally:
        coordinator.close()
        worker.close()


def test_sends_that_never_complete_are_reported_not_waited_for_forever():
    world = FakeWorld(3)
    coordinator = link(world, 0, timeout=0.1, stuck=True)
    try:
        coordinator.post(2, Task("close", 1, 1), TASK_TAG)
        assert coordinator.flush(0.05) is False
        with pytest.raises(PeerLost) as error:
            coordinator.deliver()
        assert_readable(error, "rank 2")
    finally:
        coordinator.close()
    healthy = link(world, 0)
    healthy.post(1, Task("close", 1, 1), TASK_TAG)
    assert healthy.flush(0.05) is True
    healthy.close()


def test_close_stops_the_heartbeat_thread():
    world = FakeWorld(2)
    coordinator = link(world, 0)
    assert coordinator._heartbeat.is_alive()
    coordinator.close()
    assert not coordinator._heartbeat.is_alive()


# --- Pool and serve: a worker rank in a thread ----------------------------------------------------

class Scaled:
    """A worker-side model: jvp multiplies by ``factor``, vjp raises."""

    def __init__(self, factor):
        self.factor = factor

    def jvp(self, direction):
        return self.factor * direction

    def vjp(self, residual):
        raise ValueError("bad residual")


class Refused:
    def __init__(self, *payload):
        raise RuntimeError("cannot open")


class Worker:
    """Rank 1 of ``world`` serving in a thread; ``status`` is serve's exit status."""

    def __init__(self, world, factories):
        self.link = link(world, 1)
        self.status = None
        self.thread = threading.Thread(target=self._run, args=(factories,), daemon=True)
        self.thread.start()

    def _run(self, factories):
        try:
            self.status = serve(self.link, factories)
        finally:
            self.link.close()

    def join(self):
        self.thread.join(10)
        assert not self.thread.is_alive()
        return self.status


def test_tasks_are_answered_and_shutdown_ends_the_worker_with_status_zero():
    world = FakeWorld(2)
    coordinator = Pool(link(world, 0))
    worker = Worker(world, {"open": Scaled})
    assert list(coordinator.workers) == [1]
    model = coordinator.new_model_id()
    coordinator.send(1, "open", model, (3.0,))
    direction = np.arange(BUFFER_BYTES // 8, dtype=float)  # a large array: raw buffers
    first = coordinator.send(1, "jvp", model, (direction,))
    second = coordinator.send(1, "jvp", model, (np.ones(2),))
    assert second == first + 1
    assert np.array_equal(coordinator.receive(1, first), 3.0 * direction)
    assert np.array_equal(coordinator.receive(1, second), [3.0, 3.0])
    coordinator.send(1, "close", model)
    coordinator.close()
    assert worker.join() == 0
    assert not coordinator.failed and not world.aborted


def test_a_worker_exception_becomes_a_worker_failure_naming_rank_task_and_cause():
    """The worker keeps serving after an error; the job then ends with status 1."""
    world = FakeWorld(2)
    coordinator = Pool(link(world, 0))
    worker = Worker(world, {"open": Scaled})
    model = coordinator.new_model_id()
    coordinator.send(1, "open", model, (2.0,))
    failing = coordinator.send(1, "vjp", model, (np.ones(2),))
    with pytest.raises(WorkerFailure) as error:
        coordinator.receive(1, failing)
    assert_readable(error, "rank 1 failed during vjp", "ValueError: bad residual")
    assert coordinator.failed and not coordinator.lost
    after = coordinator.send(1, "jvp", model, (np.ones(2),))
    assert np.array_equal(coordinator.receive(1, after), [2.0, 2.0])
    coordinator.close()
    assert worker.join() == 1


def test_a_failed_open_is_reported_with_the_next_answer():
    """``open`` is not answered, unless it fails: its Error is what the next receive gets."""
    world = FakeWorld(2)
    coordinator = Pool(link(world, 0))
    worker = Worker(world, {"open": Refused})
    model = coordinator.new_model_id()
    coordinator.send(1, "open", model, ())
    later = coordinator.send(1, "jvp", model, (np.ones(2),))
    with pytest.raises(WorkerFailure) as error:
        coordinator.receive(1, later)
    assert_readable(error, "rank 1 failed during open", "RuntimeError: cannot open")
    coordinator.close(1)
    assert worker.join() == 1


def test_a_job_task_without_its_job_is_an_error_of_the_worker():
    world = FakeWorld(2)
    coordinator = Pool(link(world, 0))
    worker = Worker(world, {"open": Scaled})
    sequence = coordinator.send(1, "run_slice", 0, ("slice",))
    with pytest.raises(WorkerFailure) as error:
        coordinator.receive(1, sequence)
    assert_readable(error, "run_slice", "without a 'run_slice' job")
    coordinator.close()
    assert worker.join() == 1


def test_a_job_task_is_answered_by_its_job_function():
    world = FakeWorld(2)
    coordinator = Pool(link(world, 0))
    worker = Worker(world, {"run_slice": lambda raw, config: f"maps of {raw} with {config}"})
    sequence = coordinator.send(1, "run_slice", 0, ("slice 3", "defaults"))
    assert coordinator.receive(1, sequence) == "maps of slice 3 with defaults"
    coordinator.close()
    assert worker.join() == 0


# --- Pool against a scripted link ----------------------------------------------------------------

class ScriptedLink:
    """A Link stand-in: ``receive`` returns the scripted answers (or raises them)."""

    def __init__(self, size, answers, timeout=1.0):
        self.size, self.rank, self.timeout = size, 0, timeout
        self.answers = deque(answers)
        self.posted, self.aborted, self.closed = [], [], False

    def post(self, dest, message, tag):
        self.posted.append((dest, message, tag))

    def deliver(self):
        pass

    def receive(self, source, tag):
        answer = self.answers.popleft()
        if isinstance(answer, Exception):
            raise answer
        return answer

    def flush(self, seconds):
        return True

    def close(self):
        self.closed = True

    def abort(self, code=1):
        self.aborted.append(code)


def test_model_ids_and_sequence_numbers_count_up():
    link_ = ScriptedLink(3, [])
    coordinator = Pool(link_)
    assert [coordinator.new_model_id() for _ in range(3)] == [1, 2, 3]
    assert list(coordinator.workers) == [1, 2]
    assert [coordinator.send(rank, "jvp", 1, ()) for rank in (1, 2, 1)] == [1, 2, 3]
    assert [(dest, task.sequence) for dest, task, _ in link_.posted] == [(1, 1), (2, 2), (1, 3)]
    assert all(tag == TASK_TAG for _, _, tag in link_.posted)


def test_an_answer_out_of_order_is_a_protocol_error():
    coordinator = Pool(ScriptedLink(2, [Result(1, 7, "value")]))
    with pytest.raises(WorkerFailure) as error:
        coordinator.receive(1, 6)
    assert_readable(error, "rank 1", "out of order")
    assert coordinator.failed


def test_a_lost_worker_marks_the_pool_and_close_aborts_the_job(capsys):
    link_ = ScriptedLink(3, [PeerLost("rank 2 sent nothing for 30 s"), Result(1, 2, "bye")])
    coordinator = Pool(link_)
    with pytest.raises(PeerLost):
        coordinator.receive(2, 1)
    assert coordinator.failed and coordinator.lost
    coordinator.close()
    shutdowns = [(dest, task.kind, task.payload) for dest, task, _ in link_.posted]
    assert shutdowns == [(1, "shutdown", (True,)), (2, "shutdown", (True,))]
    assert link_.closed and link_.aborted == [1]
    assert "aborting the MPI job" in capsys.readouterr().err


def test_close_discards_answers_in_flight_until_bye():
    link_ = ScriptedLink(2, [Result(1, 3, "late"), Error(1, 4, "jvp", "x"), Result(1, 5, "bye")])
    coordinator = Pool(link_)
    coordinator.close()
    assert not link_.answers and not link_.aborted and link_.closed
    assert link_.posted[0][1].payload == (False,)


def test_a_worker_whose_coordinator_falls_silent_reports_it_and_aborts(capsys):
    class Silent(ScriptedLink):
        def abort(self, code=1):
            super().abort(code)
            raise Aborted(code)
    link_ = Silent(2, [PeerLost("rank 0 sent nothing for 30 s")])
    link_.rank = 1
    with pytest.raises(Aborted):
        serve(link_, {})
    assert link_.aborted == [1]
    message = capsys.readouterr().err.strip()
    assert "\n" not in message and "rank 1: coordinator lost" in message
