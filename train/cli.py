"""Argument parsing shared by the command-line programs: seed ranges, ``--env KEY=VALUE``
overrides, and an ``argparse`` parser generated from a dataclass (one declaration per option)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import typing
from typing import Any, Callable, Sequence

from vapf_env.extras import require_extra

__all__ = ["require_extra", "positive_number", "positive_int", "parse_seeds", "parse_override", "format_overrides", "option", "dataclass_parser", "from_namespace"]


def announce_compile(prog: str) -> None:
    """Say on stderr, once, before ``prog``'s first steps, that the numba kernels are compiling
    (the first run after an install or an update: about a minute with nothing else to show);
    silent where they are cached or the backend is numpy."""
    import sys

    from vapf_env.backend import kernels_compile_first

    if kernels_compile_first():
        print(f"{prog}: compiling the numba kernels (the first run after an install or an update, about a minute; "
              "later runs load them from numba's cache)", file=sys.stderr, flush=True)


def parse_seeds(text: str, limit: int | None = None) -> list[int]:
    """``"0-19"``, ``"0,3,5"`` or a mix (``"0-4,10"``) → list of distinct non-negative ints, in order.
    At most ``limit`` seeds (default :data:`vapf_env.validation.MAX_NUM_ENVS`, the largest batch),
    counted before any list is built; a reversed range (``5-1``) is an error, not an empty one."""
    from vapf_env.validation import MAX_NUM_ENVS

    limit = MAX_NUM_ENVS if limit is None else limit
    if not isinstance(text, str) or not text.strip():
        raise ValueError("empty seed list; use e.g. 0-19 or 0,3,5")
    if len(text) > 10_000:
        raise ValueError(f"seed list of {len(text)} characters; use ranges like 0-19")
    out: list[int] = []
    count = 0
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if m is None:
            raise ValueError(f"malformed seed range {part!r} in {text!r}; use e.g. 0-19 or 0,3,5 "
                             "(non-negative integers, ranges as LO-HI)")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"malformed seed range {part!r}: {hi} < {lo}")
        if hi >= 2**63:
            raise ValueError(f"seed {hi} in {part!r} is too large (at most 2**63 - 1)")
        count += hi - lo + 1
        if count > limit:
            raise ValueError(f"{text!r} names more than {limit} seeds (MAX_NUM_ENVS: they run as one batch); "
                             "split the range over several runs")
        out.extend(range(lo, hi + 1))
    seen: set[int] = set()
    return [s for s in out if not (s in seen or seen.add(s))]


def positive_number(text: str) -> float:
    """An ``argparse`` type: a finite number > 0 (``nan``, ``inf``, ``0`` and ``-1`` are refused)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x == x and abs(x) != float("inf") and x > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return x


def positive_int(text: str) -> int:
    """An ``argparse`` type: an int >= 1."""
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if x < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return x


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` → ``(KEY, VALUE)``, VALUE read as JSON when it parses (``3``, ``true``) else a string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--env expects KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        value = json.loads(v)
    except json.JSONDecodeError:
        value = v
    return k.strip(), value


def format_overrides(overrides: dict) -> str:
    """``k_o=20.0, delta0=1.0`` (``none`` when empty), for headers and logs."""
    return ", ".join(f"{k}={v!r}" for k, v in overrides.items()) or "none"


def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,
           parse: Callable[[str], Any] | None = None, choices: Sequence[Any] | None = None, metavar: str | None = None,
           append: bool = False, default_factory: Callable[[], Any] | None = None, show: str | None = None) -> Any:
    """A dataclass field that is also a command-line option (see :func:`dataclass_parser`).

    ``help`` is the option's help text; ``flag`` its name (default ``--field-name``); ``parse``
    turns one string into the field's value (default: the field's type); a bool becomes
    ``--x / --no-x``; ``append`` collects repeated ``KEY=VALUE`` flags into a dict; ``show`` is the
    default as ``--help`` prints it (default: the value, a tuple comma-separated)."""
    meta = {"help": help, "flag": flag, "parse": parse, "choices": choices, "metavar": metavar, "append": append,
            "show": show}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _scalar_type(annotation) -> Callable[[str], Any]:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    base = args[0] if args else annotation
    return base if base in (int, float, str) else str


def dataclass_parser(cls, **parser_kwargs) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one option per field of the dataclass ``cls`` (fields made with
    :func:`option`), each showing its help and default in ``--help``."""
    parser = argparse.ArgumentParser(formatter_class=argparse.RawDescriptionHelpFormatter, **parser_kwargs)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        shown = meta.get("show") or (",".join(map(str, default)) if isinstance(default, tuple) else default)
        text = f"{meta.get('help', '')} (default: {shown})"
        kw: dict[str, Any] = {"dest": f.name, "help": text.replace("%", "%%")}
        if meta.get("append"):
            action = parser.add_argument(flag, type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                                         **kw)
        elif hints[f.name] is bool:
            action = parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, **kw)
        else:
            action = parser.add_argument(flag, type=meta.get("parse") or _scalar_type(hints[f.name]), default=default,
                                         choices=meta.get("choices"), metavar=meta.get("metavar"), **kw)
        action.help = kw["help"]  # BooleanOptionalAction of Python < 3.13 appends its own default
    return parser


def from_namespace(cls, ns: argparse.Namespace):
    """The dataclass ``cls`` from a namespace of :func:`dataclass_parser` (``append`` fields as dicts)."""
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(ns, f.name)
        values[f.name] = dict(v) if f.metadata.get("append") else v
    return cls(**values)
