"""Watch a folder: reconstruct every raw file dropped into INBOX, maps into OUTBOX.

Runs in the foreground until SIGTERM, SIGINT or SIGHUP (then it stops within 30 s; a job that was
running stays in INBOX/processing/ and runs again on the next start).  A file is taken once it
is complete: its size and mtime unchanged for --settle seconds.  Names starting with "." are
ignored, so write to ".name" and rename when done.  Each input is claimed by renaming it into
INBOX/processing/, reconstructed by `blochmap reconstruct` in a child process (under
`mpiexec -n RANKS` when --ranks > 1), and then moved, byte-identical, to INBOX/done/ (maps in
OUTBOX/<stem>.maps.h5, log in OUTBOX/<stem>.log) or INBOX/failed/ (beside <stem>.reason.txt,
one line).  With --nifti each job also gets its NIfTI maps in OUTBOX/<stem>.nifti/.  The
--config file's [protocol] table (tr_s, te_s, flip_angle_deg, … as in `blochmap reconstruct
--protocol`) completes or overrides every input's header.  A sidecar INBOX/<stem>.toml with
[reconstruct], [protocol] and [job] (timeout, ranks, nifti) tables sets options for that input
alone, key by key over the inbox's; it travels with its input.  The start is refused when
INBOX, OUTBOX or the state folders in INBOX cannot be written.  Details: docs/watch.md.

Precedence of options: sidecar > command line > --config file ([reconstruct], [protocol],
[watch]; no other tables: a sidecar's [job] there stops the start).

Example:
  blochmap watch /srv/blochmap/inbox --out /srv/blochmap/outbox --config watch.toml --ranks 4
"""
from __future__ import annotations

import argparse
import signal
import time
from pathlib import Path

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.service.reconstruct_command import OVERRIDES, add_model_arguments
from blochmap.service.watch import (B1_KEYS, NIFTI_SUFFIX, Inbox, Watcher, WatchSettings, file_option, map_file_options,
                           default_log, job_options, layered, locked, mpiexec_path,
                           protocol_table, reconstruct_table, watch_table)



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap watch`` (the solver options are those of ``reconstruct``)."""
    parser.add_argument("inbox", metavar="INBOX", help="folder that receives raw files")
    parser.add_argument("--out", required=True, metavar="OUTBOX", help="folder for maps and logs")
    parser.add_argument("--ranks", type=int, help="MPI ranks per job (default 1: no MPI)")
    parser.add_argument("--settle", type=float,
                        help="seconds a file must stay unchanged before it is taken (default 3)")
    parser.add_argument("--poll", type=float, help="seconds between looks at INBOX (default 1)")
    parser.add_argument("--timeout", type=float,
                        help="seconds a job may run before it fails (default 7200; 0: no limit)")
    parser.add_argument("--nifti", action="store_true", default=None,
                        help="also write each job's T1/T2/M0(/B1).nii.gz into "
                             f"OUTBOX/<stem>{NIFTI_SUFFIX}/")
    parser.add_argument("--once", action="store_true",
                        help="stop when INBOX has nothing left to take (for scripts and cron)")
    add_model_arguments(parser, "TOML file with [reconstruct], [protocol] and [watch] tables "
                                "(the description above)")


def settings_and_options(args) -> tuple[WatchSettings, dict, dict]:
    """Watcher settings, base reconstruction options and the [protocol] table from --config and
    the command line, validated now so that a bad configuration stops the start, not every job.
    A ``b1_file`` or ``b0_file`` of the config is relative to the config file's folder."""
    document = io.read_toml(args.config, "watch config") if args.config else {}
    where = args.config or "options"
    given = {name: getattr(args, name) for name in ("settle", "poll", "timeout", "ranks", "nifti")}
    values = {**watch_table(document, where), **{k: v for k, v in given.items() if v is not None}}
    try:
        settings = WatchSettings(**values)
    except InputError as error:
        text = str(error).removeprefix("watch: ")
        field = text.split(" ", 1)[0]
        if given.get(field) is not None:  # typed: named as its option
            raise InputError(f"--{field}{text[len(field):]}") from None
        raise InputError(f"{where}: [watch] {text}" if args.config else str(error)) from None
    folder = Path(args.config).absolute().parent if args.config else Path.cwd()
    options = map_file_options(reconstruct_table(document, where), folder, where)
    options = layered(options, {name: getattr(args, name) for name in OVERRIDES
                                if getattr(args, name, None) is not None}, B1_KEYS)
    protocol = file_option(protocol_table(document, where), "seq_file", folder, where)
    job_options(options, settings, None, protocol)
    if settings.ranks > 1:
        mpiexec_path()
    return settings, options, protocol


class StopFlag:
    """Set by SIGTERM/SIGINT; a plain attribute, safe to set from a signal handler."""

    def __init__(self):
        self.stopping = False

    def __call__(self) -> bool:
        return self.stopping

    def set(self, signum=None, frame=None) -> None:
        self.stopping = True

    def wait(self, seconds: float) -> None:
        """Sleep up to `seconds`, returning soon after a stop signal."""
        end = time.monotonic() + seconds
        while not self.stopping and time.monotonic() < end:
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))


def run(args) -> int:
    """Serve INBOX until a stop signal (or, with --once, until it is empty)."""
    settings, options, protocol = settings_and_options(args)
    inbox = Inbox.open(args.inbox, args.out, with_outbox=False)
    stop = StopFlag()
    # SIGHUP too: a closed terminal or ssh session had ended the watcher abruptly, counting
    # the running job as an attempt (two hang-ups failed a good dataset)
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, stop.set)
    with locked(inbox):
        inbox.open_outbox()
        default_log(f"watching {inbox.root} → {inbox.outbox} (settle {settings.settle:g} s, "
                    f"poll {settings.poll:g} s, timeout {settings.timeout:g} s, ranks "
                    f"{settings.ranks}{', NIfTI maps' if settings.nifti else ''}"
                    f"{', protocol ' + ', '.join(protocol) if protocol else ''})")
        Watcher(inbox, settings, options, protocol=protocol).run(stop, stop.wait, once=args.once)
        default_log("stopped" if stop() else "nothing left to take; stopped")
    return 0
