"""Show the queue of a watched folder (see `blochmap watch`): pending, processing, done, failed.

Text lists the count and the names of each state: processing ones with their attempt, done
ones marked "converged" or "NOT CONVERGED" (the model does not explain the data; nothing when
unknown, e.g. maps written by an older blochmap), failed ones with their reason.  --json prints
{"inbox", "counts": {state: n}, "pending": [names], "processing": [...], "done": [...],
"failed": [...], "reasons": {name: line}, "jobs": {name: {"attempts", "started", "output"}},
"results": {done name: {"output": maps file or null, "converged": true, false or null}},
"watcher": {"running": whether a `blochmap watch` holds the inbox's lock, "pid"}}.  Jobs in
processing/ while no watcher runs are marked interrupted (they run again when one starts).
Reads only; changes nothing. A folder with none of the watcher's state folders (INBOX/.blochmap,
processing/, done/, failed/: never served by `blochmap watch`) is refused in one line, with
--json too.

Example:
  blochmap status /srv/blochmap/inbox --json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from blochmap.service.errors import InputError
from blochmap.service.watch import STATE_DIR, queue_status

STATES = ("pending", "processing", "done", "failed")
CONVERGENCE = {True: "converged", False: "NOT CONVERGED", None: ""}
"""Marker of a done job by the ``converged`` attribute of its maps (None: unknown)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap status``."""
    parser.add_argument("inbox", metavar="INBOX", help="the folder `blochmap watch` serves")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def printable(name: str) -> str:
    """A name as is, or escaped when it holds newlines, control characters or bad UTF-8."""
    return name if name.isprintable() else repr(name)


def escaped(line: str) -> str:
    """A reason line with each character that a terminal would act on (a bell, an escape, a
    newline of a file name quoted in it) written as its Python escape, the rest as is."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in line)


def text(status: dict) -> str:
    """The human-readable queue."""
    lines = [f"inbox {printable(status['inbox'])}"]
    watcher = status["watcher"]
    running = watcher["running"]
    lines.append(f"{'watcher':<11} " + (f"running (pid {watcher['pid']})" if running and watcher["pid"]
                                        else "running" if running else "none running"))
    for state in STATES:
        lines.append(f"{state:<11} {status['counts'][state]}")
        for name in status[state]:
            extra = ""
            if state == "failed" and status["reasons"].get(name):
                extra = f"  {escaped(status['reasons'][name])}"
            job = status["jobs"].get(name) if state == "processing" else None
            if job:
                extra = f"  (attempt {job['attempts']}, started {job['started']})"
            if state == "processing" and not running:  # its watcher died or was stopped
                extra += "  interrupted: runs again when a watcher starts"
            if state == "done":
                marker = CONVERGENCE[status["results"].get(name, {}).get("converged")]
                extra = f"  {marker}" if marker else ""
            lines.append(f"  {printable(name)}{extra}")
    return "\n".join(lines)


def check_inbox(inbox: str) -> None:
    """InputError unless `inbox` is a folder that `blochmap watch` has served: the watcher
    creates its state folders (.blochmap, processing, done, failed) when it starts, so without
    any of them every file would be listed as pending of a queue that does not exist."""
    folder = Path(inbox)
    served = any((folder / name).is_dir() for name in (STATE_DIR, "processing", "done", "failed"))
    if folder.is_dir() and not served:
        raise InputError(f"{folder}: is not a watched inbox (none of the state folders "
                         f"{STATE_DIR}/, processing/, done/, failed/; `blochmap watch` creates "
                         "them when it starts serving the folder)")


def run(args) -> int:
    """Print the queue (InputError for a folder that is no watched inbox)."""
    check_inbox(args.inbox)
    status = queue_status(args.inbox)
    print(json.dumps(status, indent=1) if args.json else text(status))
    return 0
