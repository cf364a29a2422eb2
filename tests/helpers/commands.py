"""The ``blochmap`` command as a user runs it (a subprocess of this environment's console
script, optionally under its ``mpiexec``), and what a refused run must look like."""
import hashlib
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def blochmap(*arguments, ranks: int = 1, timeout: float = 180):
    """Run ``blochmap ARGUMENTS`` (under ``mpiexec -n ranks`` for ranks > 1); the finished
    process with its text output."""
    command = [str(BIN / "blochmap"), *map(str, arguments)]
    if ranks > 1:
        command = [str(BIN / "mpiexec"), "-n", str(ranks), *command]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


def refused(done, *words, status: int = 2) -> None:
    """Exit ``status`` and one ``blochmap:`` line holding ``words``, no traceback."""
    assert done.returncode == status, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr
    lines = [line for line in done.stderr.strip().splitlines() if line.startswith("blochmap:")]
    assert len(lines) == 1, done.stderr
    for word in words:
        assert word in lines[0], lines[0]


def digest(path) -> str:
    """sha256 of a file's bytes (an input must keep it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
