"""Command-line flags made from an options dataclass, so that each default and each help text is stated
once, on the dataclass field (:func:`option`), for ``vtdata ingest`` and ``vtdata import-vtdexmanip``.

Both commands use ``argparse.ArgumentDefaultsHelpFormatter``, which appends ``(default: X)`` to every
help text. A field whose help states its default in words ("default: estimated") or whose default is
None would read "(default: estimated) (default: None)": :func:`add_flags` keeps such a default away
from the formatter (see :func:`_states_its_default`), so every flag's default is shown exactly once.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Callable
from typing import Any, NoReturn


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


_SAYS_DEFAULT = re.compile(r"\bdefault\b", re.I)


def _states_its_default(help: str, default: Any) -> bool:
    """Whether the help text already says what the default is (or there is no default worth showing:
    None), so that the help formatter must not append ``(default: ...)``."""
    return default is None or _SAYS_DEFAULT.search(help) is not None


def add_flags(parser: argparse.ArgumentParser, cls) -> None:
    """One flag per :func:`option` field of ``cls``, in field order.

    A flag whose help states its default gets its default from ``parser.set_defaults`` and
    ``argparse.SUPPRESS`` as the action's own, which ``ArgumentDefaultsHelpFormatter`` does not show."""
    for f, meta, flag in _flags(cls):
        default = meta["shown"](f.default) if meta["shown"] else f.default
        if isinstance(default, bool) and meta["type"] is None:
            parser.add_argument(flag, action="store_true", help=meta["help"])
            continue
        choices = meta["choices"]() if callable(meta["choices"]) else meta["choices"]
        kind = meta["type"] or (type(default) if default is not None else str)
        kw = {"choices": list(choices)} if choices is not None else {}
        if _states_its_default(meta["help"], default):
            parser.set_defaults(**{_dest(flag): default})  # before add_argument, which would take it over
            default = argparse.SUPPRESS
        parser.add_argument(flag, type=kind, default=default, help=meta["help"], **kw)


def _dest(flag: str) -> str:
    return flag[2:].replace("-", "_")


def usage_error(prog: str, text: str) -> NoReturn:
    """A command-line mistake: one line on stderr, exit status 2 (as argparse's own errors)."""
    print(f"{prog}: {text}", file=sys.stderr)
    raise SystemExit(2)


def options_from_args(cls, args: argparse.Namespace, prog: str, **extra):
    """``cls`` from the parsed flags (plus ``extra`` fields); a value out of range or refused by its
    ``convert`` exits naming the flag (:func:`usage_error`)."""
    values = {}
    for f, meta, flag in _flags(cls):
        value = getattr(args, _dest(flag))
        low_high = meta["within"]
        if low_high is not None and value is not None and not low_high[0] <= value <= low_high[1]:
            usage_error(prog, f"{flag} must be within {low_high[0]}..{low_high[1]}")
        if meta["convert"] is not None and value is not None:
            try:
                value = meta["convert"](value)
            except ValueError as exc:
                usage_error(prog, f"{flag} {exc}")
        values[f.name] = value
    return cls(**values, **extra)
