"""The ``vla0`` command line: train a VLM into a VLA-0 policy, record demonstrations and
evaluate policies in simulators.

Each command lives in the module that implements it and registers itself with
``add_parser(subparsers)``; this file only wires them together and turns known errors into
one clear line instead of a traceback. ``vla0 --debug <command>`` (or ``VLA0_DEBUG=1``)
prints the traceback behind such a line as well; an unexpected exception always keeps its
traceback, since it is a bug.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from vla0.errors import OneLineParser, UserError, one_line

# (command, module); each module defines add_parser(subparsers) and sets args.func.
COMMANDS = [
    ("make-tiny-model", "vla0.cli.tiny"),
    ("train", "vla0.cli.train"),
    ("demos", "vla0.cli.demos"),
    ("eval", "vla0.cli.evaluate"),
    ("quickstart", "vla0.cli.quickstart"),
    ("export", "vla0.cli.export"),
    ("import-authors", "vla0.cli.import_authors"),
    ("serve", "vla0.cli.serve"),
    ("ablate", "vla0.cli.ablate"),
]
DESCRIPTION = (
    "Turn a vision-language model into a robot policy by the VLA-0 recipe (actions written as "
    "integers): train on LeRobot datasets, record demonstrations and evaluate in simulators."
)


class CommandImportError(Exception):
    """A command's module cannot be imported: the install is broken, not the user's input."""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="vla0", description=DESCRIPTION)
    parser.add_argument(
        "--debug", action="store_true", help="print the full traceback behind an error line (also: VLA0_DEBUG=1)"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command, module in COMMANDS:
        try:
            mod = importlib.import_module(module)
        except Exception as e:  # a missing or broken module hides a whole command: say so
            raise CommandImportError(
                f"command {command!r} cannot be loaded: importing {module} failed with {type(e).__name__}: "
                f"{one_line(e)}"
            ) from e
        mod.add_parser(sub)
    return parser


def _debug_requested(argv: list[str]) -> bool:
    if os.environ.get("VLA0_DEBUG", "").lower() in ("1", "true", "yes", "on"):
        return True
    for arg in argv:  # options before the command name belong to vla0 itself
        if not arg.startswith("-"):
            return False
        if arg == "--debug":
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless Linux: MuJoCo's default (glfw) needs an X server
    from vla0.cli.quiet import quiet

    quiet()
    debug = _debug_requested(argv)
    try:
        parser = build_parser()
    except CommandImportError as e:
        if debug:
            traceback.print_exception(e)
        print(f"vla0: error: {e}" + ("" if debug else " (vla0 --debug shows the traceback)"), file=sys.stderr)
        return 2
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the command they were given to (argparse would name only "vla0")
        inner = [getattr(args, k) for k in ("simulator", "benchmark", "format") if getattr(args, k, None)]
        command = " ".join(["vla0", args.command, *inner[:1]])
        print(f"{command}: error: unrecognized arguments: {' '.join(unknown)}; see {command} --help", file=sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        if debug:
            traceback.print_exception(e)  # with its cause chain
        print(f"vla0 {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vla0 {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
