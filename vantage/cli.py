"""The ``vantage`` command line: one parser, subcommands registered by modules.

This is the one place where errors become exit codes: a :class:`VantageError` ends the
command with its ``exit_code`` (2 for bad input) and one line on stderr; argparse's own
usage errors also exit 2. No traceback reaches the user for an expected failure; an
unexpected one (a bug, such as a command module that fails to import) shows in full.

Run as ``vantage`` (the console script) or ``python -m vantage``.
"""

from __future__ import annotations

import argparse
import sys

from planner.errors import VantageError

from .commands import bench, console, mission, plan, ros, security, vehicle

__all__ = ["main", "build_parser"]

#: The modules that add subcommands, in the order of ``vantage --help``; each has
#: ``register(subparsers)`` and sets ``func(args) -> int`` on its parsers. They are plain
#: imports: one that fails to import is a bug, and shows as one.
COMMAND_MODULES = (plan, vehicle, mission, console, ros, security, bench)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage first by default)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vantage",
        description="Risk-aware, reward-maximising viewpoint planning for a tethered aerial visual assistant.",
    )
    parser.add_argument("--version", action=_Version, help="print the installed version and exit")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None,
                        help="least severe log messages shown on stderr (default: info for serve, else warning)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


class _Version(argparse.Action):  # the version is looked up only when asked (a fast --help)
    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        from .logs import version

        print(f"vantage {version()}")
        parser.exit(0)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .logs import configure, unconfigure

    configure(args.log_level or ("info" if args.command == "serve" else "warning"))
    try:
        code = args.func(args)
    except VantageError as e:
        print(f"vantage {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        from .commands.common import INTERRUPT

        if not INTERRUPT["said"]:  # else the command said what it left behind, in one line
            print(f"vantage {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        unconfigure()  # main() called in a process that goes on (a test) leaves logging as it was
    return int(code or 0)
