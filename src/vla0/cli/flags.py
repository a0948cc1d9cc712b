"""Command-line flags generated from (nested) config dataclasses.

Every leaf field ``a.b.c`` becomes ``--a.b.c VALUE`` (``--a.b-c`` works too). Only flags
the user gives are applied, on top of a preset, so presets keep their own defaults.
Lists are comma-separated; ``none`` clears an optional field; booleans take true/false.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import io
import tokenize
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


def add_config_flags(
    parser: argparse.ArgumentParser, cls, group_title: str = "config fields", skip: set[str] = frozenset()
) -> list[str]:
    """Add ``--path.to.field`` for every leaf of ``cls`` not in ``skip``; return the dotted paths.

    Each flag's help is the field's type, its default in ``cls`` and the comment written
    after the field in the dataclass source."""
    note = f"any field of the configuration; the defaults shown are {cls.__name__}'s own"
    if any("--preset" in a.option_strings for a in parser._actions):
        note += ", which a --preset may change (--print-config shows the resolved values)"
    group = parser.add_argument_group(group_title, note)
    paths = []
    for path, hint, default, comment in _leaf_docs(cls):
        if path in skip:
            continue
        names = [f"--{path}"]
        if "_" in path:
            names.append(f"--{path.replace('_', '-')}")
        help_text = f"{type_name(hint)}, default {_show(default)}" + (f": {comment}" if comment else "")
        group.add_argument(
            *names, dest=f"cfg:{path}", default=argparse.SUPPRESS, metavar="V", help=help_text.replace("%", "%%")
        )
        paths.append(path)
    parser.set_defaults(_config_cls=cls)
    return paths


_MISSING = object()


def _leaf_docs(cls, prefix="", instance=_MISSING):
    """(path, hint, default, comment) of every leaf; defaults come from ``cls()`` when it builds."""
    if instance is _MISSING:
        try:
            instance = cls()
        except Exception:  # a required field or a check that needs input: fall back to field defaults
            instance = None
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if instance is not None:
            value = getattr(instance, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = _MISSING
        if dataclasses.is_dataclass(hint):
            yield from _leaf_docs(hint, f"{prefix}{f.name}.", value if dataclasses.is_dataclass(value) else _MISSING)
        else:
            yield f"{prefix}{f.name}", hint, value, comments.get(f.name, "")


def type_name(hint) -> str:
    """``int``, ``float``, ``bool``, ``str``, ``list of str``, ``int or none``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        name = " or ".join(type_name(a) for a in rest)
        return f"{name} or none" if type(None) in args else name
    if typing.get_origin(hint) is list:
        return f"list of {type_name(args[0])}" if args else "list"
    return getattr(hint, "__name__", str(hint))


def _show(value) -> str:
    if value is _MISSING:
        return "(required)"
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return ",".join(_show(v) for v in value) if value else "(empty)"
    if value == "":
        return '""'
    return str(value)


@functools.cache
def field_comments(cls) -> dict[str, str]:
    """{field: the ``# ...`` comment after it} from the class's source; {} when there is none."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    comments: dict[str, str] = {}
    depth, name, start, prev = 0, None, True, None
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.INDENT:
            depth += 1
        elif tok.type == tokenize.DEDENT:
            depth -= 1
        elif tok.type == tokenize.NEWLINE:
            name, start = None, True
            continue
        elif tok.type == tokenize.COMMENT:
            if name is not None and name not in comments:
                comments[name] = tok.string.lstrip("#").strip()
        elif depth == 1 and tok.type == tokenize.OP and tok.string == ":" and prev is not None:
            name = prev  # `field: type ...` in the class body
        if tok.type not in (tokenize.NL, tokenize.COMMENT, tokenize.INDENT, tokenize.DEDENT):
            prev = tok.string if (start and tok.type == tokenize.NAME) else None
            start = False
    return comments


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
