"""The ``pirqa`` command line.

Each sub-command lives in its own module under :mod:`pirqa.commands` with a
``register(subparsers)`` function, so that the parts of the project stay independent.
User errors (:class:`pirqa.errors.PirqaInputError`) become one line on stderr and exit 2.

Building the parser imports only the command modules, whose top level and ``register``
import nothing heavy (NumPy, Numba, torch load in ``run``): ``pirqa --help`` is a
standard-library program, and a command names only its own module.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from pirqa.errors import PirqaInputError

# module names under pirqa.commands, in the order they appear in --help
COMMAND_MODULES = ("synth", "index", "project", "reproject", "preview", "complete", "inpaint",
                   "eval", "train", "serve", "admin", "worker", "beat", "warmup", "demo")
# commands that another command's module registers
_REGISTERED_BY = {"beat": "worker"}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``pirqa`` parser; with ``only``, just that sub-command (what a run needs)."""
    parser = argparse.ArgumentParser(prog="pirqa", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES if only is None else (only,):
        try:
            module = importlib.import_module(f"pirqa.commands.{name}")
        except ModuleNotFoundError as exc:  # a command whose module is not written yet
            if exc.name == f"pirqa.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def _named_command(argv: list[str]) -> str | None:
    """The module of the sub-command ``argv`` starts with, if any (else: the full parser)."""
    if not argv or argv[0] not in COMMAND_MODULES:
        return None
    module = _REGISTERED_BY.get(argv[0], argv[0])
    return module if importlib.util.find_spec(f"pirqa.commands.{module}") else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_named_command(argv))
    # a command that runs others (warmup) gets this function, so that no command module
    # imports the command line back (an import cycle)
    parser.set_defaults(run_command=main)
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
