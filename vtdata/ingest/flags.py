"""Command-line flags made from an options dataclass, so that each default and each help text is stated
once, on the dataclass field (:func:`option`), for ``vtdata ingest`` and ``vtdata import-vtdexmanip``."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import Any


def option(default: Any, help: str, *, flag: str | None = None, type: Callable | None = None,
           choices: tuple | Callable[[], list] | None = None, within: tuple[float, float] | None = None,
           shown: Callable[[Any], Any] | None = None, convert: Callable[[Any], Any] | None = None) -> Any:
    """A dataclass field that is also a command-line flag (``--field-name`` unless ``flag`` is given).

    ``type``: what argparse parses (default: the default's type; a bool default is a switch);
    ``choices``: the allowed values (or a function giving them, called when the parser is made);
    ``within``: (low, high), checked after parsing; ``shown``: the flag's default as the user gives it
    (from the field's); ``convert``: the parsed value (not None) to the field's, raising ValueError
    with the rest of a sentence that starts with the flag ("must be ...")."""
    meta = {"help": help, "flag": flag, "type": type, "choices": choices, "within": within, "shown": shown,
            "convert": convert}
    return dataclasses.field(default=default, metadata={"flag": meta})


def _flags(cls) -> list[tuple[dataclasses.Field, dict, str]]:
    out = []
    for f in dataclasses.fields(cls):
        if "flag" in f.metadata:
            meta = f.metadata["flag"]
            out.append((f, meta, meta["flag"] or "--" + f.name.replace("_", "-")))
    return out


def add_flags(parser: argparse.ArgumentParser, cls) -> None:
    """One flag per :func:`option` field of ``cls``, in field order."""
    for f, meta, flag in _flags(cls):
        default = meta["shown"](f.default) if meta["shown"] else f.default
        if isinstance(default, bool) and meta["type"] is None:
            parser.add_argument(flag, action="store_true", help=meta["help"])
            continue
        choices = meta["choices"]() if callable(meta["choices"]) else meta["choices"]
        kind = meta["type"] or (type(default) if default is not None else str)
        kw = {"choices": list(choices)} if choices is not None else {}
        parser.add_argument(flag, type=kind, default=default, help=meta["help"], **kw)


def options_from_args(cls, args: argparse.Namespace, prog: str, **extra):
    """``cls`` from the parsed flags (plus ``extra`` fields); a value out of range or refused by its
    ``convert`` exits naming the flag."""
    values = {}
    for f, meta, flag in _flags(cls):
        value = getattr(args, flag[2:].replace("-", "_"))
        low_high = meta["within"]
        if low_high is not None and not low_high[0] <= value <= low_high[1]:
            raise SystemExit(f"{prog}: {flag} must be within {low_high[0]}..{low_high[1]}")
        if meta["convert"] is not None and value is not None:
            try:
                value = meta["convert"](value)
            except ValueError as exc:
                raise SystemExit(f"{prog}: {flag} {exc}") from None
        values[f.name] = value
    return cls(**values, **extra)
