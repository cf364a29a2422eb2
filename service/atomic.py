"""Atomic file writes: write to a temporary name beside the target, then rename it into place.

A crash or an exception therefore never leaves a partial file under the final name, and an
older file of that name stays intact until the new one is complete. The temporary,
``.<name>.tmp-<pid>-<random>``, is a dot-file in the target's directory (so the rename is one
``os.replace`` on one file system). Figure writers ask to keep the suffix,
``.<name>.tmp-<pid>-<random><suffix>``, because matplotlib picks the format from it; other
writers do not, so that no temporary matches a pattern such as ``*.json`` or ``*.maps.h5`` that
looks for finished files. Errors are the plain ``OSError`` of the failing call; service/io/
turns them into an :class:`~blochmap.service.errors.InputError` for its users.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import secrets
import stat
from pathlib import Path
from typing import Iterator


NAME_MAX = 255
"""Longest file name [bytes] of common Linux file systems (ext4, xfs, tmpfs)."""
TEMPORARY_ROOM = 32
"""Bytes a temporary's name adds to its target's: '.', '.tmp-', the pid, '-', 8 hex digits and
a kept suffix."""


def fitted(name: str, room: int) -> str:
    """`name`, or, when `room` more bytes would make it longer than :data:`NAME_MAX`, its start
    followed by '~' and 8 hex digits of its hash (the same for the same name), so that the
    name plus `room` bytes fits: a 232-character input name had made the temporary of its
    maps too long to create (ENAMETOOLONG), and the watched-folder service stopped."""
    if len(os.fsencode(name)) + room <= NAME_MAX:
        return name
    mark = "~" + hashlib.sha256(os.fsencode(name)).hexdigest()[:8]
    cut = name
    while cut and len(os.fsencode(cut + mark)) + room > NAME_MAX:
        cut = cut[:-1]
    return cut + mark


def temporary_prefix(name: str) -> str:
    """The start of every temporary's name for a target called `name`: ``.<name>.tmp-``, with
    `name` :func:`fitted`."""
    return f".{fitted(name, TEMPORARY_ROOM)}.tmp-"


def _reserve_temporary(target: Path, suffix: str) -> Path:
    """Create an empty, new file ``.<name>.tmp-<pid>-<random><suffix>`` beside `target`.

    Created with the usual permissions (0o666 less the umask), as the final file would be.
    """
    while True:
        temporary = target.with_name(
            f"{temporary_prefix(target.name)}{os.getpid()}-{secrets.token_hex(4)}{suffix}")
        try:
            os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return temporary


def special(path: Path) -> str | None:
    """What ``path`` is when it exists as neither a regular file nor a directory ("a device",
    "a pipe", "a socket"), else None: renaming a finished file onto it would replace it."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a pipe"
    return "a socket" if stat.S_ISSOCK(mode) else None


@contextlib.contextmanager
def replacing(target: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `target`; on success rename it onto `target`, else remove it.

    The block writes the temporary (it exists, empty, and may be overwritten or truncated); with
    `keep_suffix` its name ends with the target's suffix (for matplotlib's ``savefig``).
    """
    final = Path(target)
    kind = special(final)
    if kind:
        raise OSError(errno.EINVAL, f"{final} is {kind}, not a regular file; the output would "
                      "replace it (written to a temporary file, then renamed)")
    temporary = _reserve_temporary(final, final.suffix if keep_suffix else "")
    try:
        yield temporary
        os.replace(temporary, final)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text(target: str | os.PathLike, text: str) -> None:
    """Write `text` atomically to `target` as UTF-8 (what it cannot encode, such as the surrogate
    escapes of undecodable file names, backslash-escaped)."""
    with replacing(target) as temporary:
        temporary.write_text(text, encoding="utf-8", errors="backslashreplace")
