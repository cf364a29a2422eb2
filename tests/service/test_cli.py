"""The command line's table of sub-commands and its start-up (service/cli.py)."""
import subprocess
import sys

import pytest

from blochmap.service import io
from blochmap.service.cli import COMMANDS, build_parser, command_module, main


def test_every_command_has_its_module_and_one_line_help(capsys):
    build_parser()  # every command's options: each module imports and registers
    for name in COMMANDS:
        module = command_module(name)
        assert callable(module.add_arguments) and callable(module.run), name
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    listing = capsys.readouterr().out
    assert all(name in listing for name in COMMANDS)


def test_an_unknown_command_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as done:
        main(["simulat", "-o", "x.h5"])
    assert done.value.code == 2
    assert "invalid choice: 'simulat'" in capsys.readouterr().err


def test_a_command_imports_only_what_it_uses():
    """``blochmap simulate`` builds its parser without the phantom, the NUFFT or the ismrmrd
    package (start-up time is part of what users wait for)."""
    probe = ("import sys; from blochmap.service.cli import build_parser; build_parser('simulate');"
             "print(sorted(m for m in ('blochmap.service.phantom', 'finufft', 'ismrmrd', "
             "'blochmap.service.reconstruct_command') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--t1", "x"], "blochmap: error: simulate: argument --t1: 'x'"),
    (["reconstruct"], "blochmap: error: reconstruct: the following arguments are required"),
    ([], "blochmap: error: the following arguments are required: COMMAND"),
])
def test_a_usage_error_is_one_line_and_exit_2(capsys, argv, words):
    """argparse printed its whole usage text before (11 lines for simulate)."""
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(words) and "--help')" in err, err


def test_a_ctrl_c_a_library_swallowed_still_ends_with_130(monkeypatch, capsys):
    """A KeyboardInterrupt raised inside h5py's weakref callback is printed as "Exception
    ignored" and lost: the command then finished and exited 0 (1 of 12 SIGINTs of simulate)."""
    import argparse
    import signal

    from blochmap.service import cli

    def run(args):
        with pytest.raises(KeyboardInterrupt):  # what the handler raises, here swallowed
            signal.getsignal(signal.SIGINT)(signal.SIGINT, None)
        return 0
    monkeypatch.setattr(cli, "_INTERRUPTED", [])
    monkeypatch.setattr(signal, "signal", lambda *a: None)
    monkeypatch.setattr(signal, "getsignal", lambda signum: cli._interrupt)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args",
                        lambda self, argv=None: (argparse.Namespace(run=run), []))
    assert cli.main(["status"]) == 130
    assert capsys.readouterr().err.strip() == "blochmap: interrupted"


def test_demo_runs_end_to_end(tmp_path, capsys):
    """`blochmap demo`, the README's first command: phantom, reconstruction, error table."""
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    table = (tmp_path / "demo" / "errors.txt").read_text()
    t1, t2 = (float(v) for v in table.splitlines()[-1].replace("%", "").split("T1 ")[1].split(", T2 "))
    assert t1 < 1.0 and t2 < 2.0, table
    assert {"maps.h5", "maps.png", "phantom.ismrmrd.h5", "phantom.truth.h5"} <= \
        {p.name for p in (tmp_path / "demo").iterdir()}
    truth = io.read_truth(tmp_path / "demo" / "phantom.truth.h5")  # what analyze is given
    assert truth.interior.any() and truth.t1.shape == (32, 32)
    command = io.read_maps_attributes(tmp_path / "demo" / "maps.h5")["command"]
    assert command == f"blochmap demo --out {tmp_path / 'demo'}"  # as formats.md promises


@pytest.mark.parametrize("options, words", [
    (["--repetitions", "0"], "--repetitions: the demo needs at least 100 TRs, got 0"),
    (["--size", "4"], "--size: the demo's images are 22 to 512"),
    (["--out", "missing/demo"], "missing does not exist"),
])
def test_demo_options_are_checked_first(tmp_path, monkeypatch, capsys, options, words):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", *options]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err, err
    assert list(tmp_path.iterdir()) == []


def test_commands_without_mpi_run_on_rank_0_only(tmp_path, monkeypatch, capsys):
    """Under `mpiexec -n 2`, simulate and fit ran the whole job on both ranks, both writing the
    same file."""
    for name in ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK"):
        monkeypatch.setenv(name, "1")
        assert main(["simulate", "--t1", "1", "--t2", "0.1", "-o", str(tmp_path / "s.h5")]) == 0
        assert list(tmp_path.iterdir()) == []
        assert capsys.readouterr().err == "blochmap: rank 1: simulate runs on rank 0 only\n"
        monkeypatch.delenv(name)
    monkeypatch.setenv("SLURM_PROCID", "3")  # srun without MPI: independent jobs, each runs
    assert main(["simulate", "--t1", "1", "--t2", "0.1", "-o", str(tmp_path / "s.h5")]) == 0
    assert (tmp_path / "s.h5").exists()


def test_standard_error_writes_whole_lines():
    """whole_lines (what the command line does to stderr first): print's text and newline
    reach the file in one write even when Python writes through (PYTHONUNBUFFERED), so the
    lines of MPI ranks printing at once cannot run into each other; without it, two writes."""
    import io

    from blochmap.service.cli import whole_lines

    class Raw(io.RawIOBase):
        def __init__(self):
            self.writes = []

        def writable(self):
            return True

        def write(self, data):
            self.writes.append(bytes(data))
            return len(data)

    def writes(prepare):
        raw = Raw()
        stream = io.TextIOWrapper(raw, encoding="utf-8", write_through=True)  # as under -u
        prepare(stream)
        print("a.h5 (slice 1): Gauss-Newton step 1/14: …", file=stream)
        print("a.h5 (slice 1): Gauss-Newton step 2/14: …", file=stream)
        return raw.writes

    assert writes(whole_lines) == ["a.h5 (slice 1): Gauss-Newton step 1/14: …\n".encode(),
                                   "a.h5 (slice 1): Gauss-Newton step 2/14: …\n".encode()]
    assert len(writes(lambda stream: None)) == 4  # text and newline apart
    whole_lines(object())  # a replaced stderr without reconfigure is left alone


def test_a_reader_that_goes_away_ends_the_output_without_a_traceback(tmp_path):
    """`blochmap status INBOX --json | head -c 1500` ended in 'BrokenPipeError: [Errno 32]'."""
    import subprocess
    import sys

    (tmp_path / ".blochmap").mkdir()  # a watched inbox with a queue
    for number in range(50):
        (tmp_path / f"scan{number}.h5").write_bytes(b"")
    child = subprocess.Popen([sys.executable, "-m", "blochmap.service.cli", "status",
                              str(tmp_path), "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    child.stdout.close()  # before Python is up: its output finds no reader
    _, stderr = child.communicate(timeout=60)
    assert child.returncode == 141, stderr
    assert b"Traceback" not in stderr and b"BrokenPipeError" not in stderr, stderr


def test_a_reader_that_leaves_during_a_large_output_ends_it_with_141():
    """`blochmap crb … --grid | head -c 10` had exited 0 on truncated output (unbuffered, as
    mpiexec and this machine's environment run Python): one 328-kB write reached the pipe in one
    system call, the kernel took 64 kB and Python dropped the rest."""
    import subprocess
    import sys

    import os

    child = subprocess.Popen([sys.executable, "-m", "blochmap.service.cli", "crb", "--t1",
                              "0.5:2:200", "--t2", "0.05:0.2:20", "--grid", "--repetitions", "100"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})  # where it failed
    assert child.stdout.read(10)
    child.stdout.close()  # the reader leaves after 10 bytes, while the table is being written
    _, stderr = child.communicate(timeout=120)
    assert child.returncode == 141, stderr
    assert b"Traceback" not in stderr, stderr
