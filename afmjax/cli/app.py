"""The command line's plumbing: one parser class, one table of commands, one exit-status ladder.

A command is a `Command`: its name, a help line, a function adding its flags to a parser and a
function running it on the parsed flags. `build_parser` and `main` take the commands to offer,
so that the ``tuning`` package adds ``tune`` and ``sweep`` to the simulator's own without this
package knowing of them. Exit statuses: 0 done, 2 bad input (one line naming the parameter, no
traceback), 3 a run that diverged, 130 interrupted (`afmjax.interrupt`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Callable, Sequence

from .. import interrupt
from ..errors import ParameterError, SimulationDiverged

__all__ = ["Command", "Parser", "build_parser", "main", "entry", "EXIT_BAD_INPUT", "EXIT_DIVERGED"]

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
PROG = "afmjax"


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit status 2 (no usage dump)."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{PROG}: error: {message}\n")


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand: ``add_arguments(parser)`` declares its flags, ``run(args)`` runs it and
    returns the exit status; bad input is raised as `afmjax.ParameterError`."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def build_parser(commands: Sequence[Command] | None = None) -> Parser:
    """The ``afmjax`` parser with ``commands`` (default: the simulator's, `afmjax.cli.COMMANDS`)."""
    from .. import __version__

    parser = Parser(prog=PROG, description="Differentiable tapping-mode / bimodal AFM simulator")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser, metavar="COMMAND")
    for command in _commands(commands):
        command.add_arguments(sub.add_parser(command.name, help=command.help, description=command.help))
    return parser


def main(argv: Sequence[str] | None = None, commands: Sequence[Command] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command and return its exit status."""
    commands = _commands(commands)
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(commands)
    if not argv:  # a bare `afmjax`: what there is to run
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a flag argparse refused (2, said on stderr)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    args.argv = argv  # for the provenance records
    run = {c.name: c.run for c in commands}[args.command]
    with interrupt.watch(PROG):
        return _exit_status(run, args)


def _exit_status(run, args) -> int:
    try:
        return run(args)
    except ParameterError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SimulationDiverged as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_DIVERGED
    except BrokenPipeError:  # output piped into `head` and closed: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return interrupt.report(PROG)


def entry(commands: Sequence[Command] | None = None) -> None:
    """The console script: afmjax's XLA options (`afmjax.configure_xla`), one JAX CPU device per
    core (`afmjax.devices.use_host_cores`) and the compile cache (`afmjax.cache`), all before
    JAX starts; then `main`. After an interruption the process ends at once: JAX's threads may
    still be running a computation that interpreter shutdown would wait on."""
    from .. import cache, devices, xla_loops

    xla_loops.configure_xla()
    devices.use_host_cores()
    cache.use_compile_cache()
    code = main(commands=commands)
    if code == interrupt.EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _commands(commands):
    if commands is None:
        from . import COMMANDS

        return COMMANDS
    return tuple(commands)
