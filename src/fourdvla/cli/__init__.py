"""The ``fourdvla`` command line.

``parser`` lists every command with its handler; the handlers live in one module per command
group (``smoke``, ``sim``, ``data``, ``train``, ``eval``, ``experiments``, ``serve``, ``calib``),
each beside the dataclass of its options, and are thin: read the options, call the library,
print what it returns. A handler's module is imported only when its command runs, because the
library imports torch (seconds), which ``fourdvla --help`` and a mistyped command should not
wait for.
"""

from __future__ import annotations

import importlib
import sys
from importlib.metadata import PackageNotFoundError, version

from fourdvla.cli.parser import COMMANDS, find_command, help_text

__all__ = ["COMMANDS", "main", "parse_options"]


def parse_options(command, argv: list[str]):
    """The command's options from ``argv`` (tyro's parser of its dataclass; a bad option exits
    with tyro's message and status 2)."""
    import tyro  # a core dependency, kept off `fourdvla --help`'s path like the handlers

    module = importlib.import_module(f"fourdvla.cli.{command.handler.partition(':')[0]}")
    options = getattr(module, command.options)
    prog = "fourdvla " + " ".join(command.words)
    return tyro.cli(options, args=argv, prog=prog, description=command.summary)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(help_text(), end="")
        return 0 if argv else 2
    if argv[0] == "--version":
        try:
            print(f"fourdvla {version('fourdvla')}")
        except PackageNotFoundError:  # run from a source tree that was never installed
            print("fourdvla (not installed)")
        return 0
    try:
        command, rest = find_command(argv)
    except ValueError as exc:
        print(f"fourdvla: error: {exc}", file=sys.stderr)
        return 2
    name = " ".join(command.words)
    module, _, handler = command.handler.partition(":")
    try:
        run = getattr(importlib.import_module(f"fourdvla.cli.{module}"), handler)
        return run(parse_options(command, rest) if command.options else rest)
    except (ValueError, OSError) as exc:  # bad input, a missing or unwritable path
        print(f"fourdvla {name}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional dependency: say which extra brings it
        extra = "ray" if exc.name == "ray" else command.extra or "all"
        print(
            f"fourdvla {name}: error: {exc}; install the {extra!r} extra "
            f"(pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        return 2
