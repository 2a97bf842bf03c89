"""MkDocs hook: the command-line reference, generated from the parsers at build time.

The page ``cli.md`` holds the marker ``<!-- cli-reference -->``; it is replaced by each
command's ``--help``, so the reference cannot drift from the flags the code accepts.
"""

from __future__ import annotations

import argparse
import os

MARKER = "<!-- cli-reference -->"


def _helps(parser: argparse.ArgumentParser, prog: str):
    """(prog, help text) of ``parser`` and of every subcommand below it, depth first."""
    yield prog, parser.format_help()
    for action in parser._actions:  # argparse keeps subcommands only here
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _helps(sub, f"{prog} {name}")


def reference() -> str:
    from afmjax.cli.app import Parser
    from tuning.cli import COMMANDS

    os.environ["COLUMNS"] = "100"  # a fixed width: the same page on every machine
    out = []
    for command in COMMANDS:
        parser = Parser(prog=f"afmjax {command.name}", description=command.help)
        command.add_arguments(parser)
        for prog, text in _helps(parser, f"afmjax {command.name}"):
            level = "###" if prog.count(" ") > 1 else "##"
            out.append(f"{level} `{prog}`\n\n```text\n{text.rstrip()}\n```\n")
    return "\n".join(out)


def on_page_markdown(markdown, page, config, files):
    if MARKER in markdown:
        return markdown.replace(MARKER, reference())
    return markdown
