"""Typed dataclass configurations on the command line: one ``--field-name`` option per field."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def _or_none(parse):
    """``parse``, or None for the text ``none`` (an optional field's unset value)."""

    def parse_or_none(text: str):
        return None if text.lower() == "none" else parse(text)

    parse_or_none.__name__ = getattr(parse, "__name__", "value")  # argparse names the type in its errors
    return parse_or_none


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "", title: str | None = None) -> None:
    """Add an option for every field of dataclass ``cls``, defaulting to the field's default.

    ``prefix`` namespaces the options (``--env-motion-noise``) when several configs share a parser.
    Fields marked ``metadata={"cli": False}`` get no option (they keep their default).
    """
    group = parser.add_argument_group(title or cls.__name__)
    hints = typing.get_type_hints(cls)
    for f in _cli_fields(cls):
        name = "--" + (prefix + "-" if prefix else "") + f.name.replace("_", "-")
        dest = (prefix + "_" if prefix else "") + f.name
        hint = hints[f.name]
        origin = typing.get_origin(hint)
        args = typing.get_args(hint)
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        kwargs: dict[str, Any] = {"dest": dest, "default": default}
        optional = False
        if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
            non_none = [a for a in args if a is not type(None)]
            optional = len(non_none) < len(args)
            hint = non_none[0] if len(non_none) == 1 else str
            origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin in (tuple, list):
            kwargs.update(type=args[0] if args else float, nargs="+")
        elif hint is bool:
            kwargs.update(type=_parse_bool, metavar="BOOL")
        elif typing.get_origin(hint) is typing.Literal:
            kwargs.update(choices=list(typing.get_args(hint)))
        elif optional and hint in (int, float):
            kwargs.update(type=_or_none(hint), metavar=hint.__name__.upper() + "|none")
        else:
            kwargs.update(type=hint)
        described = field_comments(cls).get(f.name, "").replace("%", "%%")  # argparse %-formats help
        kwargs["help"] = f"{described} (default: {default})" if described else f"(default: {default})"
        group.add_argument(name, **kwargs)


@functools.cache
def field_comments(cls: type) -> dict[str, str]:
    """Each field's comment in ``cls``'s source (the comment lines just above it and any on its
    line), as one line: the options' help says what the code's own comments say. Empty without source."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments, code_lines = {}, set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            code_lines.add(tok.start[0])
    body = ast.parse(source).body[0].body
    out = {}
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above, line = [], node.lineno - 1
        while line in comments and line not in code_lines:
            above.insert(0, comments[line])
            line -= 1
        own = [comments[n] for n in range(node.lineno, node.end_lineno + 1) if n in comments]
        text = " ".join(above + own)
        if text:
            out[node.target.id] = text
    return out


def dataclass_from_arguments(cls: type[T], args: argparse.Namespace, prefix: str = "") -> T:
    """Build ``cls`` from the options that :func:`add_dataclass_arguments` added."""
    values = {}
    for f in _cli_fields(cls):
        dest = (prefix + "_" if prefix else "") + f.name
        value = getattr(args, dest)
        if isinstance(value, list):
            value = tuple(value)
        values[f.name] = value
    return cls(**values)


def _cli_fields(cls: type) -> list[dataclasses.Field]:
    """The fields of dataclass ``cls`` that are set on the command line."""
    return [f for f in dataclasses.fields(cls) if f.init and f.metadata.get("cli", True)]
