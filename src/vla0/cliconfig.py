"""Command-line flags generated from (nested) config dataclasses.

Every leaf field ``a.b.c`` becomes ``--a.b.c VALUE`` (``--a.b-c`` works too). Only flags
the user gives are applied, on top of a preset, so presets keep their own defaults.
Lists are comma-separated; ``none`` clears an optional field; booleans take true/false.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing

from vla0.errors import UserError

_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}


def _leaves(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _leaves(hint, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", hint


def _parser_for(hint):
    args = typing.get_args(hint)
    optional = (typing.get_origin(hint) in (typing.Union, types.UnionType)) and type(None) in args
    base = next((a for a in args if a is not type(None)), hint) if optional else hint
    origin = typing.get_origin(base)
    item = typing.get_args(base)[0] if origin is list else None

    def scalar(t, text: str):
        if t is bool:
            low = text.lower()
            if low not in _TRUE | _FALSE:
                raise ValueError(f"expected true or false, got {text!r}")
            return low in _TRUE
        return t(text)

    def parse(text: str):
        if optional and text.lower() in ("none", "null"):
            return None
        if origin is list:
            return [scalar(item, x.strip()) for x in text.split(",") if x.strip()]
        return scalar(base, text)

    return parse


def add_config_flags(parser: argparse.ArgumentParser, cls, group_title: str = "config fields") -> list[str]:
    """Add ``--path.to.field`` for every leaf of ``cls``; return the dotted paths."""
    group = parser.add_argument_group(group_title, "any field of the configuration (see run_config.json)")
    paths = []
    for path, hint in _leaves(cls):
        names = [f"--{path}"]
        if "_" in path:
            names.append(f"--{path.replace('_', '-')}")
        group.add_argument(*names, dest=f"cfg:{path}", default=argparse.SUPPRESS, metavar="V", help=str(hint))
        paths.append(path)
    parser.set_defaults(_config_cls=cls)
    return paths


def apply_flags(config, args: argparse.Namespace, extra: dict[str, str] | None = None):
    """Set every ``cfg:`` value (and ``extra`` {path: text}) from the command line on ``config``."""
    hints = dict(_leaves(type(config)))
    values = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:")}
    values.update(extra or {})
    for path, text in values.items():
        if path not in hints:
            raise UserError(f"unknown config field {path!r}")
        try:
            value = _parser_for(hints[path])(text)
        except ValueError as e:
            raise UserError(f"--{path}: {e}") from e
        *parents, leaf = path.split(".")
        obj = config
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, leaf, value)
    _revalidate(config)
    return config


def _revalidate(obj) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            _revalidate(v)
    post = getattr(obj, "__post_init__", None)
    if post is not None:
        try:
            post()
        except ValueError as e:
            raise UserError(str(e)) from e
