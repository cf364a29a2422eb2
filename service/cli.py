"""The ``blochmap`` command line: one sub-command per job, user errors as one line.

Bad input (files, options, impossible sequences) ends with ``blochmap: error: <one line>`` and
exit status 2; anything else escaping is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import difflib
import errno
import importlib
import os
import shlex
import signal
import sys

from blochmap.service import allocator, threads

threads.share_cores()  # before numpy loads OpenBLAS: MPI ranks share the node's cores
allocator.keep_freed_memory()  # large temporaries reuse their pages (service/allocator.py)

from blochmap.service.errors import InputError  # noqa: E402
from blochmap.solver.sequence import SequenceError  # noqa: E402

EXIT_USAGE = 2
EXIT_FAILURE = 1  #: the command could not finish (memory, a failed simulation)
EXIT_TERMINATED = 128 + signal.SIGTERM


class Terminated(BaseException):
    """SIGTERM, raised in the main thread: the partial outputs (temporary names) are removed on
    the way out, as for Ctrl-C (service/atomic.py)."""


_TERMINATING = []
"""Set by :func:`_terminate`: a Terminated that a library swallowed (h5py's weakref callbacks
print "Exception ignored" and go on) still ends the command with exit 143."""


def _terminate(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    _TERMINATING.append(signum)
    raise Terminated()


_INTERRUPTED = []
"""Set by :func:`_interrupt`: a Ctrl-C whose KeyboardInterrupt a library swallowed still ends
the command with exit 130 (as :data:`_TERMINATING` for SIGTERM)."""


def _interrupt(signum, frame) -> None:
    _INTERRUPTED.append(signum)
    raise KeyboardInterrupt()


def catch_terminate(environ=os.environ) -> bool:
    """Turn SIGTERM into :class:`Terminated` unless several MPI ranks run on this node (there
    the launcher ends every rank; a rank unwinding alone would wait for its peers), and let
    Ctrl-C raise KeyboardInterrupt as Python does, remembered (:data:`_INTERRUPTED`)."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupt)  # what Python does, and remembered
    if threads.local_ranks(environ) > 1:
        return False
    signal.signal(signal.SIGTERM, _terminate)
    return True

#: Sub-commands: name → (module under blochmap.service, one-line help).  Each module has
#: ``add_arguments(parser)`` and ``run(args)``; only the chosen command's module is imported,
#: so that start-up pays for what the job uses (``blochmap simulate`` never loads the NUFFT).
COMMANDS = {
    "simulate": ("simulate_command",
                 "simulate a sequence (signals + sensitivities) for a T1 × T2 grid"),
    "reconstruct": ("reconstruct_command",
                    "reconstruct T1/T2/M0/coil maps from raw k-space (Bloch model-based)"),
    "phantom": ("phantom_command", "write a numerical T1/T2 tube phantom (raw k-space + truth)"),
    "demo": ("demo_command",
             "phantom → reconstruction → table of errors vs truth and PNG maps (< 3 min)"),
    "watch": ("watch_command",
              "reconstruct every raw file dropped into a folder (a crash-safe service)"),
    "status": ("status_command", "show the queue of a watched folder (text or JSON)"),
    "analyze": ("analyze_command",
                "per-tube T1/T2 statistics of a maps file, optionally against reference values"),
    "fit": ("fit_command", "pixel-wise T1/T2 fits: IR-SE and SE references, analytic IR-bSSFP "
                           "and Look-Locker baselines"),
    "crb": ("crb_command",
            "Cramér–Rao bounds of T1/T2/M0[/B1]: which parameters does a sequence encode?"),
}


MPI_COMMANDS = ("reconstruct",)
"""Sub-commands that share their work over the ranks of an MPI launch; under ``mpiexec -n N``
the others run on rank 0 only (every rank wrote the same file before)."""


def command_module(name: str):
    """The module implementing sub-command ``name``."""
    return importlib.import_module(f"blochmap.service.{COMMANDS[name][0]}")


class _Parser(argparse.ArgumentParser):
    """A usage error is one line, ``blochmap: error: <command>: <what>`` (exit 2), like every
    other bad input, with the pointer to ``--help`` instead of the whole usage text.  Options
    are never abbreviated (the sub-commands' parsers are of this class too)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        command = self.prog.removeprefix("blochmap").strip()
        self.exit(EXIT_USAGE, f"blochmap: error: {command + ': ' if command else ''}{message} "
                              f"(see '{self.prog} --help')\n")

    def _print_message(self, message, file=None):
        """Under an MPI launch only rank 0 prints (a usage error, ``--help``): every rank
        parses the same command line, and N copies of one line are not "one line"."""
        if threads.job_rank(os.environ) == 0:
            super()._print_message(message, file)


class _Version(argparse.Action):
    """``--version``, resolved only when asked for (it needs the installed metadata)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from blochmap.service.io.files import package_version

        parser.exit(message=f"{parser.prog} {package_version()}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser.

    ``command`` names the sub-command whose options are added (its module is imported);
    ``None`` adds all of them.  The other sub-commands appear in ``--help`` with their one line.
    """
    parser = _Parser(
        prog="blochmap",
        description="Quantitative MRI maps (T1, T2, M0, B1, coils) from raw multi-coil k-space "
                    "with the full Bloch equations as signal model. Units: seconds, rad/s, "
                    "metres; flip angles in degrees; off-resonance in Hz (B0 maps, phantom and "
                    "crb --off-resonance-hz) except simulate --off-resonance [rad/s].")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_, help_line) in COMMANDS.items():
        if command is not None and name != command:
            sub.add_parser(name, help=help_line, add_help=False)
            continue
        module = command_module(name)
        parser_of_command = sub.add_parser(name, help=help_line, description=module.__doc__,
                                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(parser_of_command)
        parser_of_command.set_defaults(run=module.run)
    return parser


REPEATABLE = (argparse._AppendAction, argparse._AppendConstAction, argparse._CountAction,
              argparse._ExtendAction)
"""Options that may be given several times (none of blochmap's own so far)."""


def check_repeated_options(parser: argparse.ArgumentParser, argv) -> None:
    """A usage error when an option is given twice (``--steps 2 --steps 3``; argparse would
    take the last one silently, and a command pasted together from two runs would change the
    reconstruction without a word), naming both spellings when they differ (``-o`` and
    ``--output``).  ``parser`` is the sub-command's; options after ``--`` do not count."""
    actions = parser._option_string_actions
    seen = {}
    for argument in argv:
        if argument == "--":
            break
        name = argument.split("=", 1)[0]
        if name not in actions and not name.startswith("--") and name[:2] in actions:
            name = name[:2]  # a short option with its value attached: -oout.h5
        action = actions.get(name)
        if action is None or isinstance(action, REPEATABLE) or not argument.startswith("-"):
            continue
        if action.dest in seen:
            first = seen[action.dest]
            parser.error(f"{name} is given twice; give it once" if first == name else
                         f"{first} and {name} are one option, given twice; give it once")
        seen[action.dest] = name


FOREIGN_HINTS = {
    **dict.fromkeys(("--tr", "--te", "--ti", "--fa", "--rf-duration", "--bwtp", "--rf-window"),
                    "protocol values go in a --protocol FILE.toml (tr_s, te_s, flip_angle_deg, "
                    "rf_duration_s, bwtp, …)"),
    **dict.fromkeys(("--ranks", "--np", "--mpi"), "several ranks: mpiexec -n N blochmap …"),
}
"""Options of other commands or tools a user may try where they do not apply, and where that
setting lives instead (shown only when the sub-command has no such option)."""


def unknown_arguments(parser: argparse.ArgumentParser, unknown) -> str:
    """The usage error for arguments a sub-command does not know, with a hint per option:
    the option it abbreviates (--step: --steps; not taken, to be spelt in full), a close
    spelling, where a setting of another command lives (:data:`FOREIGN_HINTS`), or that an
    option after ``--`` is an argument."""
    options = [name for name in parser._option_string_actions if name.startswith("--")]
    hints = []
    for argument in unknown:
        name = argument.split("=", 1)[0]
        if not name.startswith("--") or name == "--":
            continue
        if name in parser._option_string_actions:
            hints.append(f"{name} comes after '--', which ends the options")
            continue
        if name == "--ti" and "--seq-file" in parser._option_string_actions \
                and "--protocol" not in parser._option_string_actions:
            hints.append(f"{name}: a TI before the train goes in a --seq-file of explicit "
                         "blocks, a {type = \"free\", time = TI} after the inversion "
                         "(docs/physics.md)")
            continue
        if name in FOREIGN_HINTS:
            hints.append(f"{name}: {FOREIGN_HINTS[name]}")
            continue
        close = [option for option in options if option.startswith(name)] if len(name) >= 5 \
            else []
        close = close or difflib.get_close_matches(name, options, n=1, cutoff=0.75)
        if close:
            hints.append(f"{name}: did you mean {' or '.join(close[:3])}?")
    return f"unrecognized arguments: {' '.join(unknown)}" + (f" ({'; '.join(hints)})" if hints else "")


def _chosen_command(argv) -> str | None:
    """The sub-command named on the command line (the first argument that is one), if any."""
    for argument in argv:
        if argument in COMMANDS:
            return argument
        if not argument.startswith("-"):
            return None
    return None


TOP_LEVEL_OPTIONS = ("-h", "--help", "--version")


def stray_options(parser: argparse.ArgumentParser, argv, command: str | None) -> None:
    """A usage error for options before the sub-command that ``blochmap`` itself does not
    take (``blochmap --steps 3 reconstruct …`` was reported as reconstruct's, ``blochmap
    --foo`` as a missing COMMAND), saying that a command's options come after it."""
    named = command or next((argument for argument in argv if argument in COMMANDS), None)
    leading = argv[: argv.index(named)] if named else argv
    if "--" in leading:
        leading = leading[: leading.index("--")]
    if leading and not leading[0].startswith("-"):
        return  # an unknown command (blochmap foo …): argparse names it and the choices
    stray = [argument for argument in leading
             if argument.startswith("-") and argument.split("=", 1)[0] not in TOP_LEVEL_OPTIONS]
    if stray:
        where = f"blochmap {named} {stray[0]} …" if named else "blochmap COMMAND OPTIONS …"
        parser.error(f"unrecognized arguments: {' '.join(stray)} (a command's options come "
                     f"after the command: {where})")


def whole_lines(stream) -> None:
    """Make ``stream`` (standard error) write each line in one system call: under
    ``PYTHONUNBUFFERED`` Python writes through, and ``print`` writes a line's text and its
    newline apart, so the lines of MPI ranks printing at the same moment ran into each other
    (two ranks × 3000 lines in lock step: 134–338 of 6000 malformed, none line-buffered;
    docs/scaling.md "Several slices").  Line buffering still flushes at every newline."""
    reconfigure = getattr(stream, "reconfigure", None)  # a test's or a caller's replacement
    if reconfigure is not None:
        reconfigure(line_buffering=True, write_through=False)


def _integration_error(error: BaseException) -> bool:
    """Whether ``error`` is CVODE's failure (solver/cvode.py ``IntegrationError``; looked up
    only once that module is loaded, so that the command line does not import CVODE)."""
    cvode = sys.modules.get("blochmap.solver.cvode")
    return cvode is not None and isinstance(error, cvode.IntegrationError)


EXIT_BROKEN_PIPE = 141
"""Exit status when the reader of standard output went away (``blochmap status | head``): a
shell's 128 + SIGPIPE, without a traceback."""


class _PipeSafeStdout:
    """Standard output written in pieces of at most :data:`PIPE_PIECE` characters.  Unbuffered
    (``PYTHONUNBUFFERED``, as MPI launchers and many job environments set it) a large ``print``
    (``blochmap crb … | head``) reaches the pipe in one system call; when the reader leaves
    during it, the kernel writes part of it and Python's raw file drops the rest without a
    BrokenPipeError (exit 0 on truncated output).  Pieces within a pipe's atomic size
    (PIPE_BUF, 4096 bytes) either arrive whole or fail with EPIPE; buffered, Python joins them
    into its own writes, which retry a short write."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        for start in range(0, len(text), PIPE_PIECE):
            self._stream.write(text[start:start + PIPE_PIECE])
        return len(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


PIPE_PIECE = 256
"""Characters per write to standard output: ≤ 4096 bytes (POSIX's PIPE_BUF) even when each
becomes a 10-byte escape (``PYTHONIOENCODING=…:backslashreplace``)."""


def main(argv=None) -> int:
    """Entry point of the ``blochmap`` console script."""
    stdout = sys.stdout
    if stdout is not None:
        sys.stdout = _PipeSafeStdout(stdout)
    try:
        return _run_main(argv)
    finally:
        sys.stdout = stdout


def _run_main(argv=None) -> int:
    try:
        status = _main(argv)
        if sys.stdout is not None:  # None when the shell closed it (>&-)
            sys.stdout.flush()  # here, not at exit, where a closed pipe is 'Exception ignored'
        return status
    except BrokenPipeError:
        # the reader closed the pipe: nothing more to say, and no traceback at exit's flush
        _drop_stdout()
        return EXIT_BROKEN_PIPE
    except OSError as error:
        if error.filename is not None or error.errno != errno.ENOSPC:
            raise
        _drop_stdout()  # standard output on a full disk (> /dev/full)
        print(f"blochmap: error: cannot write the standard output ({error.strerror})",
              file=sys.stderr)
        return EXIT_FAILURE


def _drop_stdout() -> None:
    """Point standard output at /dev/null, so that the interpreter's flush at exit is quiet."""
    with contextlib.suppress(OSError, AttributeError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def empty_argument(parser: argparse.ArgumentParser, args) -> str | None:
    """The first option (or positional) of ``parser`` given as an empty or blank string
    (``watch ''`` served the current folder as INBOX and moved its files into failed/;
    ``--nifti ''`` wrote nothing and exited 0), or None."""
    for action in parser._actions:
        value = getattr(args, action.dest, None)
        values = value if isinstance(value, list) else [value]
        if action.default != value and any(isinstance(item, str) and not item.strip()
                                           for item in values):
            return "/".join(action.option_strings) or action.metavar or action.dest
    return None


def _main(argv=None) -> int:
    whole_lines(sys.stderr)
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _chosen_command(argv)
    parser = build_parser(command or "")
    stray_options(parser, argv, command)
    args, unknown = parser.parse_known_args(argv)
    if command:
        chosen = parser._subparsers._group_actions[0].choices[command]
        if unknown:
            chosen.error(unknown_arguments(chosen, unknown))
        check_repeated_options(chosen, argv[argv.index(command) + 1:])
        empty = empty_argument(chosen, args)
        if empty:
            chosen.error(f"{empty} is empty; give a path or a value (an empty one was taken as "
                         "the current folder or as not given)")
    elif unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.command_line = shlex.join(["blochmap", *argv])  # as typed, for the maps file
    if "run" not in args:  # only possible when no command's options were added
        parser.error(f"unknown command; choose one of {', '.join(COMMANDS)}")
    rank = threads.job_rank(os.environ)
    if getattr(args, "command", None) not in MPI_COMMANDS and rank > 0:
        print(f"blochmap: rank {rank}: {args.command} runs on rank 0 only", file=sys.stderr)
        return 0  # one process does the job; the launcher's other ranks would repeat it
    catch_terminate()
    try:
        status = int(args.run(args) or 0)
        if _TERMINATING:  # swallowed inside a library: the command finished its outputs
            raise Terminated()
        if _INTERRUPTED:
            raise KeyboardInterrupt()
        return status
    except (InputError, SequenceError) as error:
        print(f"blochmap: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as error:  # e.g. a header's sizes far beyond the data's
        detail = f" ({error})" if str(error) else ""
        print(f"blochmap: error: not enough memory{detail}; are the input's sizes and the "
              f"options what was meant?", file=sys.stderr)
        return EXIT_FAILURE
    except RuntimeError as error:
        if not _integration_error(error):
            raise
        print(f"blochmap: error: the Bloch simulation failed ({error}); check the protocol's "
              f"timing and the tissue values", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("blochmap: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("blochmap: terminated", file=sys.stderr)
        return EXIT_TERMINATED


if __name__ == "__main__":
    sys.exit(main())
