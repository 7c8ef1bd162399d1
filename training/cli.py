"""The training CLIs' flags, derived from the config dataclasses (the way LeRobot's draccus and openpi's tyro do it,
in a few lines of our own): each field is the flag ``--field-name``, typed by its annotation, documented by the
comment above or beside it in the class, defaulting to None so that the dataclass's own default applies. A field
whose text form needs parsing names its parser in ``field(metadata={"parse": ...})``, and one with a fixed set of
values its ``choices``; a new field is a new flag, in ``--help`` and in recipes, with no second edit.

Not a third-party parser: the configs stay plain dataclasses that rebuild from a run's config.json, and argparse is
what every other CLI here uses.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Any


def field_docs(cls: type) -> dict[str, str]:
    """field name -> the comment lines right above its line in the class body, and the comment on the line."""
    lines = textwrap.dedent(inspect.getsource(cls)).splitlines()
    docs: dict[str, str] = {}
    for node in ast.parse("\n".join(lines)).body[0].body:  # type: ignore[attr-defined]
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        above, i = [], node.lineno - 2
        while i >= 0 and lines[i].strip().startswith("#") and not lines[i].strip().startswith("# ---"):
            above.insert(0, lines[i].strip().lstrip("#").strip())
            i -= 1
        beside = lines[node.lineno - 1].partition("  #")[2].strip()
        docs[node.target.id] = " ".join(x for x in (*above, beside) if x)
    return docs


def _flag_kwargs(f: dataclasses.Field, hint: Any) -> dict:
    if "parse" in f.metadata:
        return {"nargs": "+", "metavar": f.metadata.get("metavar")}
    if "choices" in f.metadata:
        return {"choices": f.metadata["choices"]}
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None
        hint = args[0]
        args = list(typing.get_args(hint))
    if hint is bool:
        return {"action": "store_true"}
    if typing.get_origin(hint) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": args[0], "nargs": "+"}
        return {"type": args[0], "nargs": len(args)}
    if hint in (int, float, str):
        return {"type": hint}
    raise TypeError(f"{f.name}: no flag for a {hint!r} field; give it metadata={{'parse': ...}}")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def add_fields(p: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """One flag per field of the dataclass ``cls`` (but ``skip``), its help the field's comment and default."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        text = docs.get(f.name, "").replace("%", "%%")
        p.add_argument(
            "--" + f.name.replace("_", "-"),
            default=None,
            help=f"{text} (default: {_default(f)!r})",
            **_flag_kwargs(f, hints[f.name]),
        )


def overrides(args: argparse.Namespace, cls: type) -> dict:
    """The fields of ``cls`` given on the command line (or by a recipe), parsed: field name -> value."""
    out = {}
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name, None)
        if v is None:
            continue
        out[f.name] = f.metadata["parse"](v, "--" + f.name.replace("_", "-")) if "parse" in f.metadata else v
    return out


# ---------------------------------------------------------------------------------------------- text forms
def key_values(items: list[str], flag: str) -> dict[str, float]:
    """``["ee_pos=0.005", ...]`` -> ``{"ee_pos": 0.005, ...}``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            out[key] = float(value)
        except ValueError:
            sep = ""
        if not sep or not key:
            raise SystemExit(f"{flag}: expected KEY=NUMBER, got {item!r}")
    return out


def relative_groups(items: list[str], flag: str) -> dict[str, list]:
    """``["candies=ee_pos:2"]`` -> ``{"candies": ["ee_pos", 2]}``."""
    out = {}
    for item in items:
        key, _, rest = item.partition("=")
        ref, _, m = rest.partition(":")
        if not (key and ref and m.isdigit()):
            raise SystemExit(f"{flag}: expected KEY=REF:M, got {item!r}")
        out[key] = [ref, int(m)]
    return out
