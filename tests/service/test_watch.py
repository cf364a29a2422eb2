"""The watched-folder service (service/watch.py, docs/watch.md).

Two tiers: the queue's state machine in-process with a fake, instant job runner (settling,
claiming, outcomes, crash recovery, names, [protocol] tables, NIfTI maps, B1 maps, status), and
end-to-end runs of the real ``blochmap watch`` on a 16×16 phantom with a one-step
reconstruction (good, slowly written, garbage and empty HDF5 files; protocol, NIfTI and B1 maps
reaching the child; SIGKILL and SIGTERM during a job).  Every wait is bounded.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from blochmap.service import io, threads, watch
from blochmap.service.cli import build_parser, main
from blochmap.service.config import load_config
from blochmap.service.errors import InputError
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.watch import (MAX_ATTEMPTS, PROTOCOL_SUFFIX, ChildRunner, Inbox, JobSpec, RunResult,
                           SettleTracker, Watcher, WatchSettings, die_with_parent, free_name,
                           locked, numbered, process_gone, queue_status, reason_name,
                           reconstruct_command, sidecar_name, stem, toml_text)
from blochmap.service.watch_command import settings_and_options
from helpers.scanner_files import SCANNER, needs_shared

FAST = {"steps": 1, "max_inner": 5, "spokes_per_frame": 10}
"""A reconstruction that takes about a second on the 16×16 phantom."""
SLOW = {"steps": 10, "max_inner": 200, "spokes_per_frame": 10}
"""Several seconds: long enough to kill the watcher in the middle of the job."""


class Crash(BaseException):
    """Stands for SIGKILL of the watcher: escapes everything, leaves the state as it is."""


class FakeRunner:
    """Instant jobs: writes tiny valid maps (with ``converged = converged(name)``, None: no such
    attribute, as older maps) and the NIfTI maps when asked, or fails as `outcome(name)` says
    ("ok-without-nifti": exits 0 after the maps only)."""

    def __init__(self, outcome=lambda name: "ok", converged=lambda name: None):
        self.outcome, self.converged = outcome, converged
        self.calls, self.configs, self.protocols = [], [], []

    def __call__(self, spec: JobSpec, should_stop, on_start) -> RunResult:
        on_start(os.getpid() + 10**7)  # a pid that does not exist
        self.calls.append(spec)
        self.configs.append(tomllib.loads(spec.config.read_text())["reconstruct"])
        self.protocols.append(tomllib.loads(spec.protocol.read_text())["protocol"]
                              if spec.protocol else None)
        outcome = self.outcome(spec.input.name)
        if outcome in ("ok", "ok-without-nifti", "crash-after-maps"):
            write_maps(spec.output, spec.input, self.converged(spec.input.name))
        if outcome == "ok" and spec.nifti is not None:
            spec.nifti.mkdir(exist_ok=True)
            for name in ("T1", "T2", "M0"):
                (spec.nifti / f"{name}.nii.gz").write_bytes(b"fake NIfTI")
        if outcome.startswith("crash-"):
            raise Crash
        if outcome.startswith("ok"):
            return RunResult("ok")
        return RunResult(outcome, f"fake {outcome}")


def write_maps(path: Path, source: Path, converged: bool | None = None) -> None:
    zeros = np.zeros((2, 2), np.float32)
    io.write_maps(path, {"T1": zeros, "T2": zeros, "M0": zeros.astype(np.complex64),
                         "coils": zeros[None].astype(np.complex64)},
                  {"config": {}, "residual": [1.0], "time_per_step": [0.1], "converged": converged,
                   "source": str(source).encode("utf-8", "backslashreplace").decode()})


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def inbox(tmp_path) -> Inbox:
    (tmp_path / "in").mkdir()
    (tmp_path / "out").mkdir()
    return Inbox.open(tmp_path / "in", tmp_path / "out")


def serve(inbox: Inbox, runner, options=None, settle=0.0, protocol=None, log=None,
          **settings) -> Watcher:
    """Run a watcher with `runner` until the inbox is empty."""
    watcher = Watcher(inbox, WatchSettings(settle=settle, poll=0.01, **settings),
                      options or dict(FAST), runner=runner, log=log or (lambda message: None),
                      protocol=protocol)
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
                                "b1_file": "a \"quoted\"\nname ü.h5"})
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


@pytest.mark.parametrize("length", [229, 232, 251, 255])
def test_names_up_to_the_longest_the_file_system_takes_are_served(inbox, length):
    """A legal 229-255-byte input name made the temporary of its reason (or maps) file too long
    to create (ENAMETOOLONG): the watcher stopped at every start and the next input never ran.
    Outputs, reasons and temporaries now shorten the stem (the same each time); the inputs keep
    their names, byte-identical, in done/ and failed/, also when numbered for a second drop."""
    bad, good = "B" * (length - 3) + ".h5", "G" * (length - 3) + ".h5"
    for name in (bad, good):
        drop(inbox, name)
    (inbox.failed / bad).write_bytes(b"earlier")  # so this one is numbered
    serve(inbox, FakeRunner(lambda name: "error" if name == bad else "ok"))
    assert (inbox.done / good).read_bytes() == b"raw data"
    failed = [path for path in inbox.failed.iterdir() if path.read_bytes() == b"raw data"]
    assert len(failed) == 1 and failed[0].name.endswith("-1.h5")
    assert len([path for path in inbox.failed.iterdir() if path.name.endswith(".reason.txt")]) == 1
    assert all(len(os.fsencode(path.name)) <= 255 for path in inbox.outbox.iterdir())
    assert all(len(os.fsencode(path.name)) <= 255 for path in inbox.failed.iterdir())
    assert len(reason_name(bad).encode()) <= 255 and reason_name("scan.h5") == "scan.reason.txt"


def test_a_numbered_input_s_sidecar_keeps_a_name_the_file_system_takes(inbox):
    """Input and sidecar of 253 and 255 bytes, done/ already holding the input's name: the
    sidecar's rename to '<stem>-1.toml' (257 bytes) failed at every start of the watcher."""
    name = "S" * 250 + ".h5"
    drop(inbox, name)
    (inbox.root / ("S" * 250 + ".toml")).write_text("[reconstruct]\nsteps = 2\n")
    (inbox.done / name).write_bytes(b"earlier")
    serve(inbox, FakeRunner())
    filed = sorted(path.name for path in inbox.done.iterdir())
    assert len(filed) == 3 and all(len(os.fsencode(n)) <= 255 for n in filed)
    assert sum(n.endswith(".toml") for n in filed) == 1 and not list(inbox.processing.iterdir())


def test_a_backslash_or_control_character_in_a_failed_name_is_no_escape():
    """in_watch_terms put the sidecar's shown name into a regular-expression replacement:
    'study\\scan.h5' failed with re.error, on every restart of the watcher."""
    for name in ("study\\scan.toml", "bell\x07.toml", "bad\udcff.toml"):
        reason = watch.in_watch_terms("no flip angle: give it in --protocol", Path("p.toml"), name)
        assert watch.shown(name) in reason and "--protocol" not in reason


def test_an_input_locked_by_its_writer_waits_until_it_is_closed(inbox):
    """A converter writing HDF5 in place holds its lock while the file is open; paused longer
    than --settle, its file had been taken and failed as 'truncated or damaged? (unable to
    lock file)' (or, without locks, reconstructed from half its data)."""
    drop(inbox, "conv.h5")
    lines = []
    watcher = Watcher(inbox, WatchSettings(settle=0.0, poll=0.01), dict(FAST),
                      runner=FakeRunner(), log=lines.append)
    if watch.held_locks() is None:
        pytest.skip("no /proc/locks here")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'rb+'); fcntl.flock(f, fcntl.LOCK_EX); "
        "print('locked', flush=True); time.sleep(60)"), str(inbox.root / "conv.h5")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert watcher.look() == ([], True) and watcher.look() == ([], True)
        assert sum("locked by the process writing it" in line for line in lines) == 1
    finally:
        holder.kill()
        holder.wait()
    assert watcher.look() == (["conv.h5"], False)


def test_status_says_whether_a_watcher_serves_the_inbox(inbox):
    from blochmap.service.status_command import text
    drop(inbox, "a.h5")
    assert watch.queue_status(str(inbox.root))["watcher"] == {"running": False, "pid": None}
    with watch.locked(inbox):
        status = watch.queue_status(str(inbox.root))
        assert status["watcher"] == {"running": True, "pid": os.getpid()}
        assert f"watcher     running (pid {os.getpid()})" in text(status)
    assert "watcher     none running" in text(watch.queue_status(str(inbox.root)))


def test_a_failed_job_s_reason_names_the_input_where_it_ends_up(inbox):
    (inbox.failed / "bad.h5").write_bytes(b"earlier")  # so it becomes failed/bad-1.h5
    drop(inbox, "bad.h5")
    serve(inbox, lambda spec, should_stop, on_start: RunResult(
        "error", f"{spec.input}: is neither HDF5 nor BART cfl"))
    reason = (inbox.failed / "bad-1.reason.txt").read_text()
    assert reason.startswith(f"{inbox.failed / 'bad-1.h5'}: is neither HDF5")
    assert "processing" not in reason and (inbox.failed / "bad-1.h5").read_bytes() == b"raw data"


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
    # the reason names the input where it ends up, as every failure's does (docs/watch.md)
    assert (inbox.failed / "a.reason.txt").read_text().startswith(f"{inbox.failed / 'a.h5'}: ")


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


def test_bart_arrays_stay_in_the_inbox_with_one_line_each(inbox):
    """A BART dataset (k.cfl, k.hdr, t.cfl, t.hdr and its description k.toml) became four
    failed jobs, the description read as k.cfl's sidecar ('unknown option(s) bwtp, …') and
    k.hdr renamed k-1.hdr in failed/: the set is left as it was, with one log line per file."""
    names = ["k.cfl", "k.hdr", "t.CFL", "t.hdr", "k.toml"]
    contents = {name: drop(inbox, name, name.encode()).read_bytes() for name in names}
    lines = []
    runner = FakeRunner()
    serve(inbox, runner, log=lines.append)
    assert runner.calls == []
    for name in names:
        assert (inbox.root / name).read_bytes() == contents[name]
    ignored = [line for line in lines if "is BART .cfl/.hdr data" in line]
    assert len(ignored) == 4 and all("blochmap reconstruct" in line for line in ignored)
    assert watch.queue_status(str(inbox.root))["pending"] == []
    assert list((inbox.root / "failed").iterdir()) == []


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
    drop(inbox, "c.h5")
    drop(inbox, "c.toml", b"[reconstruct\n")  # not TOML: the reason named processing/c.toml
    serve(inbox, FakeRunner())
    reason = (inbox.failed / "c.reason.txt").read_text()
    assert "sidecar 'c.toml': is not valid TOML" in reason and "processing" not in reason, reason


def test_symlinks_are_not_followed_out_of_the_inbox(inbox, tmp_path):
    secret = tmp_path / "secret.h5"
    secret.write_bytes(b"outside")
    (inbox.root / "link.h5").symlink_to(secret)
    drop(inbox, "b.h5")
    evil = tmp_path / "evil.toml"
    evil.write_text("[reconstruct]\nsteps = 99\n")
    (inbox.root / "b.toml").symlink_to(evil)
    runner, lines = FakeRunner(), []
    serve(inbox, runner, log=lines.append)
    assert (inbox.failed / "link.h5").is_symlink() and secret.read_bytes() == b"outside"
    assert "symbolic link" in (inbox.failed / "link.reason.txt").read_text()
    assert [config["steps"] for config in runner.configs] == [FAST["steps"]]
    assert (inbox.root / "b.toml").is_symlink()  # a linked sidecar is never taken
    assert any("ignoring 'b.toml': is a symbolic link" in line and "runs without it" in line
               for line in lines), lines  # … and no longer passed over without a word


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


def test_a_second_watch_command_is_refused_without_creating_its_outbox(inbox, tmp_path, capsys):
    """The lock is taken before OUTBOX is made: a refused watcher leaves no empty folder."""
    drop(inbox, "a.h5")
    other = tmp_path / "elsewhere" / "out"
    with locked(inbox):
        assert main(["watch", str(inbox.root), "--out", str(other), "--once"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "another blochmap watch" in error
    assert not (tmp_path / "elsewhere").exists()
    assert_nothing_claimed(inbox, "a.h5", b"raw data")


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
    job = queue_status(str(inbox.root))["jobs"]["a.h5"]
    assert job["attempts"] == 0
    assert job["output"] == str(inbox.outbox / "a.maps.h5")  # a path, as in "results"
    serve(inbox, FakeRunner())
    assert (inbox.done / "a.h5").exists()


# --- folders and files the watcher cannot write ----------------------------------------


def watch_main(tmp_path, *argv: str) -> int:
    return main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--once",
                 "--settle", "0", *argv])


def assert_nothing_claimed(inbox: Inbox, name: str, content: bytes) -> None:
    assert (inbox.root / name).read_bytes() == content
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())
    assert not list(inbox.root.glob(".blochmap-probe-*"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
@pytest.mark.parametrize("folder", ["out", "in/failed", "in/.blochmap/jobs", "in"])
def test_the_start_is_refused_when_a_folder_is_read_only(inbox, tmp_path, capsys, folder):
    drop(inbox, "ro.h5")
    (tmp_path / folder).chmod(0o555)
    try:
        assert watch_main(tmp_path) == 2
    finally:
        (tmp_path / folder).chmod(0o755)
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "is not writable by this user (Permission denied)" in error
    assert error.startswith(f"blochmap: error: {tmp_path / folder}: ")
    assert_nothing_claimed(inbox, "ro.h5", b"raw data")


def test_the_start_is_refused_when_outbox_cannot_be_written(inbox, tmp_path, capsys,
                                                            monkeypatch):
    """As the read-only test, for root (who writes anywhere): the probe itself fails."""
    real = watch.tempfile.mkstemp

    def probe(**where):
        if Path(where["dir"]) == inbox.outbox:
            raise PermissionError(13, "Permission denied", str(inbox.outbox / "probe"))
        return real(**where)
    monkeypatch.setattr(watch.tempfile, "mkstemp", probe)
    drop(inbox, "ro.h5")
    assert watch_main(tmp_path) == 2
    error = capsys.readouterr().err
    assert error == (f"blochmap: error: {inbox.outbox}: OUTBOX is not writable by this user "
                     "(Permission denied); the watcher creates and renames files there\n")
    assert_nothing_claimed(inbox, "ro.h5", b"raw data")


@pytest.mark.parametrize("place, message", [
    ("in/failed", "a state folder of INBOX exists and is not a folder"),
    ("in/.blochmap/jobs", "a state folder of INBOX exists and is not a folder"),
    ("out", "OUTBOX exists and is not a folder"),
    ("parent/out", "cannot create OUTBOX (Not a directory)"),
])
def test_state_folders_or_outbox_that_cannot_be_folders_are_refused(tmp_path, capsys, place,
                                                                    message):
    (tmp_path / "in" / ".blochmap").mkdir(parents=True)
    (tmp_path / ("parent" if place == "parent/out" else place)).write_bytes(b"a file")
    out = tmp_path / (place if place.endswith("out") else "out")
    assert main(["watch", str(tmp_path / "in"), "--out", str(out), "--once"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and message in error and "Traceback" not in error


def test_a_job_whose_log_cannot_be_written_goes_to_failed_with_the_reason(inbox):
    """OUTBOX gone bad after the start (here: replaced by a file, which root cannot write
    into either): the job is filed in failed/ with the reason, never left in processing/."""
    inbox.outbox.rmdir()
    inbox.outbox.write_bytes(b"not a folder")
    drop(inbox, "a.h5")
    runner = FakeRunner()
    serve(inbox, runner)
    reason = (inbox.failed / "a.reason.txt").read_text()
    assert runner.calls == [] and (inbox.failed / "a.h5").read_bytes() == b"raw data"
    assert reason == (f"{inbox.failed / 'a.h5'}: cannot write the job's log "
                      f"('{inbox.outbox / 'a.log'}': Not a directory)\n")  # and no log that does not exist
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())
    assert queue_status(str(inbox.root))["counts"]["processing"] == 0


def test_recovery_fails_a_stranded_job_whose_log_cannot_be_written(inbox):
    """What a watcher before the fix left: the input in processing/ with attempt 1 and an
    OUTBOX it cannot write.  The restart files it in failed/ instead of a traceback."""
    drop(inbox, "a.h5")
    crash_during_job(inbox)
    inbox.outbox.rename(inbox.root.parent / "old outbox")
    inbox.outbox.write_bytes(b"not a folder")
    serve(inbox, FakeRunner())
    assert "cannot write the job's log" in (inbox.failed / "a.reason.txt").read_text()
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())


def test_a_job_that_cannot_be_filed_stops_the_watcher_with_one_line_then_is_filed(inbox):
    """failed/ unusable (a file) after the start: the watcher stops with one line, the
    job's record keeps its outcome, and the next start files it."""
    drop(inbox, "a.h5")
    inbox.failed.rmdir()
    inbox.failed.write_bytes(b"not a folder")
    with pytest.raises(InputError, match=r"processing/a\.h5: cannot be filed after .*"
                                         r"it stays in processing/ until the next start"):
        serve(inbox, FakeRunner(lambda name: "error"))
    assert (inbox.processing / "a.h5").exists()
    assert queue_status(str(inbox.root))["processing"] == ["a.h5"]
    inbox.failed.unlink()
    inbox.failed.mkdir()
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls == [] and "fake error" in (inbox.failed / "a.reason.txt").read_text()
    assert not list(inbox.processing.iterdir()) and not list(inbox.jobs.iterdir())


def test_a_job_whose_record_cannot_be_written_while_it_runs_is_stopped_and_failed(inbox):
    """The child is stopped when its pid cannot be recorded (no job runs unrecorded)."""
    drop(inbox, "a.h5")
    started = []
    sleeper = ChildRunner(python_command("import time; time.sleep(60)"), grace=2)

    def runner(spec, should_stop, on_start):
        def refuse(pid):
            started.append(pid)
            raise PermissionError(13, "Permission denied", str(inbox.jobs / "x.json"))
        return sleeper(spec, should_stop, refuse)
    serve(inbox, runner)
    assert started and process_gone(started[0])
    assert "cannot start the job" in (inbox.failed / "a.reason.txt").read_text()


# --- [protocol] tables, NIfTI maps, B1 maps ------------------------------------------------


PROTOCOL = {"tr_s": 0.0045, "te_s": 0.00225, "flip_angles_deg": [30.0, 40.0],
            "receiver_phase": "rf"}


def option_value(command: list[str], option: str) -> str:
    return command[command.index(option) + 1]


def test_the_inbox_protocol_reaches_the_child_and_a_sidecar_overrides_it_key_by_key(inbox):
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", b"[protocol]\nte_s = 0.002\nflip_angle_deg = 45.0\n")
    drop(inbox, "b.h5")
    runner = FakeRunner()
    serve(inbox, runner, protocol=PROTOCOL)
    # a sidecar's flip angle replaces the inbox's train (both keys are one setting)
    assert runner.protocols == [{"tr_s": 0.0045, "te_s": 0.002, "receiver_phase": "rf",
                                 "flip_angle_deg": 45.0}, PROTOCOL]
    a = runner.calls[0]
    assert a.protocol.parent == inbox.jobs and a.protocol.name.endswith(PROTOCOL_SUFFIX)
    assert option_value(reconstruct_command(a), "--protocol") == str(a.protocol)
    assert "te_s = 0.002" in (inbox.outbox / "a.log").read_text()  # the log shows the table
    assert not list(inbox.jobs.iterdir())  # the job's working files went with it
    assert sorted(p.name for p in inbox.done.iterdir()) == ["a.h5", "a.toml", "b.h5"]


def test_without_protocol_keys_the_child_gets_no_protocol_file(inbox):
    drop(inbox, "a.h5")
    runner = FakeRunner()
    serve(inbox, runner)
    assert runner.calls[0].protocol is None
    command = reconstruct_command(runner.calls[0])
    assert not {"--protocol", "--nifti", "--b1-map"} & set(command)


@pytest.mark.parametrize("sidecar, message", [
    (b"[protocol]\ntr = 0.005\n", "unknown protocol key(s) tr"),
    (b"[protocol]\nreceiver_phase = 'maybe'\n", "receiver_phase must be one of"),
    (b"[protocol]\nflip_angles_deg = [30, 200]\n", "between 0 and 180"),
    (b"[protocol]\ntr_s = '4.5 ms'\n", "tr_s must be a number"),
    (b"protocol = 3\n", "[protocol] must be a table"),
    (b"[reconstruct]\ncoils_file = 'c.h5'\n", "unknown option(s) coils_file"),
    (b"[job]\ntimeout = 'abc'\n", "timeout must be a number"),
    (b"job = 3\n", "[job] must be a table"),
    (b"[watch]\ntimeout = 5\n", "[watch] is the table of the watcher config"),
])
def test_a_bad_protocol_in_a_sidecar_fails_its_job_only(inbox, sidecar, message):
    drop(inbox, "a.h5", b"scan a")
    drop(inbox, "a.toml", sidecar)
    drop(inbox, "b.h5")
    runner = FakeRunner()
    serve(inbox, runner, protocol=PROTOCOL)
    reason = (inbox.failed / "a.reason.txt").read_text()
    assert reason.count("\n") == 1 and "sidecar 'a.toml'" in reason and message in reason
    assert message in (inbox.outbox / "a.log").read_text()  # the log the reason names
    assert (inbox.failed / "a.h5").read_bytes() == b"scan a"
    assert (inbox.failed / "a.toml").read_bytes() == sidecar
    assert [spec.input.name for spec in runner.calls] == ["b.h5"]


def test_a_refusal_naming_the_protocol_option_is_told_in_watch_terms(inbox):
    """reconstruct's "--protocol" and the job's merged protocol file (the watcher's own) become
    the [protocol] tables the watch user writes."""
    def refuse(spec, should_stop, on_start):
        on_start(os.getpid() + 10**7)
        return RunResult("error", f"{spec.input} (with {spec.protocol}): the protocol lacks "
                         "bwtp; give it in a --protocol TOML file (keys: docs/formats.md)")
    drop(inbox, "a.h5")
    serve(inbox, refuse, protocol=PROTOCOL)
    reason = (inbox.failed / "a.reason.txt").read_text()
    assert reason.startswith(f"{inbox.failed / 'a.h5'} (with the [protocol] tables given): ")
    assert "give it in a [protocol] table (sidecar 'a.toml' or the watch --config) (keys" in reason
    assert "--protocol" not in reason and str(inbox.jobs) not in reason


@needs_shared
def test_the_real_missing_protocol_refusal_reads_in_watch_terms(tmp_path):
    """The text reconstruct really gives for the shared scanner file with a protocol lacking
    the RF pulse (the sidecar's [protocol] table, as the watcher passes it to the child)."""
    merged = tmp_path / "job.protocol.toml"
    merged.write_text("[protocol]\ntr_s = 0.0045\n")
    with pytest.raises(InputError) as refusal:
        io.read_raw(SCANNER, io.read_protocol(merged))
    reason = watch.in_watch_terms(str(refusal.value), merged, "scan.toml")
    assert "--protocol" not in reason and str(merged) not in reason, reason
    assert "(with the [protocol] tables given)" in reason
    assert "in a [protocol] table (sidecar 'scan.toml' or the watch --config)" in reason


@pytest.mark.parametrize("config, message", [
    ("[protocol]\ntr = 0.005\n", "unknown protocol key(s) tr"),
    ("[protocol]\nte_s = -1\n", "te_s must be positive"),
    ("tr_s = 0.005\n", "unknown option(s) tr_s"),
    ("[reconstruct]\ncoils_file = 'c.h5'\n", "unknown option(s) coils_file"),
    ("[reconstruct]\nb1_file = 'missing.h5'\n", "is not an existing file"),
    ("[watch]\nnifti = 'yes'\n", "nifti must be true or false"),
    # [job] is a sidecar's table: in --config it was ignored silently
    ("[job]\ntimeout = 'abc'\nfoo = 1\n", "[job] is the table of a sidecar"),
    ("[job]\ntimeout = 5\n", "ranks and nifti go into [watch]"),
    ("[watch]\n[job]\nranks = 2\n", "[job] is the table of a sidecar"),
    ("watch = 3\n", "[watch] must be a table"),  # a TypeError traceback before
    ("reconstruct = 3\n", "[reconstruct] must be a table"),
])
def test_watch_refuses_to_start_with_a_bad_protocol_or_b1_file(tmp_path, capsys, config, message):
    (tmp_path / "c.toml").write_text(config)
    assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "out"),
                 "--config", str(tmp_path / "c.toml")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and message in error and "c.toml" in error
    assert not (tmp_path / "in").exists()  # refused before anything was created


def watch_args(*argv: str):
    return build_parser().parse_args(["watch", "in", "--out", "out", *argv])


def test_config_b1_file_is_relative_to_the_config_and_nifti_comes_from_option_or_config(tmp_path):
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc" / "b1.h5").write_bytes(b"b1")
    config = tmp_path / "etc" / "watch.toml"
    config.write_text('[reconstruct]\nb1_file = "b1.h5"\n[protocol]\ntr_s = 0.005\n')
    settings, options, protocol = settings_and_options(watch_args("--config", str(config)))
    assert not settings.nifti and protocol == {"tr_s": 0.005}
    assert options["b1_file"] == str(tmp_path / "etc" / "b1.h5")
    settings, options, _ = settings_and_options(watch_args("--config", str(config), "--nifti",
                                                           "--estimate-b1"))
    assert settings.nifti and options["estimate_b1"] and "b1_file" not in options
    config.write_text("[watch]\nnifti = true\n")
    assert settings_and_options(watch_args("--config", str(config)))[0].nifti


EXAMPLE = Path(__file__).parents[2] / "deploy" / "systemd" / "watch.example.toml"


def test_the_example_config_is_valid_also_with_its_protocol_table_uncommented(tmp_path):
    settings, options, protocol = settings_and_options(watch_args("--config", str(EXAMPLE)))
    assert (settings.nifti, options["steps"], protocol) == (False, 12, {})
    head, _, table = EXAMPLE.read_text().partition("# [protocol]\n")
    config = tmp_path / "watch.toml"
    config.write_text(head + "[protocol]\n" + re.sub(r"^# ", "", table, flags=re.M))
    protocol = settings_and_options(watch_args("--config", str(config)))[2]
    assert set(protocol) == set(io.PROTOCOL_KEYS) - {"flip_angles_deg", "seq_file"}


def test_sidecar_b1_and_b0_files_reach_the_child_as_b1_map_and_in_its_config(inbox):
    (inbox.root / "b1").mkdir()
    (inbox.root / "b1" / "a_b1.h5").write_bytes(b"b1")
    (inbox.root / "b1" / "a_b0.h5").write_bytes(b"b0")
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", b'[reconstruct]\nb1_file = "b1/a_b1.h5"\nb0_file = "b1/a_b0.h5"\n')
    runner = FakeRunner()
    serve(inbox, runner, options={**FAST, "estimate_b1": True})  # the sidecar's B1 wins
    spec, config = runner.calls[0], runner.configs[0]
    assert spec.b1_map == inbox.root / "b1" / "a_b1.h5"
    assert option_value(reconstruct_command(spec), "--b1-map") == str(spec.b1_map)
    assert config["b1_file"] == str(spec.b1_map) and config["estimate_b1"] is False
    assert config["b0_file"] == str(inbox.root / "b1" / "a_b0.h5")  # read through --config
    assert (inbox.done / "a.h5").exists() and (inbox.root / "b1" / "a_b1.h5").exists()


def test_a_sidecar_named_without_the_inputs_inner_suffix_is_pointed_out_once(inbox):
    """``P.toml`` beside ``P.ismrmrd.h5`` is no sidecar (that is ``P.ismrmrd.toml``): the log
    says so, the file stays, and the input runs with the inbox's options."""
    drop(inbox, "P.ismrmrd.h5")
    drop(inbox, "P.toml", b"[reconstruct]\nsteps = 3\n")
    lines = []
    runner = FakeRunner()
    serve(inbox, runner, log=lines.append)
    hints = [line for line in lines if "is no input's sidecar" in line]
    assert hints == ["'P.toml' is no input's sidecar: the sidecar of 'P.ismrmrd.h5' is "
                     "'P.ismrmrd.toml' (its name without the last suffix)"]
    assert (inbox.root / "P.toml").exists() and runner.configs[0]["steps"] == FAST["steps"]

@pytest.mark.parametrize("key", ["b1_file", "b0_file"])
@pytest.mark.parametrize("b1_file, message", [
    ("../outside.h5", "outside INBOX"), ("b1/link.h5", "outside INBOX"),
    ("b1/missing.h5", "is not an existing file"), ("", "must be a file name"),
])
def test_a_sidecar_map_file_must_be_a_file_inside_the_inbox(inbox, key, b1_file, message):
    (inbox.root.parent / "outside.h5").write_bytes(b"secret")
    (inbox.root / "b1").mkdir()
    (inbox.root / "b1" / "link.h5").symlink_to(inbox.root.parent / "outside.h5")
    drop(inbox, "a.h5")
    drop(inbox, "a.toml", f'[reconstruct]\n{key} = "{b1_file}"\n'.encode())
    runner = FakeRunner()
    serve(inbox, runner)
    reason = (inbox.failed / "a.reason.txt").read_text()
    assert runner.calls == [] and message in reason and reason.count("\n") == 1


def test_nifti_maps_go_into_a_folder_of_their_own_per_job(inbox):
    (inbox.outbox / "a.nifti").mkdir()  # of an earlier job: never written into
    drop(inbox, "a.h5")
    drop(inbox, "b.h5")
    drop(inbox, "b.toml", b"[job]\nnifti = false\n")
    runner = FakeRunner()
    serve(inbox, runner, nifti=True)
    a, b = runner.calls
    assert (a.output, a.nifti) == (inbox.outbox / "a-1.maps.h5", inbox.outbox / "a-1.nifti")
    assert option_value(reconstruct_command(a), "--nifti") == str(a.nifti)
    assert b.nifti is None and "--nifti" not in reconstruct_command(b)
    assert (inbox.done / "a.h5").exists() and not list((inbox.outbox / "a.nifti").iterdir())
    assert "NIfTI maps" in (inbox.outbox / "a-1.log").read_text()


def test_a_job_that_exits_without_its_nifti_maps_fails(inbox):
    drop(inbox, "a.h5")
    serve(inbox, FakeRunner(lambda name: "ok-without-nifti"), nifti=True)
    assert "without writing the NIfTI maps" in (inbox.failed / "a.reason.txt").read_text()


def test_after_a_crash_between_maps_and_nifti_the_job_runs_again(inbox):
    drop(inbox, "a.h5")
    with pytest.raises(Crash):
        serve(inbox, FakeRunner(lambda name: "crash-after-maps"), nifti=True)
    (inbox.outbox / "a.nifti").mkdir()
    (inbox.outbox / "a.nifti" / ".T1.nii.gz.tmp-1-abcd").write_bytes(b"partial")
    runner = FakeRunner()
    serve(inbox, runner, nifti=True)
    assert len(runner.calls) == 1 and (inbox.done / "a.h5").exists()
    assert sorted(p.name for p in (inbox.outbox / "a.nifti").iterdir()) == [
        "M0.nii.gz", "T1.nii.gz", "T2.nii.gz"]


def test_status_and_the_log_say_whether_the_maps_converged(inbox, capsys):
    for name in ("good.h5", "bad.h5", "old.h5"):
        drop(inbox, name)
    messages = []
    runner = FakeRunner(converged=lambda name: {"good.h5": True, "bad.h5": False}.get(name))
    serve(inbox, runner, log=messages.append)
    drop(inbox, "good.h5")  # again: done/good-1.h5 with OUTBOX/good-1.maps.h5
    serve(inbox, runner, log=messages.append)
    (inbox.done / "by hand.h5").write_bytes(b"x")  # no record of its maps
    done = {message.split("'")[1]: message for message in messages if message.startswith("done ")}
    assert done["good.h5"].endswith("(converged)") and "NOT CONVERGED" in done["bad.h5"]
    assert "converged" not in done["old.h5"].lower()
    assert main(["status", str(inbox.root), "--json"]) == 0
    results = json.loads(capsys.readouterr().out)["results"]
    assert {name: result["converged"] for name, result in results.items()} == {
        "bad.h5": False, "by hand.h5": None, "good.h5": True, "good-1.h5": True, "old.h5": None}
    assert results["good-1.h5"]["output"] == str(inbox.outbox / "good-1.maps.h5")
    assert results["by hand.h5"]["output"] is None
    assert main(["status", str(inbox.root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert {"  bad.h5  NOT CONVERGED", "  good.h5  converged", "  old.h5", "  by hand.h5"} \
        <= set(lines)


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


def test_the_logged_command_line_can_be_pasted_back_into_a_shell(tmp_path):
    spec = spec_for(tmp_path / "my scans")
    (tmp_path / "my scans").mkdir()
    command = [sys.executable, "-c", "import sys; sys.exit(0)", str(spec.input), "--o'dd"]
    assert ChildRunner(lambda spec: command)(spec, lambda: False, lambda pid: None).status == "ok"
    logged = [line for line in spec.log.read_text().splitlines() if line.startswith("$ ")]
    assert [shlex.split(line[2:]) for line in logged] == [command]


def test_child_runner_stops_on_timeout_and_on_request(tmp_path):
    sleeper = ChildRunner(python_command("import time; time.sleep(60)"), grace=2)
    started = time.monotonic()
    assert sleeper(spec_for(tmp_path, timeout=0.5), lambda: False, lambda pid: None).status \
        == "timeout"
    stop_at = time.monotonic() + 0.5
    assert sleeper(spec_for(tmp_path), lambda: time.monotonic() > stop_at,
                   lambda pid: None).status == "stopped"
    assert time.monotonic() - started < 10


def test_a_job_whose_watcher_died_before_it_asked_for_sigkill_kills_itself():
    """The window between fork and prctl(PR_SET_PDEATHSIG): a job whose parent is no longer the
    watcher that started it must not run on unseen."""
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                              preexec_fn=die_with_parent(os.getpid() + 10**7))
    assert orphan.wait(timeout=10) == -signal.SIGKILL
    child = subprocess.Popen([sys.executable, "-c", "pass"],
                             preexec_fn=die_with_parent(os.getpid()))
    assert child.wait(timeout=30) == 0


def test_a_zombie_counts_as_gone():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    wait_for(lambda: process_gone(child.pid), 30, "the child to exit")
    assert Path(f"/proc/{child.pid}").exists()  # dead, not yet reaped
    child.wait()
    assert process_gone(child.pid)


def test_ranks_above_one_run_under_mpiexec_beside_python(tmp_path, monkeypatch):
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    command = reconstruct_command(spec_for(tmp_path, ranks=3))
    assert Path(command[0]).name == "mpiexec" and command[1:3] == ["-n", "3"]
    assert command[3:7] == [sys.executable, "-m", "blochmap.service.cli", "reconstruct"]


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


def test_status_escapes_control_characters_of_a_reason(inbox, capsys):
    drop(inbox, "bad\a.h5")  # a bell in the name, which the reason line quotes
    serve(inbox, FakeRunner(lambda name: "error"))
    assert main(["status", str(inbox.root)]) == 0
    text = capsys.readouterr().out
    assert "\a" not in text and "bad\\x07.h5" in text
    assert main(["status", str(inbox.root), "--json"]) == 0  # JSON escapes on its own
    assert json.loads(capsys.readouterr().out)["failed"] == ["bad\a.h5"]


def test_watch_refuses_a_bad_configuration(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    (tmp_path / "c.toml").write_text("[watch]\nsettle = -1\n")
    assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "in"),
                 "--config", str(tmp_path / "c.toml")]) == 2
    assert "settle" in capsys.readouterr().err
    assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "in")]) == 2
    assert "must not be INBOX" in capsys.readouterr().err
    for folder in ("processing", "done/maps", ".blochmap", "failed"):  # its maps became jobs
        assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "in" / folder),
                     "--once"]) == 2
        assert "must not lie in INBOX's own folder" in capsys.readouterr().err
    assert not (tmp_path / "in" / "processing").exists()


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
    """A `blochmap watch` child process of the test (its output: ``tmp_path/watch.log``,
    shared by the watchers a test starts one after the other)."""

    def __init__(self, tmp_path: Path, *extra: str, config: str = ""):
        self.inbox, self.outbox = tmp_path / "in", tmp_path / "out"
        self.inbox.mkdir(exist_ok=True)
        self.outbox.mkdir(exist_ok=True)
        config_file = tmp_path / "watch.toml"
        config_file.write_text(toml_text("reconstruct", FAST) + config)
        self.output = tmp_path / "watch.log"
        self.output.touch()
        self.start = self.output.stat().st_size  # this watcher's output begins here
        self.log = open(self.output, "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "blochmap.service.cli", "watch", str(self.inbox), "--out",
             str(self.outbox), "--config", str(config_file), "--poll", "0.2", *extra],
            stdout=self.log, stderr=subprocess.STDOUT)
        self.wait_for(lambda: "watching" in self.text(), 60, "the watcher to start")

    def text(self) -> str:
        """What this watcher wrote so far."""
        with open(self.output, "rb") as output:
            output.seek(self.start)
            return output.read().decode(errors="replace")

    def wait_for(self, condition, timeout: float, message: str) -> None:
        """`wait_for`, failing at once (with the watcher's output) when the watcher exits."""
        def done():
            if condition():
                return True
            status = self.process.poll()
            assert status is None, (f"the watcher exited with status {status} while waiting "
                                    f"for {message}:\n{self.text()[-3000:]}")
            return False
        wait_for(done, timeout, message)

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

    def start(*extra, config=""):
        started.append(Service(tmp_path, *extra, config=config))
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
    service.wait_for(lambda: (service.inbox / "done" / "good.h5").exists()
                     and len(list((service.inbox / "failed").glob("*.reason.txt"))) == 2, 90,
                     "jobs")
    assert service.process.poll() is None  # bad files do not stop the service
    assert (service.inbox / "done" / "good.h5").read_bytes() == raw_bytes
    maps = io.read_maps(service.outbox / "good.maps.h5")
    assert maps["T1"].shape == (16, 16) and maps["attrs"]["config"]["steps"] == 1
    for name in ("garbage", "empty"):
        assert (service.inbox / "failed" / f"{name}.h5").read_bytes() == inputs[f"{name}.h5"]
        reason = (service.inbox / "failed" / f"{name}.reason.txt").read_text()
        assert reason.count("\n") == 1 and f"{name}.log" in reason
    assert "HDF5" in (service.inbox / "failed" / "garbage.reason.txt").read_text()
    status = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "status", str(service.inbox),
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
    service.wait_for(lambda: (service.inbox / "done" / "slow.h5").exists(), 90, "the slow file")
    assert (service.inbox / "done" / "slow.h5").read_bytes() == raw_bytes
    assert io.read_maps(service.outbox / "slow.maps.h5")["T1"].shape == (16, 16)
    assert service.stop() == 0


def b1_file(path: Path, shape: tuple[int, int]) -> None:
    """A B1 map of ones (h5py only to forge it: blochmap reads such maps, never writes them)."""
    path.parent.mkdir(exist_ok=True)
    with h5py.File(path, "w") as file:
        file["B1"] = np.ones(shape, np.float32)


@pytest.mark.slow
def test_end_to_end_protocol_nifti_b1_map_and_convergence(service_factory, raw_bytes, tmp_path):
    """The [protocol] tables, --nifti and a sidecar's b1_file reach `blochmap reconstruct`: the
    maps record the protocol, the NIfTI maps are written, a B1 map of the wrong size fails the
    job with the child's reason; status and the watcher's log report convergence."""
    service = service_factory("--settle", "0.3", "--nifti",
                              config="[protocol]\ntr_s = 0.0045\nrf_window = 0.46\n")
    b1_file(service.inbox / "b1" / "ones.h5", (16, 16))
    b1_file(service.inbox / "b1" / "small.h5", (8, 8))
    with h5py.File(service.inbox / "b1" / "b0.h5", "w") as file:  # on resonance: 0 Hz
        file["B0"] = np.zeros((16, 16), np.float32)
    for name, b1 in (("good", "ones"), ("small", "small")):
        (service.inbox / f"{name}.toml").write_text(
            f'[reconstruct]\nb1_file = "b1/{b1}.h5"\nb0_file = "b1/b0.h5"\n'
            '[protocol]\nte_s = 0.00225\n')
        (tmp_path / f".{name}.h5").write_bytes(raw_bytes)
        os.rename(tmp_path / f".{name}.h5", service.inbox / f"{name}.h5")
    service.wait_for(lambda: (service.inbox / "done" / "good.h5").exists()
                     and (service.inbox / "failed" / "small.reason.txt").exists(), 90, "jobs")
    attributes = io.read_maps_attributes(service.outbox / "good.maps.h5")
    protocol = json.loads(attributes["protocol"])
    assert (protocol["tr_s"], protocol["te_s"], protocol["rf_window"]) == (0.0045, 0.00225, 0.46)
    assert str(attributes["protocol_file"]).endswith(PROTOCOL_SUFFIX)
    assert attributes["config"]["b1_file"] == str(service.inbox / "b1" / "ones.h5")
    assert attributes["config"]["b0_file"] == str(service.inbox / "b1" / "b0.h5")
    assert "off-resonance fixed to the measured B0 map" in (service.outbox / "good.log").read_text()
    assert sorted(p.name for p in (service.outbox / "good.nifti").iterdir()) == [
        "B0.nii.gz", "M0.nii.gz", "T1.nii.gz", "T2.nii.gz"]  # B0: the Δf the model used
    command = next(line for line in (service.outbox / "good.log").read_text().splitlines()
                   if line.startswith("$ "))
    assert {"--protocol", "--nifti", "--b1-map"} <= set(command.split())
    reason = (service.inbox / "failed" / "small.reason.txt").read_text()
    assert "the B1 map has shape (8, 8)" in reason and reason.count("\n") == 1
    status = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "status", str(service.inbox),
                             "--json"], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(status.stdout)["results"]["good.h5"]["converged"] \
        is bool(attributes["converged"])
    marker = "(converged)" if attributes["converged"] else "NOT CONVERGED"
    assert any(line.startswith("done 'good.h5'") and marker in line
               for line in service.text().replace("blochmap watch: ", "\n").splitlines())
    assert service.stop() == 0


def start_slow_job(service: Service, raw_bytes: bytes) -> int:
    """Drop a job with a slower sidecar, wait until its reconstruction process runs; its pid."""
    (service.inbox / "job.toml").write_text(toml_text("reconstruct", SLOW))
    (service.inbox.parent / ".job.h5").write_bytes(raw_bytes)
    os.rename(service.inbox.parent / ".job.h5", service.inbox / "job.h5")
    jobs = service.inbox / ".blochmap" / "jobs"

    def pid():  # recorded right after the child was started (a record is replaced atomically)
        return next((json.loads(path.read_text())["pid"] for path in jobs.glob("*.json")), None)
    service.wait_for(pid, 60, "the job to start")
    return pid()


@pytest.mark.slow
def test_end_to_end_sigkill_during_a_job_then_restart(service_factory, raw_bytes):
    service = service_factory("--settle", "0.3")
    pid = start_slow_job(service, raw_bytes)
    service.stop(signal.SIGKILL)
    assert (service.inbox / "processing" / "job.h5").exists()
    wait_for(lambda: process_gone(pid), 10, "the job to die with its watcher")
    assert not (service.outbox / "job.maps.h5").exists()
    again = service_factory("--settle", "0.3")
    again.wait_for(lambda: (again.inbox / "done" / "job.h5").exists(), 90, "the resumed job")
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



def test_more_ranks_than_cores_are_refused(monkeypatch):
    """`watch --ranks 1000` on 2 cores started mpiexec -n 1000: load 640, the machine hung."""
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    assert WatchSettings(ranks=2).ranks == 2
    with pytest.raises(InputError) as error:
        WatchSettings(ranks=3)
    assert "ranks 3 is more than the 2 cores" in str(error.value)


@pytest.mark.parametrize("name", ["settle", "poll", "timeout"])
def test_a_wait_without_end_is_refused(name):
    """settle = inf: the file was never taken and ``watch --once`` never returned."""
    with pytest.raises(InputError, match=f"{name} must be at most 604800 s"):
        WatchSettings(**{name: float("inf")})
    assert getattr(WatchSettings(**{name: 604800.0}), name) == 604800.0


def test_a_sidecar_that_two_inputs_share_is_pointed_out(inbox):
    """a.h5 and a.dat both have the sidecar a.toml: it went with the first taken, silently."""
    drop(inbox, "a.h5")
    drop(inbox, "a.dat")
    (inbox.root / "a.toml").write_text("[reconstruct]\nsteps = 2\n")
    lines = []
    serve(inbox, FakeRunner(), log=lines.append)
    shared = [line for line in lines if "is the sidecar of 2 inputs" in line]
    assert len(shared) == 1 and "'a.dat', 'a.h5'" in shared[0], lines


def test_a_job_killed_from_outside_is_not_given_a_progress_line_as_its_reason(tmp_path):
    """SIGKILL (the out-of-memory killer, most often) left 'crashed (killed by SIGKILL):
    Gauss-Newton step 8/14 …' as the reason, as if the progress line were the cause."""
    log = tmp_path / "job.log"
    log.write_text("$ blochmap reconstruct a.h5\nGauss-Newton step 8/14: residual 3.1\n")
    result = watch.ChildRunner._result(-signal.SIGKILL, log)
    assert result.detail.startswith("crashed (killed by SIGKILL): by another process or the "
                                    "kernel (out of memory?)") and "Gauss-Newton step 8" in result.detail
    log.write_text("blochmap: error: a.h5: out of memory while allocating 3 GB\n")
    assert watch.ChildRunner._result(1, log).detail == \
        "crashed (exit status 1): a.h5: out of memory while allocating 3 GB"


def test_an_input_put_into_processing_by_hand_is_not_given_an_earlier_scan_s_maps(inbox):
    """OUTBOX held scan.maps.h5 of an earlier scan.h5; a different scan.h5 put into
    processing/ by hand was filed as done with those maps, never reconstructed."""
    drop(inbox, "scan.h5")
    serve(inbox, FakeRunner())
    time.sleep(0.01)
    (inbox.processing / "scan.h5").write_bytes(b"another scan")
    runner = FakeRunner()
    serve(inbox, runner)
    assert len(runner.calls) == 1 and (inbox.outbox / "scan-1.maps.h5").exists()
