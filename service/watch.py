"""Watched-folder queue: take complete files from an inbox, reconstruct each, keep a crash-safe
record (docs/watch.md).

Layout of an inbox (created on start)::

    INBOX/               new raw files (and optional sidecars <stem>.toml)
    INBOX/processing/    the job being reconstructed (claimed by an atomic rename)
    INBOX/done/          inputs whose maps were written, byte-identical
    INBOX/failed/        inputs that could not be reconstructed, with <stem>.reason.txt
    INBOX/.blochmap/     lock file and one JSON record per job in processing/

Outputs go to ``OUTBOX/<stem>.maps.h5`` (the contract of ``blochmap reconstruct``),
``OUTBOX/<stem>.log`` and, with ``nifti``, ``OUTBOX/<stem>.nifti/``; ``<stem>`` becomes
``<stem>-1``, ``<stem>-2``, … when any of them exists.

The start is refused when INBOX, OUTBOX or a state folder cannot be written (:func:`check_writable`,
before anything is claimed); a claimed job whose files cannot be written later goes to failed/
with that reason (:meth:`Watcher.failing_on_os_error`).

Every state change is a rename or an atomic write, and a job's record is written before the
change it announces, so a restart after SIGKILL or power loss finishes what was started:
inputs left in processing/ run again, unless their maps are already complete (→ done/) or they
were started :data:`MAX_ATTEMPTS` times already (→ failed/).  Jobs run in a child process
(:class:`ChildRunner`); the queue logic takes any runner, so tests can use a fake one.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import fcntl
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from blochmap.service import atomic, io, threads
from blochmap.service.config import FIELDS, load_config
from blochmap.service.errors import InputError
from blochmap.service.io import files
from blochmap.service.io.raw import SEQUENCE_FILE_DEFINES

PROCESSING, DONE, FAILED = "processing", "done", "failed"
STATE_DIR = ".blochmap"
SIDECAR_SUFFIX = ".toml"
MAPS_SUFFIX = ".maps.h5"
LOG_SUFFIX = ".log"
NIFTI_SUFFIX = ".nifti"
"""``OUTBOX/<stem>.nifti/``: the job's NIfTI maps (``nifti`` setting)."""
PROTOCOL_SUFFIX = ".protocol.toml"
"""``INBOX/.blochmap/jobs/<id>.protocol.toml``: the job's merged [protocol] table."""
REASON_SUFFIX = ".reason.txt"
FINISHED = "finished"
"""``INBOX/.blochmap/finished/``: one small JSON per input in done/ naming its maps file."""
MAX_ATTEMPTS = 2
"""A job is started at most this often; interrupted or crashed that often, it goes to failed/."""
STOP_GRACE = 10.0
"""Seconds a stopped child gets between SIGTERM and SIGKILL [s]."""
REASON_LENGTH = 400
"""Longest reason line kept from a job's log [characters]."""
PROBE_PREFIX = ".blochmap-probe-"
"""Prefix of the empty file made and removed in each folder to check that it can be written."""

Log = Callable[[str], None]


@dataclass(frozen=True)
class WatchSettings:
    """How the watcher polls and runs jobs."""

    settle: float = 3.0
    """A file is taken once its size and mtime stayed unchanged this long [s]."""
    poll: float = 1.0
    """Pause between two looks at the inbox [s]."""
    timeout: float = 7200.0
    """Longest a job may run before it is stopped and failed [s]; 0: no limit."""
    ranks: int = 1
    """MPI ranks per job (``mpiexec -n ranks``; 1 runs without MPI)."""
    nifti: bool = False
    """Also write each job's T1/T2/M0(/B1) NIfTI maps into ``OUTBOX/<stem>.nifti/``."""

    def __post_init__(self) -> None:
        for name in ("settle", "poll", "timeout"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise InputError(f"watch: {name} must be a number of seconds >= 0, got {value!r}")
            if value > MAX_WAIT_S:  # inf: a file was never taken and --once never returned
                raise InputError(f"watch: {name} must be at most {MAX_WAIT_S:g} s (a week), "
                                 f"got {value!r}")
        if self.poll <= 0:
            raise InputError(f"watch: poll must be more than 0 seconds, got {self.poll!r}")
        if isinstance(self.ranks, bool) or not isinstance(self.ranks, int) or self.ranks < 1:
            raise InputError(f"watch: ranks must be a whole number >= 1, got {self.ranks!r}")
        cores = threads.available_cores()
        if self.ranks > cores:
            raise InputError(f"watch: ranks {self.ranks} is more than the {cores} cores this "
                             f"service may use: its jobs run on this machine, and each rank "
                             f"keeps a core busy while it waits (docs/scaling.md)")
        if not isinstance(self.nifti, bool):
            raise InputError(f"watch: nifti must be true or false, got {self.nifti!r}")


MAX_WAIT_S = 7 * 86400.0
"""Longest settle, poll or timeout accepted [s]."""
SETTING_NAMES = tuple(f.name for f in dataclasses.fields(WatchSettings))
JOB_SETTING_NAMES = ("timeout", "ranks", "nifti")
"""Settings a sidecar's [job] table may change for its own job."""


# --- names ---------------------------------------------------------------------------------


def stem(name: str) -> str:
    """``scan.h5`` → ``scan``; ``tubes.ismrmrd.h5`` → ``tubes.ismrmrd``; ``raw`` → ``raw``."""
    base, dot, _ = name.rpartition(".")
    return base if dot and base else name


def sidecar_name(name: str) -> str:
    """The per-job options file that belongs to input `name`."""
    return stem(name) + SIDECAR_SUFFIX


def filed_sidecar_name(name: str) -> str:
    """The sidecar's name beside input `name` in done/ or failed/: :func:`sidecar_name`, its
    stem shortened when a numbered input's sidecar would pass 255 bytes (atomic.fitted; an
    input of 253 bytes numbered '-1' had made its sidecar's rename fail at every start)."""
    return atomic.fitted(stem(name), len(SIDECAR_SUFFIX)) + SIDECAR_SUFFIX


def reason_name(name: str) -> str:
    """The one-line reason file next to a failed input `name` (its stem shortened when the
    name would be too long for the file system, atomic.fitted; temporaries fit themselves)."""
    return atomic.fitted(stem(name), len(REASON_SUFFIX)) + REASON_SUFFIX


OUTPUT_ROOM = len(MAPS_SUFFIX) + len("-99999")
"""Bytes that output names add to a job's base name in OUTBOX (numbered and suffixed)."""


def output_base(name: str) -> str:
    """The OUTBOX base name of input `name` before numbering: its stem, shortened when its
    outputs' names would be too long for the file system (atomic.fitted)."""
    return atomic.fitted(stem(name), OUTPUT_ROOM)


def output_names(base: str) -> list[str]:
    """What a job writes into OUTBOX under base name `base` (none may exist before)."""
    return [base + MAPS_SUFFIX, base + LOG_SUFFIX, base + NIFTI_SUFFIX]


def name_key(name: str) -> str:
    """File-name-safe identity of a file name (any length, any characters)."""
    return hashlib.sha256(name.encode("utf-8", "surrogateescape")).hexdigest()[:24]


def numbered(name: str, number: int) -> str:
    """``scan.h5``, 2 → ``scan-2.h5`` (the name itself for 0)."""
    if number == 0:
        return name
    suffix = name[len(stem(name)):]
    return f"{atomic.fitted(stem(name), len(f'-{number}{suffix}'))}-{number}{suffix}"


def free_name(directory: Path, name: str, companions: Callable[[str], list[str]]) -> str:
    """`name`, or the first ``numbered(name, k)`` for which neither it nor its companion names
    exist in `directory` (nothing is ever overwritten)."""
    for number in range(100000):
        candidate = numbered(name, number)
        if not any(os.path.lexists(directory / n) for n in [candidate, *companions(candidate)]):
            return candidate
    raise InputError(f"{directory}: no free name for {shown(name)}")


def shown(name: str) -> str:
    """`name` quoted for logs and reasons: odd characters (newlines, bad UTF-8) escaped."""
    return repr(name) if not name.isprintable() else f"'{name}'"


def is_candidate(name: str) -> bool:
    """Inbox names the watcher looks at (not dot-files: those are being written or are ours)."""
    return not name.startswith(".")


BART_NOTE = ("is BART .cfl/.hdr data, which the watcher does not take (a dataset is several "
             "files); left in the inbox: run 'blochmap reconstruct' on its description "
             "(<base>.toml), or convert it to ISMRMRD")


def is_bart(name: str) -> bool:
    """A BART array (.cfl/.hdr): a dataset is several files (k-space, trajectory, description),
    which the watcher does not take as a unit (docs/watch.md); left in the inbox, logged."""
    return files.suffix_of(Path(name), files.CFL_SUFFIXES) is not None


def is_input(name: str) -> bool:
    """Names that are jobs (everything but dot-files and sidecars; BART arrays in the inbox are
    left alone, :data:`BART_NOTE`, but listed where an older version put them)."""
    return is_candidate(name) and not name.endswith(SIDECAR_SUFFIX)


# --- the inbox -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Inbox:
    """Paths of one inbox and its outbox (absolute)."""

    root: Path
    outbox: Path

    @classmethod
    def open(cls, inbox: str, outbox: str, with_outbox: bool = True) -> "Inbox":
        """Check both are folders (created when missing) and differ, create the state folders,
        and check that all of them can be written (before anything is claimed).  Without
        `with_outbox` OUTBOX is left to `open_outbox`, for a watcher that must hold the lock
        first (a refused second watcher creates no OUTBOX)."""
        root, out = Path(inbox).absolute(), Path(outbox).absolute()
        io.files.make_directory(root, "INBOX", parents=True)
        if io.files.resolved(root) == io.files.resolved(out):
            raise InputError(f"{out}: OUTBOX must not be INBOX itself (maps would be taken as input)")
        layout = cls(root, out)
        for folder in layout.state_folders[:4]:  # processing/, done/, failed/, .blochmap/
            if io.files.resolved(out).is_relative_to(io.files.resolved(folder)):
                raise InputError(f"{out}: OUTBOX must not lie in INBOX's own folder {folder} "
                                 "(the watcher would take its maps and logs for jobs)")
        for folder in layout.state_folders:
            if folder.is_symlink():
                raise InputError(f"{folder}: is a symbolic link; the state folders of INBOX must "
                                 "be real folders inside it")
            io.files.make_directory(folder, "a state folder of INBOX", parents=True)
        check_writable(root, "INBOX")
        for folder in layout.state_folders:
            check_writable(folder, "a state folder of INBOX")
        if with_outbox:
            layout.open_outbox()
        return layout

    def open_outbox(self) -> None:
        """Create OUTBOX when missing and check that it can be written."""
        io.files.make_directory(self.outbox, "OUTBOX", parents=True)
        check_writable(self.outbox, "OUTBOX")

    @property
    def state_folders(self) -> tuple[Path, ...]:
        """The watcher's own folders inside INBOX, parents first."""
        return (self.processing, self.done, self.failed, self.root / STATE_DIR, self.jobs,
                self.finished)

    @property
    def processing(self) -> Path:
        return self.root / PROCESSING

    @property
    def done(self) -> Path:
        return self.root / DONE

    @property
    def failed(self) -> Path:
        return self.root / FAILED

    @property
    def jobs(self) -> Path:
        """One ``<id>.json`` record (and ``<id>.toml`` options) per job in processing/."""
        return self.root / STATE_DIR / "jobs"

    @property
    def finished(self) -> Path:
        """One ``<key>.json`` per input in done/: its name there and its maps file."""
        return self.root / STATE_DIR / FINISHED

    @property
    def lock(self) -> Path:
        return self.root / STATE_DIR / "lock"


def check_writable(folder: Path, what: str) -> None:
    """Refuse a folder in which this user cannot create (and so not rename or write) files: an
    empty probe file ``.blochmap-probe-…`` (a dot-file, never taken) is made and removed."""
    try:
        handle, probe = tempfile.mkstemp(prefix=PROBE_PREFIX, dir=folder)
        os.close(handle)
        os.unlink(probe)
    except OSError as error:
        raise InputError(f"{folder}: {what} is not writable by this user ({error.strerror}); "
                         "the watcher creates and renames files there") from None


def describe(error: OSError) -> str:
    """``'<file>': <what went wrong>`` of an OSError, for reasons and error lines."""
    where = f"{shown(os.fsdecode(error.filename))}: " if isinstance(error.filename, (str, bytes)) \
        else ""
    return f"{where}{error.strerror or error}"


@contextlib.contextmanager
def locked(inbox: Inbox):
    """Hold the inbox's lock (one watcher per inbox); released by the kernel even on SIGKILL."""
    handle = open(inbox.lock, "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "?"
            raise InputError(f"{inbox.root}: another blochmap watch (pid {owner}) serves this "
                             "inbox") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        yield
    finally:
        handle.close()


def held_locks() -> dict[tuple[int, int, int], set[int]] | None:
    """(device major, minor, inode) → pids of the processes that hold an exclusive (WRITE)
    flock or POSIX lock on that file, from /proc/locks (reading it takes no lock, so it
    cannot disturb a watcher or a writer that is about to lock); None where it cannot be read
    (not Linux)."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    held: dict[tuple[int, int, int], set[int]] = {}
    for line in text.splitlines():
        fields = line.split()
        if len(fields) < 6 or fields[1] == "->" or fields[3] != "WRITE":
            continue  # waiting for a lock, or a shared one
        with contextlib.suppress(ValueError):
            major, minor, inode = fields[5].split(":")
            held.setdefault((int(major, 16), int(minor, 16), int(inode)), set()).add(int(fields[4]))
    return held


def _lock_key(info: os.stat_result) -> tuple[int, int, int]:
    return os.major(info.st_dev), os.minor(info.st_dev), info.st_ino


def serving_watcher(root: Path) -> int | None:
    """The pid of the watcher that holds the lock of inbox `root` (0 when it cannot be told
    which), or None when no watcher serves it (nothing is created, changed or locked)."""
    lock = root / STATE_DIR / "lock"
    try:
        info = lock.stat()
    except OSError:
        return None
    held = held_locks()
    if held is not None:
        pids = held.get(_lock_key(info), set())
        return min(pids) if pids else None
    try:  # no /proc/locks: a shared probe (a watcher starting at that instant may be refused)
        handle = open(lock, "r")
    except OSError:
        return None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = handle.read().strip()
            return int(text) if text.isdigit() else 0
        except OSError:
            return None
        fcntl.flock(handle, fcntl.LOCK_UN)
        return None


def writer_lock(path: Path, held: dict | None) -> bool:
    """Whether another process holds an exclusive lock on `path` (an HDF5 writer's flock, or a
    POSIX write lock) by ``held`` (:func:`held_locks`); False when it cannot be told."""
    try:
        info = path.lstat()
    except OSError:
        return False
    return bool(held) and bool(held.get(_lock_key(info), set()) - {os.getpid()})


def entries(directory: Path) -> dict[str, os.stat_result]:
    """Names in `directory` (from its listing, never from user input) with their lstat."""
    found = {}
    with os.scandir(directory) as listing:
        for entry in listing:
            with contextlib.suppress(FileNotFoundError):
                found[entry.name] = entry.stat(follow_symlinks=False)
    return found


def job_names(directory: Path) -> list[str]:
    """Inputs (not sidecars, reasons or folders) in a state folder, sorted."""
    if not directory.is_dir():
        return []
    return sorted(name for name, info in entries(directory).items()
                  if is_input(name) and not stat.S_ISDIR(info.st_mode)
                  and not (directory.name == FAILED and name.endswith(REASON_SUFFIX)))


def move(source: Path, directory: Path, name: str) -> str:
    """Rename `source` into `directory` as `name` (or a numbered free name); the name used."""
    if os.path.lexists(directory / name):
        name = free_name(directory, name, lambda candidate: [])
    os.rename(source, directory / name)
    return name


# --- settling ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sighting:
    """What the watcher last saw of a file."""

    key: tuple
    """(size [bytes], mtime [ns], inode)."""
    since: float
    """Monotonic time since which `key` has not changed [s]."""
    looks: int
    """How many looks saw `key`."""


class SettleTracker:
    """Decides when a file is complete: size and mtime unchanged for ``settle`` seconds, seen
    by the watcher itself or (for files moved in, whose mtime is old) by their mtime."""

    def __init__(self, settle: float, clock=time.monotonic, wall=time.time):
        self.settle, self.clock, self.wall = settle, clock, wall
        self.seen: dict[str, Sighting] = {}

    def look(self, files: dict[str, os.stat_result]) -> list[str]:
        """Update with the current regular files; the settled names, oldest sighting first."""
        now = self.clock()
        current = {}
        for name, info in files.items():
            key = (info.st_size, info.st_mtime_ns, info.st_ino)
            before = self.seen.get(name)
            current[name] = (Sighting(key, now, 1) if before is None or before.key != key
                             else dataclasses.replace(before, looks=before.looks + 1))
        self.seen = current
        quiet_since = self.wall() - self.settle
        settled = [name for name, sight in current.items()
                   if now - sight.since >= self.settle
                   or (sight.looks >= 2 and files[name].st_mtime <= quiet_since)]
        return sorted(settled, key=lambda name: (current[name].since, name))


# --- job records ---------------------------------------------------------------------------


@dataclass(frozen=True)
class JobRecord:
    """The crash-safe state of one job in processing/ (``INBOX/.blochmap/jobs/<id>.json``)."""

    name: str
    """Input name in processing/."""
    output: str
    """Base name in OUTBOX: maps ``<output>.maps.h5``, log ``<output>.log``."""
    sidecar: str | None = None
    """Name of the sidecar options file that travels with the input."""
    attempts: int = 0
    """How often the job was started."""
    claimed: str = ""
    """When the input was taken (local ISO time)."""
    started: str = ""
    """When the last attempt started (local ISO time)."""
    pid: int | None = None
    """Process (group) id of the running child, for cleaning up after a crash."""
    final: str | None = None
    """Set before finishing: "done" or "failed" (the moves then complete even after a crash)."""
    final_name: str = ""
    """Name of the input in done/ or failed/ once `final` is set."""
    reason: str = ""
    """One-line reason of a failure."""
    outbox: str = ""
    """OUTBOX (absolute) of the watcher that last started the job; empty in records of older
    versions (``blochmap status`` then names the maps file by its base name)."""

    @property
    def key(self) -> str:
        """File-name-safe identity of the input name (any length, any characters)."""
        return name_key(self.name)


def now_text() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


class Records:
    """Reads and writes job records in ``INBOX/.blochmap/jobs``."""

    def __init__(self, folder: Path):
        self.folder = folder

    def path(self, record: JobRecord, suffix: str = ".json") -> Path:
        return self.folder / (record.key + suffix)

    def save(self, record: JobRecord) -> JobRecord:
        atomic.write_text(self.path(record), json.dumps(dataclasses.asdict(record), indent=1))
        return record

    def delete(self, record: JobRecord) -> None:
        for suffix in (".json", ".toml", PROTOCOL_SUFFIX):
            self.path(record, suffix).unlink(missing_ok=True)

    def load(self, name: str) -> JobRecord | None:
        """The record of the input `name`, None when there is none (or it cannot be read)."""
        record = self._read(self.folder / (name_key(name) + ".json"))
        return record if record is not None and record.name == name else None

    def load_all(self) -> dict[str, JobRecord]:
        """Every readable record by input name (a half-written one cannot exist; one from
        another blochmap version that does not fit is skipped)."""
        records = {}
        for path in sorted(self.folder.glob("*.json")) if self.folder.is_dir() else []:
            record = self._read(path)
            if record is not None:
                records[record.name] = record
        return records

    @staticmethod
    def _read(path: Path) -> JobRecord | None:
        with contextlib.suppress(OSError, ValueError, TypeError):
            return JobRecord(**json.loads(path.read_text()))
        return None


# --- options -------------------------------------------------------------------------------


CONFIG_TABLES = ("reconstruct", "watch", "protocol")
"""Tables of a watcher config (``--config``)."""
SIDECAR_TABLES = ("reconstruct", "job", "protocol")
"""Tables of a sidecar ``INBOX/<stem>.toml``."""
FLIP_ANGLE_KEYS = ("flip_angle_deg", "flip_angles_deg")
"""One setting (constant or per-TR flip angle): a sidecar giving either replaces both."""
B1_KEYS = ("b1_file", "estimate_b1")
"""One setting (B1 given or estimated): a sidecar giving either replaces both."""
MISPLACED_TABLES = {
    "job": "[job] is the table of a sidecar INBOX/<stem>.toml; in the watcher config, timeout, "
           "ranks and nifti go into [watch]",
    "watch": "[watch] is the table of the watcher config (--config); a sidecar sets its job's "
             "timeout, ranks and nifti in [job]"}
"""Why a table of the sidecar is refused in the config, and the other way round."""


def table_of(document: dict, name: str, what: str) -> dict:
    """The table `name` of a TOML document ({} when absent); one line when it is not a table."""
    table = document.get(name, {})
    if not isinstance(table, dict):
        raise InputError(f"{what}: [{name}] must be a table")
    return dict(table)


def reconstruct_table(document: dict, what: str, tables: tuple[str, ...] = CONFIG_TABLES) -> dict:
    """The [reconstruct] options of a watcher config (`tables`: :data:`CONFIG_TABLES`) or sidecar
    (:data:`SIDECAR_TABLES`), unknown names and the other file's tables refused."""
    misplaced = sorted(set(document) & set(MISPLACED_TABLES) - set(tables))
    if misplaced:
        raise InputError(f"{what}: {MISPLACED_TABLES[misplaced[0]]}")
    if "reconstruct" in document:
        table, others = table_of(document, "reconstruct", what), set(document) - set(tables)
    else:  # the fields at the top level, as `blochmap reconstruct --config` allows
        table, others = {k: v for k, v in document.items() if k not in tables}, set()
    unknown = sorted(set(table) - FIELDS) + sorted(others)
    if unknown:
        raise InputError(f"{what}: unknown option(s) {', '.join(unknown)} (tables: "
                         f"{', '.join(f'[{t}]' for t in CONFIG_TABLES)} in the config, "
                         f"{', '.join(f'[{t}]' for t in SIDECAR_TABLES)} in a sidecar)")
    return dict(table)


def watch_table(document: dict, what: str, allowed=SETTING_NAMES, table="watch") -> dict:
    """The watcher settings of a config ([watch]) or sidecar ([job])."""
    values = table_of(document, table, what)
    unknown = sorted(set(values) - set(allowed))
    if unknown:
        raise InputError(f"{what}: unknown [{table}] option(s) {', '.join(unknown)}; "
                         f"known: {', '.join(allowed)}")
    return values


def protocol_table(document: dict, what: str) -> dict:
    """The [protocol] table of a watcher config or sidecar (keys of ``service.io.PROTOCOL_KEYS``,
    TOML units), each value checked on its own; {} without one.  What needs the whole protocol
    (TE < TR, one flip angle per TR, …) is checked by the reconstruction, with the header."""
    table = table_of(document, "protocol", what)
    io.ProtocolTable(dict(table), what)  # unknown keys and bad values: one line
    return table


def layered(base: dict, top: dict, linked: tuple[str, ...] = ()) -> dict:
    """`base` under `top`, key by key; when `top` sets one of the `linked` keys (one setting
    spread over several keys, e.g. :data:`FLIP_ANGLE_KEYS`), none of them is kept from `base`."""
    merged = dict(base)
    if any(top.get(key) for key in linked):
        for key in linked:
            merged.pop(key, None)
    merged.update(top)
    return merged


FILE_OPTIONS = {"b1_file": ("a B1 map", "b1/scan_b1.h5"),
                "b0_file": ("a B0 (off-resonance) map", "b0/scan_b0.h5"),
                "seq_file": ("a sequence file", "sequences/scan_seq.toml")}
"""Options naming a file (what it is, an example path inside INBOX): see :func:`file_option`."""


def file_option(options: dict, key: str, folder: Path, what: str, inside: Path | None = None) -> dict:
    """`options` with the file named by `key` (``b1_file`` of [reconstruct], ``seq_file`` of
    [protocol]; if set) made absolute against `folder` and checked to be an existing file,
    inside `inside` when given (a sidecar may only name a file in INBOX)."""
    value = options.get(key)
    if value is None:
        return options
    if not isinstance(value, str) or not value:
        raise InputError(f"{what}: {key} must be a file name, got {value!r}")
    noun, example = FILE_OPTIONS[key]
    path = Path(folder, value).absolute()
    if inside is not None and not path.resolve().is_relative_to(inside.resolve()):
        raise InputError(f"{what}: {key} {shown(value)} is outside INBOX; a sidecar names "
                         f"{noun} inside INBOX, relative to it (e.g. {example})")
    if not path.is_file():
        raise InputError(f"{what}: {key} {shown(str(path))} is not an existing file")
    return {**options, key: str(path)}


def sequence_layer(base: dict, top: dict) -> dict:
    """The inbox's [protocol] `base` without what a sidecar's `top` replaces as one setting:
    a sidecar's ``seq_file`` replaces the inbox's sequence keys (tr_s, te_s, flip angles, RF
    pulse, sequence_type, ti_s: ``io.raw.SEQUENCE_FILE_DEFINES``), and a sidecar's sequence
    keys replace the inbox's ``seq_file``."""
    if "seq_file" in top:
        return {key: value for key, value in base.items() if key not in SEQUENCE_FILE_DEFINES}
    if any(key in top for key in SEQUENCE_FILE_DEFINES):
        return {key: value for key, value in base.items() if key != "seq_file"}
    return base


MAP_FILE_KEYS = ("b1_file", "b0_file")
"""[reconstruct] options naming a measured map."""


def map_file_options(options: dict, folder: Path, what: str, inside: Path | None = None) -> dict:
    """`options` with ``b1_file`` and ``b0_file`` checked and made absolute (:func:`file_option`);
    the child reads the B0 map through its config, the B1 map through ``--b1-map``."""
    for key in MAP_FILE_KEYS:
        options = file_option(options, key, folder, what, inside)
    return options


def toml_text(table: str, values: dict) -> str:
    """A one-table TOML document (values: bool, int, float, str, lists, flat dicts)."""
    def value(item):
        if isinstance(item, bool):
            return "true" if item else "false"
        if isinstance(item, (int, float)):
            return repr(item)
        if isinstance(item, str):
            return json.dumps(item, ensure_ascii=False).replace("\x7f", "\\u007f")
        if isinstance(item, (list, tuple)):
            return "[" + ", ".join(value(element) for element in item) + "]"
        if isinstance(item, dict):
            return "{" + ", ".join(f"{value(str(k))} = {value(v)}" for k, v in item.items()) + "}"
        raise TypeError(f"cannot write {item!r} as TOML")
    lines = [f"{name} = {value(item)}" for name, item in values.items() if item is not None]
    return f"[{table}]\n" + "\n".join(lines) + "\n"


@dataclass(frozen=True)
class JobOptions:
    """The options of one job: reconstruction config and protocol text, runner settings."""

    config_toml: str
    """Complete, validated ``[reconstruct]`` table for ``blochmap reconstruct --config``."""
    settings: WatchSettings
    protocol_toml: str | None = None
    """``[protocol]`` table for ``blochmap reconstruct --protocol``; None: nothing given, the
    input's own header is used."""
    b1_map: str | None = None
    """Absolute path of the fixed B1 map (``b1_file``) for ``--b1-map``."""


def job_options(base: dict, settings: WatchSettings, sidecar: Path | None,
                protocol: dict | None = None, inbox: Path | None = None) -> JobOptions:
    """Watcher options (config file, then command line: `base`; the config's [protocol]:
    `protocol`) under the sidecar's options, key by key.  A sidecar's ``b1_file`` and
    ``b0_file`` are relative to `inbox` and must lie inside it.

    Raises InputError (one line naming the sidecar) when the merged options are invalid.
    """
    values, job, table = dict(base), {}, dict(protocol or {})
    where = "options"
    if sidecar is not None:
        where = f"sidecar {shown(sidecar.name)}"
        try:  # named as the sidecar: its processing/ path is gone once it is failed
            document = io.read_toml(sidecar, "sidecar")
        except InputError as error:
            raise InputError(f"{where}: {str(error).removeprefix(f'{sidecar}: ')}") from None
        own = reconstruct_table(document, where, SIDECAR_TABLES)
        if inbox is not None:
            own = map_file_options(own, inbox, where, inside=inbox)
        values = layered(values, own, B1_KEYS)
        job = watch_table(document, where, JOB_SETTING_NAMES, table="job")
        own_protocol = protocol_table(document, where)
        if inbox is not None:
            own_protocol = file_option(own_protocol, "seq_file", inbox, where, inside=inbox)
        table = layered(sequence_layer(table, own_protocol), own_protocol, FLIP_ANGLE_KEYS)
    try:
        config = load_config(None, values)
        job_settings = dataclasses.replace(settings, **job)
    except InputError as error:
        raise InputError(f"{where}: {error}") from None
    return JobOptions(toml_text("reconstruct", config.to_dict()), job_settings,
                      toml_text("protocol", table) if table else None, config.b1_file)


def output_complete(path: Path) -> bool:
    """True when `path` is a readable maps file (the contract of ``blochmap reconstruct``)."""
    return maps_attributes(path) is not None


def maps_attributes(path: Path) -> dict | None:
    """The attributes of a readable maps file (``service.io.read_maps_attributes``), else None."""
    try:
        return io.read_maps_attributes(path)
    except (InputError, OSError, ValueError, KeyError):
        return None


def nifti_complete(folder: Path, maps: Path) -> bool:
    """True when `folder` holds the NIfTI file of every map in the maps file `maps`
    (T1, T2 unless IR-FLASH, M0 and, if there is one, B1 and B0; each written atomically by the
    reconstruction)."""
    from blochmap.service.io.nifti import NIFTI_MAPS  # nibabel only where NIfTI maps are asked for

    attributes = maps_attributes(maps)
    return attributes is not None and all(
        (folder / f"{name}.nii.gz").is_file() for name in NIFTI_MAPS if name in attributes["units"])


def converged(maps: Path) -> bool | None:
    """The ``converged`` attribute of a maps file (False: the final Gauss–Newton residual stayed
    above half the first step's, the model does not explain the data, or the run stopped while
    the regularization still held the maps back); None when unknown (no readable file, or one
    written before blochmap recorded it)."""
    attributes = maps_attributes(maps)
    value = None if attributes is None else attributes.get("converged")
    return None if value is None else bool(value)


def convergence_note(maps: Path) -> str:
    """`` (converged)``, `` NOT CONVERGED (…)`` or "" (unknown), for the watcher's log."""
    return {True: " (converged)", None: "",
            False: " NOT CONVERGED (converged = false in the maps file: the model does not "
                   "explain the data, or too few steps; see the job's log)"}[converged(maps)]


# --- running a job -------------------------------------------------------------------------


@dataclass(frozen=True)
class JobSpec:
    """One attempt of a job as the runner sees it (absolute paths)."""

    input: Path
    output: Path
    """Maps file to write."""
    log: Path
    """Log file to append the job's output to."""
    config: Path
    """TOML with the job's [reconstruct] options."""
    settings: WatchSettings
    protocol: Path | None = None
    """TOML with the job's [protocol] table (``--protocol``); None: the input's header alone."""
    nifti: Path | None = None
    """Folder for the NIfTI maps (``--nifti``); None: none asked for."""
    b1_map: Path | None = None
    """Fixed B1 map (``--b1-map``); None: none given."""


@dataclass(frozen=True)
class RunResult:
    """How an attempt ended."""

    status: str
    """"ok", "error" (bad input, exit 2), "crash", "timeout" or "stopped" (watcher stopping)."""
    detail: str = ""
    """One line: what went wrong."""


Runner = Callable[[JobSpec, Callable[[], bool], Callable[[int], None]], RunResult]
"""runner(spec, should_stop, on_start(pid)) → RunResult."""


PR_SET_PDEATHSIG = 1
try:  # looked up here, in the watcher: the child between fork and exec only calls it
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _PRCTL = None


def die_with_parent(parent: int) -> Callable[[], None]:
    """``preexec_fn`` for a job: in the child, ask for SIGKILL when the watcher dies (Linux), so
    no job outlives it.  A watcher that died before the request (between fork and prctl) sends
    nothing, so the child then checks that `parent` is still its parent and else kills itself."""
    def request() -> None:
        if _PRCTL is not None:
            _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)
    return request


def mpiexec_path() -> str:
    """``mpiexec`` beside this Python (the virtual environment), else on PATH."""
    beside = Path(sys.executable).parent / "mpiexec"
    found = str(beside) if beside.exists() else shutil.which("mpiexec")
    if not found:
        raise InputError("--ranks > 1 needs mpiexec, found neither beside "
                         f"{sys.executable} nor on PATH")
    return found


def reconstruct_command(spec: JobSpec) -> list[str]:
    """``python -m blochmap.service.cli reconstruct IN -o OUT --config C [--protocol P] [--nifti DIR]
    [--b1-map B1]``, under mpiexec for ranks > 1."""
    command = [sys.executable, "-m", "blochmap.service.cli", "reconstruct", str(spec.input),
               "-o", str(spec.output), "--config", str(spec.config)]
    for option, path in (("--protocol", spec.protocol), ("--nifti", spec.nifti),
                         ("--b1-map", spec.b1_map)):
        if path is not None:
            command += [option, str(path)]
    if spec.settings.ranks > 1:
        command = [mpiexec_path(), "-n", str(spec.settings.ranks), *command]
    return command


class ChildRunner:
    """Runs each attempt as ``blochmap reconstruct`` in its own process group."""

    def __init__(self, command: Callable[[JobSpec], list[str]] = reconstruct_command,
                 grace: float = STOP_GRACE):
        self.command, self.grace = command, grace

    def __call__(self, spec: JobSpec, should_stop, on_start) -> RunResult:
        command = self.command(spec)
        with open(spec.log, "ab") as log:
            log.write(f"$ {shlex.join(command)}\n".encode("utf-8", "backslashreplace"))
            log.flush()
            child = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=die_with_parent(os.getpid()),
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            on_start(child.pid)
        except BaseException:  # e.g. its record cannot be written: no job runs unrecorded
            self._stop(child)
            raise
        limit = spec.settings.timeout or float("inf")
        started = time.monotonic()
        while True:
            with contextlib.suppress(subprocess.TimeoutExpired):
                status = child.wait(timeout=0.2)
                return self._result(status, spec.log)
            if should_stop():
                self._stop(child)
                return RunResult("stopped", "the watcher is stopping")
            if time.monotonic() - started > limit:
                self._stop(child)
                return RunResult("timeout", f"stopped after the job timeout of {limit:g} s")

    def _stop(self, child: subprocess.Popen) -> None:
        """SIGTERM to the job's process group, SIGKILL after the grace time."""
        for sig, wait in ((signal.SIGTERM, self.grace), (signal.SIGKILL, None)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=wait)
                return

    @staticmethod
    def _result(status: int, log: Path) -> RunResult:
        if status == 0:
            return RunResult("ok")
        last = last_error(log)
        if status == 2:
            return RunResult("error", last or "blochmap reconstruct refused the input")
        how = (f"killed by {signal.Signals(-status).name}" if status < 0
               else f"exit status {status}")
        if status == -signal.SIGKILL and not last.startswith(("blochmap", "Traceback")):
            # its last line is progress ('Gauss-Newton step 8/14 …'), no reason: SIGKILL from
            # outside, most often the kernel's out-of-memory killer
            last = "by another process or the kernel (out of memory?); the log's last line: " + last
        return RunResult("crash", f"crashed ({how})" + (f": {last}" if last else ""))


def last_error(log: Path) -> str:
    """The last ``blochmap: error:`` message of a log, else its last non-empty line."""
    try:
        with open(log, "rb") as handle:
            handle.seek(max(0, handle.seek(0, os.SEEK_END) - 16384))
            lines = handle.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return ""
    lines = [line.strip() for line in lines if line.strip() and not line.startswith("$ ")]
    errors = [line.removeprefix("blochmap: error:").strip() for line in lines
              if line.startswith("blochmap: error:")]
    found = (errors or lines or [""])[-1]
    return found[:REASON_LENGTH]


PROTOCOL_OPTION = re.compile(r"(?:an? )?--protocol(?: TOML)?(?: file)?")


def in_watch_terms(reason: str, protocol: Path, sidecar: str) -> str:
    """A reconstruct refusal as the watch user can act on it: ``blochmap reconstruct``'s
    ``--protocol`` is the [protocol] table of the input's sidecar or of the watch config, and the
    job's merged protocol file (the watcher's own, removed with the job) is named as those."""
    reason = reason.replace(f" (with {protocol})", " (with the [protocol] tables given)")
    table = f"a [protocol] table (sidecar {shown(sidecar)} or the watch --config)"
    return PROTOCOL_OPTION.sub(lambda _: table, reason)  # a function: a name's '\\' is no escape


def kill_leftover(pid: int | None, input_path: Path) -> bool:
    """Kill a job's process group that survived its watcher, if that pid still runs this job."""
    if not pid:
        return False
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    if os.fsencode(str(input_path)) not in command:
        return False
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)
    for _ in range(50):  # until it is dead (at most 5 s)
        if process_gone(pid):
            break
        time.sleep(0.1)
    return True


def process_gone(pid: int) -> bool:
    """True when `pid` runs no more: no such process, or a zombie (dead, not yet reaped by
    whoever adopted it; init may take a while)."""
    try:
        status = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return status.rpartition(")")[2].split()[:1] == ["Z"]


# --- the watcher ---------------------------------------------------------------------------


def default_log(message: str) -> None:
    """Timestamped line on stderr."""
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} blochmap watch: {message}", file=sys.stderr,
          flush=True)


def is_regular(path: Path) -> bool:
    """A regular file itself, not a symbolic link to one."""
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


class Watcher:
    """The queue: claims settled inbox files one at a time, runs them, files the results."""

    def __init__(self, inbox: Inbox, settings: WatchSettings, base_options: dict,
                 runner: Runner | None = None, log: Log = default_log,
                 protocol: dict | None = None):
        """`base_options`: [reconstruct] options of every job; `protocol`: the config's
        [protocol] table (both under each sidecar's)."""
        self.inbox, self.settings, self.base_options = inbox, settings, base_options
        self.protocol = dict(protocol or {})
        self.runner = runner or ChildRunner()
        self.log = log
        self.records = Records(inbox.jobs)
        self.tracker = SettleTracker(settings.settle)
        self.noted: set[str] = set()
        self.hinted: set[str] = set()  #: sidecars logged as belonging to no input
        self.writing: set[str] = set()  #: inputs logged as locked by a writer

    def run(self, should_stop: Callable[[], bool], wait: Callable[[float], None],
            once: bool = False) -> None:
        """Recover, then serve until `should_stop()` (or, with `once`, until the inbox is empty).

        `wait(seconds)` pauses between looks and should return early when stopping."""
        self.recover(should_stop)
        while not should_stop():
            ready, waiting = self.look()
            if ready:
                try:
                    self.take(ready[0], should_stop)
                except OSError as error:  # e.g. permissions: log, keep serving
                    self.note(ready[0], f"cannot be taken ({error})")
                    wait(self.settings.poll)
            elif once and not waiting:
                return
            else:
                wait(self.settings.poll)

    # looking and claiming

    def look(self) -> tuple[list[str], bool]:
        """Settled inputs ready to claim (oldest first), and whether any input still settles."""
        files = {}
        for name, info in entries(self.inbox.root).items():
            if not is_candidate(name) or name in self.noted:
                continue
            if is_bart(name):
                self.note(name, BART_NOTE)
                continue
            if stat.S_ISREG(info.st_mode):
                files[name] = info
            elif stat.S_ISDIR(info.st_mode):
                if name not in (PROCESSING, DONE, FAILED):
                    self.note(name, "is a folder; the watcher only takes files")
            elif is_input(name):
                self.reject(name, "is a symbolic link or special file; copy or move the file "
                                  "itself into the inbox")
            elif name.endswith(SIDECAR_SUFFIX):  # was skipped without a word
                self.note(name, "is a symbolic link or special file, and a sidecar is read only "
                                "as a regular file: its input runs without it (copy the file "
                                "itself into the inbox)")
        settled = self.tracker.look(files)
        self.hint_sidecars(files)
        ready = [name for name in settled if is_input(name)
                 and (sidecar_name(name) not in files or sidecar_name(name) in settled)]
        if ready:  # /proc/locks read once per look
            held = held_locks()
            ready = [name for name in ready if not self.being_written(name, held)]
        waiting = any(is_input(name) and name not in ready for name in files)  # BART: skipped
        return ready, waiting

    def being_written(self, name: str, held) -> bool:
        """Whether another process holds a lock on input `name` (logged once): HDF5 writers lock
        the file while it is open, so a converter that writes in place and pauses longer than
        --settle had its file taken, and the job failed with 'cannot read the HDF5 file, is it
        truncated or damaged? (… unable to lock file …)'; it now waits.  A writer without
        locks (HDF5_USE_FILE_LOCKING=FALSE, some network file systems) cannot be seen so."""
        if not writer_lock(self.inbox.root / name, held):
            self.writing.discard(name)
            return False
        if name not in self.writing:
            self.writing.add(name)
            self.log(f"{shown(name)} is locked by the process writing it; waiting until it "
                     "is closed")
        return True

    def hint_sidecars(self, files: dict) -> None:
        """Log once about a sidecar that two inputs share (``a.toml`` of ``a.h5`` and ``a.dat``:
        it goes with the first taken), and about one that belongs to no input but whose name
        an input's starts with (``P.toml`` beside ``P.ismrmrd.h5``, whose sidecar is
        ``P.ismrmrd.toml``): it is left where it is and would be taken if its input came."""
        owners_of: dict[str, list[str]] = {}  # sidecar name → the inputs whose sidecar it is
        for name in sorted(files):
            if is_input(name):
                owners_of.setdefault(sidecar_name(name), []).append(name)
        sidecars = set(owners_of)
        for name in sorted(sidecars & set(files) - self.hinted):  # one sidecar, two inputs
            owners = owners_of[name]
            if len(owners) > 1:
                self.hinted.add(name)
                self.log(f"warning: {shown(name)} is the sidecar of {len(owners)} inputs "
                         f"({', '.join(map(shown, owners))}): it goes with the first taken, the "
                         "others run without it (give each input its own name stem)")
        for name in files:
            if not name.endswith(SIDECAR_SUFFIX) or name in sidecars or name in self.hinted:
                continue
            owners = [other for other in files if is_input(other)
                      and other.startswith(stem(name) + ".")]
            if owners:
                self.hinted.add(name)
                self.log(f"{shown(name)} is no input's sidecar: the sidecar of {shown(owners[0])} "
                         f"is {shown(sidecar_name(owners[0]))} (its name without the last suffix)")

    def note(self, name: str, message: str) -> None:
        """Log something about an inbox entry once (and leave the entry alone from then on)."""
        if name not in self.noted:
            self.noted.add(name)
            self.log(f"ignoring {shown(name)}: {message}")

    def reject(self, name: str, reason: str) -> None:
        """Move an entry the watcher cannot take straight to failed/ with its reason."""
        final = free_name(self.inbox.failed, name, lambda n: [reason_name(n)])
        try:
            os.rename(self.inbox.root / name, self.inbox.failed / final)
        except FileNotFoundError:
            return
        atomic.write_text(self.inbox.failed / reason_name(final), f"{shown(name)} {reason}\n")
        self.log(f"failed {shown(name)} → failed/{shown(final)}: {reason}")

    def take(self, name: str, should_stop) -> None:
        """Claim `name` (record first, then the rename) and run it."""
        base = free_name(self.inbox.outbox, output_base(name), output_names)
        sidecar = sidecar_name(name) if is_regular(self.inbox.root / sidecar_name(name)) else None
        record = self.records.save(JobRecord(name=name, output=base, sidecar=sidecar,
                                             claimed=now_text(), outbox=str(self.inbox.outbox)))
        try:
            os.rename(self.inbox.root / name, self.inbox.processing / name)
        except OSError as error:  # gone (nothing to do) or cannot be moved (stays in INBOX)
            self.records.delete(record)
            if isinstance(error, FileNotFoundError):
                return
            raise
        with self.failing_on_os_error(name, record):
            self._claim_sidecar(record)
            self.log(f"claimed {shown(name)} → {shown(str(self._maps(record)))}")
            self.run_job(record, should_stop)

    def _claim_sidecar(self, record: JobRecord) -> None:
        if record.sidecar and is_regular(self.inbox.root / record.sidecar) \
                and not os.path.lexists(self.inbox.processing / record.sidecar):
            os.rename(self.inbox.root / record.sidecar, self.inbox.processing / record.sidecar)

    # running

    def run_job(self, record: JobRecord, should_stop) -> None:
        """The job's options (an invalid sidecar fails it), then its attempts."""
        try:
            options = self._options(record)
        except InputError as error:
            self.finish(record, FAILED, str(error))
            return
        self._run(record, self._spec(record, options), options, should_stop)

    def _run(self, record: JobRecord, spec: JobSpec, options: JobOptions, should_stop) -> None:
        """Attempts until done, failed, or stopped (then the input stays in processing/)."""
        while True:
            record = self.records.save(dataclasses.replace(
                record, attempts=record.attempts + 1, started=now_text(), pid=None,
                outbox=str(self.inbox.outbox)))
            result, seconds = self._attempt(spec, record, options, should_stop)
            if result.status == "stopped":
                self.records.save(dataclasses.replace(record, attempts=record.attempts - 1,
                                                      pid=None))
                self.log(f"stopped {shown(record.name)}; it stays in processing/ and runs "
                         "again on restart")
                return
            if result.status == "ok":
                missing = self._missing_output(spec)
                if not missing:
                    self.finish(record, DONE, f"in {seconds:.1f} s")
                    return
                result = RunResult("error", f"finished without writing {missing}")
            if result.status == "crash" and record.attempts < MAX_ATTEMPTS:
                self.log(f"{shown(record.name)} {result.detail}; trying again")
                continue
            self.finish(record, FAILED, result.detail)
            return

    def _spec(self, record: JobRecord, options: JobOptions) -> JobSpec:
        """The job's files in its working area ``INBOX/.blochmap/jobs/`` (config, protocol;
        written atomically, never beside the input) and its JobSpec."""
        config = self.records.path(record, ".toml")
        atomic.write_text(config, options.config_toml)
        protocol = None
        if options.protocol_toml is not None:
            protocol = self.records.path(record, PROTOCOL_SUFFIX)
            atomic.write_text(protocol, options.protocol_toml)
        return JobSpec(self.inbox.processing / record.name, self._maps(record),
                       self._log_path(record), config, options.settings, protocol=protocol,
                       nifti=self._nifti(record) if options.settings.nifti else None,
                       b1_map=Path(options.b1_map) if options.b1_map else None)

    @staticmethod
    def _missing_output(spec: JobSpec) -> str:
        """What of the job's outputs is missing or incomplete ("" when nothing is)."""
        if not output_complete(spec.output):
            return "a valid maps file"
        if spec.nifti is not None and not nifti_complete(spec.nifti, spec.output):
            return f"the NIfTI maps into {shown(str(spec.nifti))}"
        return ""

    def _attempt(self, spec: JobSpec, record: JobRecord, options: JobOptions,
                 should_stop) -> tuple[RunResult, float]:
        """One run of the job, with a header and a footer in its log; (result, seconds).  A log
        that cannot be written fails the attempt: the job's output would be lost."""
        try:
            append_log(spec.log, f"=== {now_text()} blochmap watch: {shown(record.name)}, "
                                 f"attempt {record.attempts} of {MAX_ATTEMPTS}, ranks "
                                 f"{options.settings.ranks}, timeout "
                                 f"{options.settings.timeout:g} s"
                                 f"{', NIfTI maps' if options.settings.nifti else ''}\n"
                                 f"{options.config_toml}{options.protocol_toml or ''}")
        except OSError as error:
            return RunResult("error", f"cannot write the job's log ({describe(error)})"), 0.0
        started = time.monotonic()
        try:
            result = self.runner(spec, should_stop, lambda pid: self.records.save(
                dataclasses.replace(record, pid=pid)))
        except (InputError, OSError) as error:  # e.g. no mpiexec for a sidecar's ranks
            result = RunResult("error", f"cannot start the job ({error})")
        seconds = time.monotonic() - started
        with contextlib.suppress(OSError):  # the outcome is filed all the same
            append_log(spec.log, f"=== {result.status} after {seconds:.1f} s {result.detail}")
        return result, seconds

    def _options(self, record: JobRecord) -> JobOptions:
        sidecar = self.inbox.processing / record.sidecar if record.sidecar else None
        if sidecar is not None and not is_regular(sidecar):
            sidecar = None
        return job_options(self.base_options, self.settings, sidecar, self.protocol,
                           self.inbox.root)

    def _maps(self, record: JobRecord) -> Path:
        return self.inbox.outbox / (record.output + MAPS_SUFFIX)

    def _log_path(self, record: JobRecord) -> Path:
        return self.inbox.outbox / (record.output + LOG_SUFFIX)

    def _nifti(self, record: JobRecord) -> Path:
        return self.inbox.outbox / (record.output + NIFTI_SUFFIX)

    # finishing

    def finish(self, record: JobRecord, state: str, reason: str) -> None:
        """Announce the outcome in the record, then move input and sidecar out of processing/."""
        folder = self.inbox.root / state
        companions = (lambda n: [filed_sidecar_name(n), reason_name(n)]) if state == FAILED \
            else (lambda n: [filed_sidecar_name(n)])
        final = free_name(folder, record.name, companions)
        if state == FAILED:  # the input's path where it ends up; the log gets the reason too
            reason = reason.replace(str(self.inbox.processing / record.name), str(folder / final))
            reason = in_watch_terms(reason, self.records.path(record, PROTOCOL_SUFFIX),
                                    sidecar_name(record.name))
            if str(folder / final) not in reason:  # a timeout, a crash: name the input too
                reason = f"{folder / final}: {reason}"
            with contextlib.suppress(OSError):  # then the reason does not name the log
                append_log(self._log_path(record), f"=== {now_text()} blochmap watch: "
                           f"{shown(record.name)} failed: {reason}")
                reason = f"{reason} (log: {shown(str(self._log_path(record)))})"
            reason = " ".join(reason.split())
        self.complete(self.records.save(dataclasses.replace(
            record, final=state, final_name=final, reason=reason, pid=None)))

    def complete(self, record: JobRecord) -> None:
        """The moves a finished record announces (repeatable: what is moved is skipped)."""
        folder = self.inbox.root / record.final
        if record.final == FAILED and not os.path.lexists(folder / reason_name(record.final_name)):
            atomic.write_text(folder / reason_name(record.final_name), record.reason + "\n")
        if record.sidecar and os.path.lexists(self.inbox.processing / record.sidecar):
            move(self.inbox.processing / record.sidecar, folder,
                 filed_sidecar_name(record.final_name))
        if os.path.lexists(self.inbox.processing / record.name):
            move(self.inbox.processing / record.name, folder, record.final_name)
        filed = os.path.lexists(folder / record.final_name)  # else moved away by hand
        what = record.reason
        if record.final == DONE:
            if filed:
                atomic.write_text(self.inbox.finished / (name_key(record.final_name) + ".json"),
                                  json.dumps({"name": record.final_name, "input": record.name,
                                              "output": str(self._maps(record))}))
            what = shown(str(self._maps(record))) + convergence_note(self._maps(record))
        self.records.delete(record)
        where = (f"{record.final}/{shown(record.final_name)}" if filed else
                 f"nowhere: the input had left processing/ (moved away by hand?)")
        self.log(f"{record.final} {shown(record.name)} → {where}: {what}")

    @contextlib.contextmanager
    def failing_on_os_error(self, name: str, record: JobRecord | None):
        """Run steps of the claimed job `name`: an OSError (a file or folder the watcher cannot
        write, a full disk) fails the job with that reason instead of leaving it in
        processing/; when not even that works, the watcher stops with one line (InputError) and
        the job's record stays, so that the next start finishes it."""
        try:
            yield
        except OSError as error:
            problem = describe(error)
            try:
                self._file_after_error(name, self.records.load(name) or record, problem)
            except OSError as second:
                raise InputError(f"{self.inbox.processing / name}: cannot be filed after "
                                 f"{problem} ({describe(second)}); it stays in processing/ "
                                 "until the next start") from None

    def _file_after_error(self, name: str, record: JobRecord | None, problem: str) -> None:
        """Finish what `record` announces, else fail the job `name` with `problem`."""
        if record is not None and record.final is not None:
            self.complete(record)
        elif os.path.lexists(self.inbox.processing / name):
            if record is None:
                record = self._orphan(name)
            self.finish(record, FAILED, f"the watcher could not go on with the job: {problem}")
        else:  # not claimed, or filed already
            self.log(f"{shown(name)}: {problem}")

    # recovery after a crash

    def recover(self, should_stop) -> None:
        """Finish or re-run what a previous watcher left in processing/."""
        records = self.records.load_all()
        for name in job_names(self.inbox.processing):
            if should_stop():
                return
            with self.failing_on_os_error(name, records.get(name)):
                self.resume(records.pop(name, None) or self._orphan(name), should_stop)
        for record in records.values():  # claimed but never renamed, or finished but kept
            if record.final is None and record.sidecar \
                    and is_regular(self.inbox.processing / record.sidecar):
                move(self.inbox.processing / record.sidecar, self.inbox.root, record.sidecar)
            self.records.delete(record)

    def _orphan(self, name: str) -> JobRecord:
        """A record for an input found in processing/ without one (claimed a moment before a
        crash, or put there by hand); its maps are the default ones if their source matches."""
        output = output_base(name)
        if not maps_of(self.inbox.outbox / (output + MAPS_SUFFIX), name, self.inbox.processing / name):
            output = free_name(self.inbox.outbox, output, output_names)
        sidecar = sidecar_name(name) if is_regular(self.inbox.processing / sidecar_name(name)) \
            else None
        return self.records.save(JobRecord(name=name, output=output, sidecar=sidecar,
                                           claimed=now_text(), outbox=str(self.inbox.outbox)))

    def resume(self, record: JobRecord, should_stop) -> None:
        """One job left in processing/: finish its moves, skip it if its maps are complete,
        fail it after MAX_ATTEMPTS starts, else run it again."""
        if record.final is not None:
            self.complete(record)
            return
        self._claim_sidecar(record)
        if kill_leftover(record.pid, self.inbox.processing / record.name):
            self.log(f"killed the leftover job process group {record.pid} of {shown(record.name)}")
        remove_temporaries(self._maps(record), self._nifti(record))
        try:
            options = self._options(record)
        except InputError as error:
            self.finish(record, FAILED, str(error))
            return
        spec = self._spec(record, options)
        if not self._missing_output(spec):
            self.log(f"{shown(record.name)}: its maps are already complete, not run again")
            self.finish(record, DONE, "already complete")
        elif record.attempts >= MAX_ATTEMPTS:
            self.finish(record, FAILED, f"the job was started {record.attempts} times and never "
                                        "finished (it may crash the watcher or the machine)")
        else:
            counted = {0: "no attempt counted before", 1: "1 unfinished attempt before"}.get(
                record.attempts, f"{record.attempts} unfinished attempts before")
            self.log(f"resuming {shown(record.name)} ({counted}; a run the watcher stopped at "
                     f"its shutdown does not count)")
            self._run(record, spec, options, should_stop)


def append_log(path: Path, text: str) -> None:
    """Append lines to a job's log."""
    with open(path, "a", encoding="utf-8", errors="backslashreplace") as log:
        log.write(text.rstrip("\n") + "\n")


def remove_temporaries(maps: Path, nifti: Path | None = None) -> None:
    """Remove partial maps a killed job left (``.<maps>.tmp-…``, see service/atomic.py), and
    partial NIfTI files (``.<name>.nii.gz.tmp-…``) in its own folder `nifti`."""
    pattern = "".join(f"[{c}]" if c in "*?[" else c for c in atomic.temporary_prefix(maps.name)) + "*"
    for path in maps.parent.glob(pattern):
        path.unlink(missing_ok=True)
    if nifti is not None and nifti.is_dir() and not nifti.is_symlink():
        for path in nifti.glob(".*.nii.gz.tmp-*"):
            path.unlink(missing_ok=True)


def maps_of(path: Path, name: str, claimed: Path | None = None) -> bool:
    """True when `path` is complete maps that a watcher's job reconstructed from an input
    called `name`: their source is ``…/processing/<name>`` and, given the input's path
    `claimed` in processing/, they were written after it came there (its ctime: the rename
    into processing/ sets it).  Maps of an earlier scan of that name, with an input put into
    processing/ by hand, had been filed as this input's without a reconstruction."""
    try:
        source = str(io.read_maps_attributes(path).get("source", ""))
        if claimed is not None and path.stat().st_mtime_ns < claimed.lstat().st_ctime_ns:
            return False
    except (InputError, OSError, ValueError, KeyError):
        return False
    folder, base = os.path.split(source)
    return base in (name, files.storable_text(name)) and os.path.basename(folder) == PROCESSING


# --- status ---------------------------------------------------------------------------------


def finished_outputs(folder: Path) -> dict[str, str]:
    """Maps file of each input in done/ by its name there (``INBOX/.blochmap/finished``)."""
    found = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
            entry = json.loads(path.read_text())
            found[str(entry["name"])] = str(entry["output"])
    return found


def _stable_listing(inbox: Path) -> tuple[list[str], ...]:
    """(pending, processing, done, failed) names, listed until two listings agree (at most 5
    tries): the four folders are read one after the other, and a file that a watcher moves
    meanwhile had been counted twice or not at all (25 of 21 118 calls during a busy run)."""
    def listing():
        found = entries(inbox)
        pending = sorted(name for name, info in found.items()
                         if is_input(name) and not is_bart(name) and not stat.S_ISDIR(info.st_mode))
        return (pending, *(job_names(inbox / state) for state in (PROCESSING, DONE, FAILED)))

    before = listing()
    for _ in range(4):
        now = listing()
        if now == before:
            break
        before = now
    return before


def queue_status(root: str) -> dict:
    """Names per state of an inbox, with each done input's maps file and whether they converged
    (nothing is changed or created)."""
    inbox = Path(root)
    if not inbox.is_dir():
        raise InputError(f"{inbox}: INBOX " + ("is a file, not a directory" if inbox.exists()
                                                else "does not exist"))
    pending, processing, done, failed = _stable_listing(inbox)
    reasons = {}
    for name in failed:
        with contextlib.suppress(OSError):
            reasons[name] = (inbox / FAILED / reason_name(name)).read_text(
                errors="replace").strip()
    jobs = {}
    records = Records(inbox / STATE_DIR / "jobs").load_all()
    for name in processing:
        record = records.get(name)
        jobs[name] = {"attempts": record.attempts, "started": record.started,
                      "output": os.path.join(record.outbox, record.output + MAPS_SUFFIX)}\
            if record else {}
    states = {"pending": pending, "processing": sorted(jobs), "done": done, "failed": failed}
    outputs = finished_outputs(inbox / STATE_DIR / FINISHED)
    results = {name: {"output": outputs.get(name),
                      "converged": converged(Path(outputs[name])) if name in outputs else None}
               for name in states["done"]}
    watcher = serving_watcher(inbox)
    return {"inbox": str(inbox.absolute()), "counts": {k: len(v) for k, v in states.items()},
            **states, "reasons": reasons, "jobs": jobs, "results": results,
            "watcher": {"running": watcher is not None, "pid": watcher or None}}
