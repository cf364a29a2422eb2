"""The watched-folder service (service/watch.py, docs/watch.md).

Two tiers: the queue's state machine in-process with a fake, instant job runner (settling,
claiming, outcomes, crash recovery, names, status), and end-to-end runs of the real
``blochmap watch`` on a 16×16 phantom with a one-step reconstruction (good, slowly written,
garbage and empty HDF5 files; SIGKILL and SIGTERM during a job).  Every wait is bounded.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from service import io
from service.cli import main
from service.config import load_config
from service.errors import InputError
from service.phantom import PhantomSpec, SequenceSpec, make_phantom
from service.watch import (MAX_ATTEMPTS, ChildRunner, Inbox, JobSpec, RunResult, SettleTracker,
                           Watcher, WatchSettings, free_name, locked, numbered, queue_status,
                           reason_name, reconstruct_command, sidecar_name, stem, toml_text)

FAST = {"steps": 1, "max_inner": 5, "spokes_per_frame": 10}
"""A reconstruction that takes about a second on the 16×16 phantom."""
SLOW = {"steps": 4, "max_inner": 80, "spokes_per_frame": 10}
"""Several seconds: long enough to kill the watcher in the middle of the job."""


class Crash(BaseException):
    """Stands for SIGKILL of the watcher: escapes everything, leaves the state as it is."""


class FakeRunner:
    """Instant jobs: writes tiny valid maps, or fails as `outcome(name)` says."""

    def __init__(self, outcome=lambda name: "ok"):
        self.outcome, self.calls, self.configs = outcome, [], []

    def __call__(self, spec: JobSpec, should_stop, on_start) -> RunResult:
        on_start(os.getpid() + 10**7)  # a pid that does not exist
        self.calls.append(spec)
        self.configs.append(tomllib.loads(spec.config.read_text())["reconstruct"])
        outcome = self.outcome(spec.input.name)
        if outcome in ("ok", "crash-after-maps"):
            write_maps(spec.output, spec.input)
        if outcome.startswith("crash-"):
            raise Crash
        return RunResult(outcome, "" if outcome == "ok" else f"fake {outcome}")


def write_maps(path: Path, source: Path) -> None:
    zeros = np.zeros((2, 2), np.float32)
    io.write_maps(path, {"T1": zeros, "T2": zeros, "M0": zeros.astype(np.complex64),
                         "coils": zeros[None].astype(np.complex64)},
                  {"config": {}, "residual": [1.0], "time_per_step": [0.1],
                   "source": str(source).encode("utf-8", "backslashreplace").decode()})


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def inbox(tmp_path) -> Inbox:
    (tmp_path / "in").mkdir()
    (tmp_path / "out").mkdir()
    return Inbox.open(tmp_path / "in", tmp_path / "out")


def serve(inbox: Inbox, runner, options=None, settle=0.0) -> Watcher:
    """Run a watcher with `runner` until the inbox is empty."""
    watcher = Watcher(inbox, WatchSettings(settle=settle, poll=0.01), options or dict(FAST),
                      runner=runner, log=lambda message: None)
    watcher.run(lambda: False, lambda seconds: None, once=True)
    return watcher


def drop(inbox: Inbox, name: str, content: bytes = b"raw data") -> Path:
    path = inbox.root / name
    path.write_bytes(content)
    old = time.time() - 60
    os.utime(path, (old, old))  # long settled
    return path


# --- names ---------------------------------------------------------------------------------


def test_names_of_outputs_sidecars_and_reasons(tmp_path):
    assert stem("scan.h5") == "scan" and stem("tubes.ismrmrd.h5") == "tubes.ismrmrd"
    assert stem("raw") == "raw" and stem("a.") == "a"
    assert sidecar_name("scan.h5") == "scan.toml" and reason_name("scan.h5") == "scan.reason.txt"
    assert numbered("scan.h5", 0) == "scan.h5" and numbered("scan.h5", 2) == "scan-2.h5"
    (tmp_path / "scan.h5").touch()
    (tmp_path / "scan-1.reason.txt").touch()
    assert free_name(tmp_path, "scan.h5", lambda n: [reason_name(n)]) == "scan-2.h5"


def test_toml_text_round_trips_a_config(tmp_path):
    config = load_config(None, {"steps": 3, "scales": {"R1": 2.0}, "regularization": "wavelet",
                                "coils_file": "a \"quoted\"\nname ü.h5"})
    path = tmp_path / "c.toml"
    path.write_text(toml_text("reconstruct", config.to_dict()), encoding="utf-8")
    assert load_config(str(path)) == config


# --- settling ------------------------------------------------------------------------------


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_settle_waits_until_size_and_mtime_stay_unchanged(tmp_path):
    clock = Clock()
    tracker = SettleTracker(3.0, clock=clock, wall=clock)
    path = tmp_path / "a.h5"
    for second in range(6):  # written every second: never settled
        path.write_bytes(b"x" * (second + 1))
        os.utime(path, (clock.now, clock.now))
        assert tracker.look({"a.h5": path.stat()}) == []
        clock.now += 1.0
    for _ in range(2):
        assert tracker.look({"a.h5": path.stat()}) == []
        clock.now += 1.0
    assert tracker.look({"a.h5": path.stat()}) == ["a.h5"]


def test_a_file_moved_in_with_an_old_mtime_is_taken_on_the_second_look(tmp_path):
    clock = Clock()
    tracker = SettleTracker(3.0, clock=clock, wall=clock)
    path = tmp_path / "a.h5"
    path.write_bytes(b"x")
    os.utime(path, (clock.now - 100, clock.now - 100))
    assert tracker.look({"a.h5": path.stat()}) == []
    clock.now += 0.5
    assert tracker.look({"a.h5": path.stat()}) == ["a.h5"]


# --- outcomes ------------------------------------------------------------------------------


def test_a_good_file_ends_in_done_byte_identical_with_maps_and_log(inbox):
    before = digest(drop(inbox, "scan one.h5", b"\x89HDF fake"))
    runner = FakeRunner()
    serve(inbox, runner)
    assert digest(inbox.done / "scan one.h5") == before
    assert io.read_maps(inbox.outbox / "scan one.maps.h5")["T1"].shape == (2, 2)
    assert (inbox.outbox / "scan one.log").read_text().count("attempt 1 of 2") == 1
    assert [spec.input for spec in runner.calls] == [inbox.processing / "scan one.h5"]
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())


def test_a_bad_file_fails_with_a_one_line_reason_and_the_next_one_still_runs(inbox):
    drop(inbox, "bad.h5")
    drop(inbox, "good.h5")
    serve(inbox, FakeRunner(lambda name: "error" if name == "bad.h5" else "ok"))
    reason = (inbox.failed / "bad.reason.txt").read_text()
    assert reason.count("\n") == 1 and "fake error" in reason and "bad.log" in reason
    assert (inbox.failed / "bad.h5").read_bytes() == b"raw data"
    assert (inbox.done / "good.h5").exists()


def test_a_crashing_job_is_started_twice_then_failed(inbox):
    drop(inbox, "a.h5")
    runner = FakeRunner(lambda name: "crash")
    serve(inbox, runner)
    assert len(runner.calls) == MAX_ATTEMPTS
    assert "crash" in (inbox.failed / "a.reason.txt").read_text()


def test_a_timeout_fails_at_once(inbox):
    drop(inbox, "a.h5")
    runner = FakeRunner(lambda name: "timeout")
    serve(inbox, runner)
    assert len(runner.calls) == 1 and (inbox.failed / "a.h5").exists()


def test_exit_zero_without_valid_maps_is_a_failure(inbox):
    drop(inbox, "a.h5")
    serve(inbox, lambda spec, should_stop, on_start: RunResult("ok"))
    assert "without writing a valid maps file" in (inbox.failed / "a.reason.txt").read_text()


def test_twenty_files_at_once_each_run_once(inbox):
    names = [f"scan{number:02d}.h5" for number in range(20)]
    for name in names:
        drop(inbox, name, name.encode())
    runner = FakeRunner()
    serve(inbox, runner)
    assert sorted(spec.input.name for spec in runner.calls) == names
    assert sorted(p.name for p in inbox.done.iterdir()) == names
    assert all((inbox.done / name).read_bytes() == name.encode() for name in names)
    assert len(list(inbox.outbox.glob("*.maps.h5"))) == 20
    assert queue_status(str(inbox.root))["counts"] == {"pending": 0, "processing": 0,
                                                        "done": 20, "failed": 0}


# --- what is taken and how -----------------------------------------------------------------


def test_dot_files_folders_and_stray_sidecars_stay(inbox):
    drop(inbox, ".partial.h5")
    drop(inbox, "notes.toml")
    (inbox.root / "sub").mkdir()
    drop(inbox, "sub/inner.h5")
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls == []
    assert sorted(p.name for p in inbox.root.iterdir()) == [
        ".blochmap", ".partial.h5", "done", "failed", "notes.toml", "processing", "sub"]


def test_a_sidecar_sets_options_and_travels_with_its_input(inbox):
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", b"[reconstruct]\nsteps = 7\n[job]\ntimeout = 5\n")
    runner = FakeRunner()
    serve(inbox, runner, options={"steps": 2, "max_inner": 3})
    config, timeout = runner.configs[0], runner.calls[0].settings.timeout
    assert (config["steps"], config["max_inner"], timeout) == (7, 3, 5)
    assert (inbox.done / "a.toml").read_bytes() == b"[reconstruct]\nsteps = 7\n[job]\ntimeout = 5\n"


def test_an_invalid_sidecar_fails_its_job_only(inbox):
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", b"[reconstruct]\nsteps = 0\n")
    drop(inbox, "b.h5")
    runner = FakeRunner()
    serve(inbox, runner)
    assert "sidecar 'a.toml'" in (inbox.failed / "a.reason.txt").read_text()
    assert (inbox.failed / "a.toml").exists()
    assert [spec.input.name for spec in runner.calls] == ["b.h5"]


def test_symlinks_are_not_followed_out_of_the_inbox(inbox, tmp_path):
    secret = tmp_path / "secret.h5"
    secret.write_bytes(b"outside")
    (inbox.root / "link.h5").symlink_to(secret)
    drop(inbox, "b.h5")
    evil = tmp_path / "evil.toml"
    evil.write_text("[reconstruct]\nsteps = 99\n")
    (inbox.root / "b.toml").symlink_to(evil)
    runner = FakeRunner()
    serve(inbox, runner)
    assert (inbox.failed / "link.h5").is_symlink() and secret.read_bytes() == b"outside"
    assert "symbolic link" in (inbox.failed / "link.reason.txt").read_text()
    assert [config["steps"] for config in runner.configs] == [FAST["steps"]]
    assert (inbox.root / "b.toml").is_symlink()  # a linked sidecar is never taken


def test_odd_names_are_handled_and_collisions_never_overwrite(inbox):
    odd = ["new\nline.h5", "-o x.h5", "ünïcødé ✓.h5", "a b c", os.fsdecode(b"bad\xffutf8.h5")]
    for name in odd:
        drop(inbox, name, name.encode("utf-8", "surrogateescape"))
    (inbox.done / "-o x.h5").write_bytes(b"earlier")
    write_maps(inbox.outbox / "a b c.maps.h5", Path("earlier"))
    serve(inbox, FakeRunner())
    assert (inbox.done / "-o x.h5").read_bytes() == b"earlier"
    assert (inbox.done / "-o x-1.h5").read_bytes() == b"-o x.h5"
    assert io.read_maps(inbox.outbox / "a b c.maps.h5")["attrs"]["source"] == "earlier"
    assert (inbox.outbox / "a b c-1.maps.h5").exists()
    assert sorted(queue_status(str(inbox.root))["done"]) == sorted(
        ["-o x.h5", "-o x-1.h5", "new\nline.h5", "ünïcødé ✓.h5", "a b c", odd[4]])


def test_a_second_watcher_on_the_same_inbox_is_refused(inbox):
    with locked(inbox):
        with pytest.raises(InputError, match="another blochmap watch"):
            with locked(inbox):
                pass


# --- crash safety --------------------------------------------------------------------------


def crash_during_job(inbox: Inbox, outcome="crash-before-maps") -> None:
    with pytest.raises(Crash):
        serve(inbox, FakeRunner(lambda name: outcome))


def test_after_a_crash_the_job_runs_again_and_completes_once(inbox):
    drop(inbox, "a.h5")
    crash_during_job(inbox)
    assert (inbox.processing / "a.h5").exists()
    runner = FakeRunner()
    serve(inbox, runner)
    assert len(runner.calls) == 1 and (inbox.done / "a.h5").exists()
    assert "attempt 2 of 2" in (inbox.outbox / "a.log").read_text()
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())


def test_a_job_that_crashed_the_watcher_twice_goes_to_failed(inbox):
    drop(inbox, "a.h5")
    crash_during_job(inbox)
    crash_during_job(inbox)
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls == []
    assert "started 2 times" in (inbox.failed / "a.reason.txt").read_text()


def test_a_job_whose_maps_are_complete_is_not_run_again(inbox):
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", b"[reconstruct]\nsteps = 2\n")
    crash_during_job(inbox, "crash-after-maps")
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls == [] and (inbox.done / "a.h5").exists() and (inbox.done / "a.toml").exists()


def test_an_input_in_processing_without_record_is_run(inbox):
    (inbox.processing / "a.h5").write_bytes(b"x")
    runner = FakeRunner()
    serve(inbox, runner)
    assert len(runner.calls) == 1 and (inbox.done / "a.h5").exists()


def test_an_interrupted_finish_is_completed(inbox):
    drop(inbox, "a.h5")
    watcher = Watcher(inbox, WatchSettings(settle=0), {}, runner=FakeRunner(), log=lambda m: 0)
    original = watcher.complete
    watcher.complete = lambda record: (_ for _ in ()).throw(Crash)  # die after the announcement
    with pytest.raises(Crash):
        watcher.run(lambda: False, lambda seconds: None, once=True)
    watcher.complete = original
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls == [] and (inbox.done / "a.h5").exists()


def test_a_stopped_job_stays_in_processing_and_does_not_count(inbox):
    drop(inbox, "a.h5")
    serve(inbox, FakeRunner(lambda name: "stopped"))
    assert (inbox.processing / "a.h5").exists()
    assert queue_status(str(inbox.root))["jobs"]["a.h5"]["attempts"] == 0
    serve(inbox, FakeRunner())
    assert (inbox.done / "a.h5").exists()


# --- the child runner and the status command -----------------------------------------------


def spec_for(tmp_path, timeout=0.0, ranks=1) -> JobSpec:
    return JobSpec(tmp_path / "in.h5", tmp_path / "out.maps.h5", tmp_path / "job.log",
                   tmp_path / "c.toml", WatchSettings(timeout=timeout, ranks=ranks))


def python_command(code):
    return lambda spec: [sys.executable, "-c", code]


def test_child_runner_reports_exit_status_and_last_error(tmp_path):
    spec = spec_for(tmp_path)
    error = ChildRunner(python_command("import sys; print('blochmap: error: bad file'); "
                                       "sys.exit(2)"))(spec, lambda: False, lambda pid: None)
    assert error == RunResult("error", "bad file")
    crash = ChildRunner(python_command("import os; os.kill(os.getpid(), 9)"))(
        spec, lambda: False, lambda pid: None)
    assert crash.status == "crash" and "SIGKILL" in crash.detail


def test_child_runner_stops_on_timeout_and_on_request(tmp_path):
    sleeper = ChildRunner(python_command("import time; time.sleep(60)"), grace=2)
    started = time.monotonic()
    assert sleeper(spec_for(tmp_path, timeout=0.5), lambda: False, lambda pid: None).status \
        == "timeout"
    stop_at = time.monotonic() + 0.5
    assert sleeper(spec_for(tmp_path), lambda: time.monotonic() > stop_at,
                   lambda pid: None).status == "stopped"
    assert time.monotonic() - started < 10


def test_ranks_above_one_run_under_mpiexec_beside_python(tmp_path):
    command = reconstruct_command(spec_for(tmp_path, ranks=3))
    assert Path(command[0]).name == "mpiexec" and command[1:3] == ["-n", "3"]
    assert command[3:7] == [sys.executable, "-m", "service.cli", "reconstruct"]


def test_status_prints_text_and_json(inbox, capsys):
    drop(inbox, "bad.h5")
    serve(inbox, FakeRunner(lambda name: "error"))
    drop(inbox, "next.h5")
    assert main(["status", str(inbox.root), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["pending"] == ["next.h5"] and status["failed"] == ["bad.h5"]
    assert status["counts"] == {"pending": 1, "processing": 0, "done": 0, "failed": 1}
    assert main(["status", str(inbox.root)]) == 0
    text = capsys.readouterr().out
    assert "pending     1" in text and "fake error" in text


def test_watch_refuses_a_bad_configuration(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    (tmp_path / "c.toml").write_text("[watch]\nsettle = -1\n")
    assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "in"),
                 "--config", str(tmp_path / "c.toml")]) == 2
    assert "settle" in capsys.readouterr().err
    assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "in")]) == 2
    assert "must not be INBOX" in capsys.readouterr().err


def test_missing_inbox_and_outbox_are_created(tmp_path):
    inbox = Inbox.open(tmp_path / "a" / "in", tmp_path / "b" / "out")
    assert inbox.processing.is_dir() and inbox.outbox.is_dir()
    (tmp_path / "file").touch()
    with pytest.raises(InputError, match="not a folder"):
        Inbox.open(tmp_path / "file", tmp_path / "out")


# --- end to end: the real `blochmap watch` ------------------------------------------------


@pytest.fixture(scope="module")
def raw_bytes(tmp_path_factory) -> bytes:
    """A 16×16 single-shot phantom, 40 TRs, as ISMRMRD bytes (h5py is imported only to forge the
    empty HDF5 file that blochmap never writes)."""
    raw, _ = make_phantom(PhantomSpec(image_size=16, trajectory="radial-single-shot",
                                      sequence=SequenceSpec(repetitions=40)))
    path = tmp_path_factory.mktemp("raw") / "tubes16.h5"
    io.write_ismrmrd(path, raw)
    return path.read_bytes()


class Service:
    """A `blochmap watch` child process of the test."""

    def __init__(self, tmp_path: Path, *extra: str):
        self.inbox, self.outbox = tmp_path / "in", tmp_path / "out"
        self.inbox.mkdir(exist_ok=True)
        self.outbox.mkdir(exist_ok=True)
        config = tmp_path / "watch.toml"
        config.write_text(toml_text("reconstruct", FAST))
        self.log = open(tmp_path / "watch.log", "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "watch", str(self.inbox), "--out",
             str(self.outbox), "--config", str(config), "--poll", "0.2", *extra],
            stdout=self.log, stderr=subprocess.STDOUT)
        output = tmp_path / "watch.log"
        wait_for(lambda: "watching" in output.read_text(errors="replace")
                 or self.process.poll() is not None, 60, "the watcher to start")

    def stop(self, sig=signal.SIGTERM, within=30.0) -> int:
        self.process.send_signal(sig)
        try:
            return self.process.wait(timeout=within)
        finally:
            self.process.kill()
            self.log.close()


def wait_for(condition, timeout: float, message: str) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, f"timed out after {timeout} s waiting for {message}"
        time.sleep(0.1)


@pytest.fixture
def service_factory(tmp_path):
    started = []

    def start(*extra):
        started.append(Service(tmp_path, *extra))
        return started[-1]

    yield start
    for service in started:
        if service.process.poll() is None:
            service.process.kill()
            service.process.wait(timeout=10)


@pytest.mark.slow
def test_end_to_end_good_garbage_and_empty_hdf5(service_factory, raw_bytes, tmp_path):
    service = service_factory("--settle", "0.5")
    empty = tmp_path / "empty.h5"
    h5py.File(empty, "w").close()  # forged: an HDF5 file without any dataset
    inputs = {"good.h5": raw_bytes, "garbage.h5": b"not a scan\n" * 100,
              "empty.h5": empty.read_bytes()}
    for name, content in inputs.items():
        (tmp_path / f".{name}").write_bytes(content)
        os.rename(tmp_path / f".{name}", service.inbox / name)
    wait_for(lambda: (service.inbox / "done" / "good.h5").exists()
             and len(list((service.inbox / "failed").glob("*.reason.txt"))) == 2, 90, "jobs")
    assert service.process.poll() is None  # bad files do not stop the service
    assert (service.inbox / "done" / "good.h5").read_bytes() == raw_bytes
    maps = io.read_maps(service.outbox / "good.maps.h5")
    assert maps["T1"].shape == (16, 16) and maps["attrs"]["config"]["steps"] == 1
    for name in ("garbage", "empty"):
        assert (service.inbox / "failed" / f"{name}.h5").read_bytes() == inputs[f"{name}.h5"]
        reason = (service.inbox / "failed" / f"{name}.reason.txt").read_text()
        assert reason.count("\n") == 1 and f"{name}.log" in reason
    assert "HDF5" in (service.inbox / "failed" / "garbage.reason.txt").read_text()
    status = subprocess.run([sys.executable, "-m", "service.cli", "status", str(service.inbox),
                             "--json"], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(status.stdout)["counts"] == {"pending": 0, "processing": 0, "done": 1,
                                                   "failed": 2}
    started = time.monotonic()
    assert service.stop() == 0 and time.monotonic() - started < 30


@pytest.mark.slow
def test_end_to_end_a_slowly_written_file_is_not_taken_early(service_factory, raw_bytes):
    service = service_factory("--settle", "1.5")
    target = service.inbox / "slow.h5"
    chunks = np.array_split(np.frombuffer(raw_bytes, np.uint8), 8)
    with open(target, "wb") as handle:
        for chunk in chunks:  # 8 chunks, 0.5 s apart: about 4 s of writing
            handle.write(chunk.tobytes())
            handle.flush()
            time.sleep(0.5)
            assert target.exists() and not list((service.inbox / "processing").iterdir())
    wait_for(lambda: (service.inbox / "done" / "slow.h5").exists(), 90, "the slow file")
    assert (service.inbox / "done" / "slow.h5").read_bytes() == raw_bytes
    assert io.read_maps(service.outbox / "slow.maps.h5")["T1"].shape == (16, 16)
    assert service.stop() == 0


def start_slow_job(service: Service, raw_bytes: bytes) -> None:
    """Drop a job with a slower sidecar and wait until its reconstruction process runs."""
    (service.inbox / "job.toml").write_text(toml_text("reconstruct", SLOW))
    (service.inbox.parent / ".job.h5").write_bytes(raw_bytes)
    os.rename(service.inbox.parent / ".job.h5", service.inbox / "job.h5")
    log = service.outbox / "job.log"
    wait_for(lambda: log.exists() and "$ " in log.read_text(), 60, "the job to start")


@pytest.mark.slow
def test_end_to_end_sigkill_during_a_job_then_restart(service_factory, raw_bytes):
    service = service_factory("--settle", "0.3")
    start_slow_job(service, raw_bytes)
    pid = json.loads(next((service.inbox / ".blochmap" / "jobs").glob("*.json")).read_text())
    service.stop(signal.SIGKILL)
    assert (service.inbox / "processing" / "job.h5").exists()
    if pid["pid"]:  # the job dies with its watcher
        wait_for(lambda: not Path(f"/proc/{pid['pid']}").exists(), 10, "the job to die")
    assert not (service.outbox / "job.maps.h5").exists()
    again = service_factory("--settle", "0.3")
    wait_for(lambda: (again.inbox / "done" / "job.h5").exists(), 90, "the resumed job")
    log = (again.outbox / "job.log").read_text()
    assert "attempt 2 of 2" in log and log.count("=== ok") == 1
    assert (again.inbox / "done" / "job.h5").read_bytes() == raw_bytes
    assert (again.inbox / "done" / "job.toml").exists()
    assert io.read_maps(again.outbox / "job.maps.h5")["attrs"]["config"]["steps"] == SLOW["steps"]
    assert again.stop() == 0


@pytest.mark.slow
def test_end_to_end_sigterm_stops_and_the_job_runs_on_restart(service_factory, raw_bytes):
    service = service_factory("--settle", "0.3")
    start_slow_job(service, raw_bytes)
    started = time.monotonic()
    assert service.stop(signal.SIGTERM) == 0
    assert time.monotonic() - started < 30
    assert (service.inbox / "processing" / "job.h5").read_bytes() == raw_bytes
    assert not (service.outbox / "job.maps.h5").exists()
    again = service_factory("--settle", "0.3", "--once")
    assert again.process.wait(timeout=90) == 0
    assert (again.inbox / "done" / "job.h5").exists()
    assert "attempt 1 of 2" in (again.outbox / "job.log").read_text().split("=== stopped")[-1]

