"""The ``blochmap`` command line: one sub-command per job, user errors as one line.

Bad input (files, options, impossible sequences) ends with ``blochmap: error: <one line>`` and
exit status 2; anything else escaping is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys

from blochmap.service import threads

threads.share_cores()  # before numpy loads OpenBLAS: MPI ranks share the node's cores

from blochmap.service import io  # noqa: E402
from blochmap.service.errors import InputError
from blochmap.solver.sequence import SequenceError

EXIT_USAGE = 2


def _commands():
    """Sub-command modules; each has ``NAME``, ``HELP``, ``add_arguments(parser)``, ``run(args)``."""
    from blochmap.service import simulate_command

    modules = [simulate_command]
    for optional in ("reconstruct_command", "phantom_command", "demo_command",
                     "watch_command", "status_command", "analyze_command", "fit_command",
                     "crb_command"):
        try:
            modules.append(__import__(f"blochmap.service.{optional}", fromlist=["run"]))
        except ModuleNotFoundError as missing:
            if missing.name != f"blochmap.service.{optional}":
                raise
    return modules


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with all sub-commands."""
    parser = argparse.ArgumentParser(
        prog="blochmap",
        description="Quantitative MRI maps (T1, T2, M0, B1, coils) from raw multi-coil k-space "
                    "with the full Bloch equations as signal model. Units: seconds, rad/s, "
                    "metres; flip angles in degrees.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {io.package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _commands():
        command = sub.add_parser(module.NAME, help=module.HELP, description=module.__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(command)
        command.set_defaults(run=module.run)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``blochmap`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (InputError, SequenceError) as error:
        print(f"blochmap: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("blochmap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
