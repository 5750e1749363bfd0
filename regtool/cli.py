"""The ``regtool`` command (also ``python -m regtool``).

Subcommands live next to the code they drive; each module exposes
``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "register": ("regtool.cli_register", "register a query view to a reference view"),
    "methods": ("regtool.cli_register", "list the registration methods"),
    "demo": ("regtool.demo", "register the bundled sample pairs and write overlays"),
    "render": ("regtool.data.cli", "render synthetic RGB-D pairs in BOP format"),
    "bench": ("regtool.eval.cli", "benchmark methods on pairs and write a report"),
    "eval": ("regtool.eval.cli", "evaluate a cvsi checkpoint on validation pairs"),
    "train": ("regtool.train.cli", "train the learned cvsi model"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``regtool`` parser. Only ``command``'s module is imported to add its arguments (the
    others' imports would cost start-up time); None imports every subcommand's module."""
    from regtool._version import __version__

    parser = argparse.ArgumentParser(prog="regtool", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"regtool {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if command is not None and name != command:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            p.set_defaults(_missing=module_name)
            continue
        adder = getattr(module, f"add_{name}_arguments", None) or module.add_arguments
        adder(p)
        p.set_defaults(_run=getattr(module, f"run_{name}", None) or module.run)
    return parser


def _command_of(argv: list[str]) -> str:
    """The subcommand named in argv ("" when there is none: top-level help, --version, a typo)."""
    first = next((a for a in argv if not a.startswith("-")), "")
    return first if first in SUBCOMMANDS else ""


def main(argv: list[str] | None = None) -> int:
    from regtool.errors import InputError

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_of(argv)).parse_args(argv)
    if getattr(args, "_missing", None):
        print(f"regtool {args.command}: not available ({args._missing} is missing)", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"regtool {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
