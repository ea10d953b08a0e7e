"""The ``fourdvla`` command line.

``parser`` declares every command and its options and names the handler that runs it; the
handlers live in one module per command group (``smoke``, ``sim``, ``data``, ``train``, ``eval``,
``experiments``, ``serve``) and are thin: read the arguments, call the library, print what it
returns. A handler's module is imported only when its command runs, because the library imports
torch (seconds), which ``fourdvla --help`` and a mistyped option should not wait for.
"""

from __future__ import annotations

import importlib
import sys

from fourdvla.cli.parser import build_parser

__all__ = ["build_parser", "main"]

# The extra each command needs beyond the core package.
EXTRAS = {
    "demo": "sim,train",
    "sim": "sim",
    "train": "train",
    "eval": "sim",
    "serve": "serve",
    "calib": "sim",
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sub = getattr(args, "sim_command", None) or getattr(args, "data_command", None)
    name = " ".join(filter(None, [args.command, sub]))
    module, _, handler = args.handler.partition(":")
    try:
        return getattr(importlib.import_module(f"fourdvla.cli.{module}"), handler)(args)
    except (ValueError, OSError) as exc:  # bad input, a missing or unwritable path
        print(f"fourdvla {name}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional dependency: say which extra brings it
        extra = "ray" if exc.name == "ray" else EXTRAS.get(args.command, "all")
        print(
            f"fourdvla {name}: error: {exc}; install the {extra!r} extra "
            f"(pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        return 2
