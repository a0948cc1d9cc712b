"""Errors that mean "the user's input is wrong": the CLI prints them as one line
(``vla0 <command>: error: ...``, exit 2); ``vla0 --debug`` also prints the traceback of the
exception a UserError was raised from."""

import argparse
import dataclasses
import math


class UserError(Exception):
    """A problem with the user's input (bad path, unknown key, bad value)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse's own refusals (an unknown flag, a bad choice, a missing argument) as one line too,
    ``vla0 train: error: unrecognized arguments: --policy.nope 1; see vla0 train --help``, not the
    usage text; its subcommands' parsers are of this class as well."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def one_line(e: BaseException, limit: int = 300) -> str:
    """The message of an exception from elsewhere (a library's, often several lines) as one line of
    at most ``limit`` characters, for the UserError that names it; "(no message)" when it has none."""
    return " ".join(str(e).split())[:limit] or "(no message)"


def check_choice(what: str, value, choices: tuple[str, ...]):
    """``value`` if it is one of ``choices``, else a UserError:
    ``WHAT must be one of A, B, C; got 'x'``."""
    if value not in choices:
        raise UserError(f"{what} must be one of {', '.join(map(str, choices))}; got {value!r}")
    return value


def check_flags(cfg, at_least: dict[int, tuple[str, ...]] = None, positive: tuple[str, ...] = ()) -> None:
    """Refuse, as one line naming the flag, a field of ``cfg`` below its minimum
    (``at_least={1: ("steps",), 0: ("videos",)}``) or a ``positive`` one that is not > 0; and any float
    field of ``cfg`` that is NaN or infinite (``check_finite``)."""
    if dataclasses.is_dataclass(cfg):
        check_finite(cfg, "--")
    for minimum, names in (at_least or {}).items():
        for name in names:
            if getattr(cfg, name) < minimum:
                raise UserError(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(cfg, name)}")
    for name in positive:
        if not getattr(cfg, name) > 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {getattr(cfg, name)}")


def check_finite(cfg, prefix: str = "") -> None:
    """Refuse, as one line naming the field (``prefix`` + its name, e.g. ``--train.lr``), a float field of
    the dataclass ``cfg``, or a float in a list field, that is NaN or infinite: no config value that must
    be a number reaches torch as one that is not."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        items = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in items):
            raise UserError(f"{prefix}{f.name.replace('_', '-')} must be a finite number, got {value}")
