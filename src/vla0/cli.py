"""The ``vla0`` command line. Each command lives in the module that implements it and
registers itself with ``add_parser(subparsers)``; this file only wires them together and
turns known errors into one clear line instead of a traceback."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from vla0.errors import UserError

# (command, module); each module defines add_parser(subparsers) and sets args.func.
COMMANDS = [
    ("make-tiny-model", "vla0.commands.tiny"),
    ("train", "vla0.commands.train"),
    ("demos", "vla0.commands.demos"),
    ("eval", "vla0.commands.evaluate"),
    ("quickstart", "vla0.commands.quickstart"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vla0", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for _, module in COMMANDS:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("vla0"):
                continue  # command not part of this build
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"vla0 {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vla0 {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
