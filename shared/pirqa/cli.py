"""The ``pirqa`` command line.

Each sub-command lives in its own module under :mod:`pirqa.commands` with a
``register(subparsers)`` function, so that the parts of the project stay independent.
User errors (:class:`pirqa.errors.PirqaInputError`) become one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pirqa.errors import PirqaInputError

# module names under pirqa.commands, in the order they appear in --help
COMMAND_MODULES = ("synth", "project", "reproject", "preview", "complete", "inpaint", "eval",
                   "train", "serve", "admin", "worker", "beat", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pirqa", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"pirqa.commands.{name}")
        except ModuleNotFoundError as exc:  # a command whose module is not written yet
            if exc.name == f"pirqa.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except PirqaInputError as exc:
        print(f"pirqa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pirqa {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
