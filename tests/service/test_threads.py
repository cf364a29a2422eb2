"""Threads per MPI rank (service/threads.py)."""
from blochmap.service.threads import IDLE_TIMEOUT, THREADS, WAIT_POLICY, local_ranks, share_cores


def test_two_local_ranks_on_two_cores_get_one_thread_each():
    environ = {"MPI_LOCALNRANKS": "2", "PMI_RANK": "0"}
    assert share_cores(environ, cores=2) == 1
    assert all(environ[name] == "1" for name in THREADS)


def test_a_thread_count_the_user_chose_is_kept():
    environ = {"OMPI_COMM_WORLD_LOCAL_SIZE": "4", "OMP_NUM_THREADS": "3"}
    assert share_cores(environ, cores=16) == 4
    assert environ["OMP_NUM_THREADS"] == "3" and environ["OPENBLAS_NUM_THREADS"] == "4"


def test_without_a_launcher_only_the_idle_spinning_is_stopped():
    environ = {}
    assert share_cores(environ, cores=8) == 8
    assert environ == {"OPENBLAS_THREAD_TIMEOUT": "4", "OMP_WAIT_POLICY": "PASSIVE"}


def test_an_idle_timeout_and_wait_policy_the_user_chose_are_kept():
    environ = {IDLE_TIMEOUT[0]: "20", WAIT_POLICY[0]: "ACTIVE"}
    share_cores(environ, cores=2)
    assert environ[IDLE_TIMEOUT[0]] == "20" and environ[WAIT_POLICY[0]] == "ACTIVE"


def test_slurm_task_counts_and_garbage():
    assert local_ranks({"SLURM_NTASKS_PER_NODE": "2(x3)"}) == 2
    assert local_ranks({"MPI_LOCALNRANKS": "two"}) == 1
    assert local_ranks({"MPI_LOCALNRANKS": "0"}) == 1


def test_the_cores_are_those_of_the_cpu_affinity(monkeypatch):
    """A batch job's cgroup (or taskset) leaves a rank 4 of a node's 64 cores: 2 ranks get 2
    threads each, not 32."""
    import os

    from blochmap.service import threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert threads.available_cores() == 4
    environ = {"MPI_LOCALNRANKS": "2"}
    assert share_cores(environ) == 2 and environ["OMP_NUM_THREADS"] == "2"
    monkeypatch.delattr(os, "sched_getaffinity")
    assert threads.available_cores() == 64
