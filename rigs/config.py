"""Stage settings as frozen dataclasses: one definition per setting.

Every stage takes its settings as one frozen dataclass (``EstimateConfig``,
``CamerasConfig``, ...). Each field is declared with :func:`setting`, which gives it, in
one place,

- its default and its meaning (the help text, with the unit in the field's name:
  ``voxel_mm``, ``exclude_within_deg``, ``spacing_px``);
- its command-line flag (``--`` and the field's name with dashes, unless named), its
  choices and old aliases;

From that one definition, :func:`add_flags` builds a command's flags (booleans in one
style, ``--x`` / ``--no-x``), :func:`from_args` builds the config from parsed flags,
and ``docs/commands.md`` is generated from the parsers built that way
(``python -m render.commands_doc``), so the help, the docs and the stage cannot disagree.

Validation lives in the config's ``__post_init__`` and speaks of fields, not flags
(``spacing_px: expected > 0, found -1``): the same config is built by the commands,
by tests and by programs. :func:`check` raises the package's own error with the field
named in its ``field`` attribute; a command maps it back to its flag and exits 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import numbers
import typing
from collections.abc import Callable, Iterable, Sequence
from typing import Any

__all__ = [
    "add_flags",
    "changed",
    "check",
    "flag_of",
    "from_args",
    "is_int",
    "is_real",
    "setting",
]


def setting(
    default: Any,
    help: str,
    *,
    flag: str | None = None,
    aliases: Sequence[str] = (),
    choices: Sequence[Any] | None = None,
    metavar: str | None = None,
    parse: Callable[[str], Any] | None = None,
    cli: bool = True,
    repeat: bool = False,
) -> Any:
    """A dataclass field with what a command and the docs need to show it.

    Parameters
    ----------
    default
        The default value (immutable: use a tuple for a list of values).
    help : str
        One sentence: what the setting does, with its unit where the name has none.
    flag : str, optional
        The option string; default ``--`` and the field's name with dashes.
    aliases : sequence of str
        Older option strings that still work (not shown in the docs' table); for a
        boolean, a hidden switch that sets False if it starts with ``--no-`` or is
        marked with a leading ``!`` (``"!--keep-median"``), else True.
    choices : sequence, optional
        The allowed values, shown in ``--help``.
    metavar : str, optional
        The value's placeholder in ``--help``.
    parse : callable(str) -> value, optional
        Converts the flag's text (default: the field's type; raise ``ValueError`` with
        what was expected).
    cli : bool
        False for settings only a program can pass (a callback, an array).
    repeat : bool
        A tuple field whose flag is given once per value (``--camera 3 --camera 7``).
    """
    meta = {
        "help": help, "flag": flag, "aliases": tuple(aliases), "choices": choices,
        "metavar": metavar, "parse": parse, "cli": cli, "repeat": repeat,
    }  # fmt: skip
    return dataclasses.field(default=default, metadata=meta)


def is_int(value: Any, low: int, high: int | None = None, *, none: bool = False) -> bool:
    """``value`` is an integer (not a bool) in [low, high]; None passes when ``none``."""
    if value is None:
        return none
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= low
    return ok and (high is None or value <= high)


def is_real(value: Any) -> bool:
    """``value`` is a real number (not a bool, not NaN)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and value == value


def check(config: Any, ok: bool, name: str, expected: str, found: Any = None) -> None:
    """Raise ``config.error`` (the package's error class) unless ``ok``.

    The message is ``NAME: expected EXPECTED, found FOUND`` (FOUND defaults to the
    field's value); the exception's ``field`` attribute is ``name`` and its ``flag``
    attribute the field's option string, for the commands' messages.
    """
    if ok:
        return
    value = getattr(config, name) if found is None else found
    exc = config.error(f"{name}: expected {expected}, found {value!r}")
    exc.field, exc.flag = name, flag_of(type(config), name)
    raise exc


def flag_of(cls: type, name: str) -> str:
    """The option string of field ``name`` of config class ``cls``."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get("flag") or "--" + name.replace("_", "-")
    raise KeyError(name)


def _fields(cls: type, only: Iterable[str] | None = None) -> list[dataclasses.Field]:
    names = None if only is None else set(only)
    return [
        f
        for f in dataclasses.fields(cls)
        if f.metadata.get("cli", False) and (names is None or f.name in names)
    ]


def _value_type(cls: type, f: dataclasses.Field) -> type:
    """The field's scalar type (``int`` for ``int | None``, ``int`` for ``tuple[int, ...]``)."""
    hint = typing.get_type_hints(cls)[f.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    origin = typing.get_origin(hint)
    if origin is tuple:
        return args[0]
    if args and origin is not None:
        return args[0] if typing.get_origin(args[0]) is not tuple else typing.get_args(args[0])[0]
    return hint


def _converter(cls: type, f: dataclasses.Field) -> Callable[[str], Any]:
    parse = f.metadata.get("parse") or _value_type(cls, f)

    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            detail = str(exc) if f.metadata.get("parse") else f"a {parse.__name__}"
            raise argparse.ArgumentTypeError(
                detail if detail.startswith("expected") else f"expected {detail}, found {text!r}"
            ) from None

    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


def add_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    only: Iterable[str] | None = None,
    prefix: str = "",
) -> None:
    """Add a flag per command-line field of config class ``cls`` to ``parser``.

    Booleans get ``--x`` and ``--no-x``; the default is shown by the family's help
    formatter. ``prefix`` goes before each help text (``"merge: "``). The parsed value
    lands in ``args.<field name>``; one flag may serve two configs that share a field.
    """
    for f in _fields(cls, only):
        m = f.metadata
        flag = flag_of(cls, f.name)
        # argparse formats help with %: a literal one is doubled.
        kw: dict[str, Any] = {"dest": f.name, "help": (prefix + m["help"]).replace("%", "%%")}
        default = f.default
        aliases = m["aliases"]
        if _value_type(cls, f) is bool:
            kw.update(action=argparse.BooleanOptionalAction, default=default)
            # An old switch (``--no-fill``) keeps working, unlisted.
            for alias in aliases:
                if alias == "--no-" + flag[2:]:  # BooleanOptionalAction's own
                    continue
                value = not alias.startswith(("--no-", "!"))
                parser.add_argument(
                    alias.lstrip("!"),
                    dest=f.name,
                    action="store_const",
                    const=value,
                    default=argparse.SUPPRESS,
                    help=argparse.SUPPRESS,
                )
            aliases = ()
        else:
            kw.update(type=_converter(cls, f), default=default)
            if m["choices"] is not None:
                kw["choices"] = m["choices"]
            if m["choices"] is None:
                kw["metavar"] = m["metavar"] or flag[2:].upper().replace("-", "_")
            if m["repeat"]:  # argparse appends to a list: None stands for the default
                kw.update(action="append", default=None)
            elif isinstance(default, tuple):
                kw.update(nargs="+", default=default)
        if flag in _option_strings(parser):
            continue  # another config of the command declared the same field
        parser.add_argument(flag, *aliases, **kw)


def _option_strings(parser) -> set[str]:
    container = getattr(parser, "_container", parser)  # a group adds to its parser
    while hasattr(container, "_container"):
        container = container._container
    return set(container._option_string_actions)


def from_args(cls: type, args: argparse.Namespace, **extra: Any) -> Any:
    """The config of class ``cls`` from parsed flags (fields the command did not
    declare keep their defaults); ``extra`` fields are passed through."""
    values = {}
    for f in _fields(cls):
        value = getattr(args, f.name, None)
        if hasattr(args, f.name) and not (f.metadata["repeat"] and value is None):
            values[f.name] = value
    for name, value in values.items():
        if isinstance(value, list):
            values[name] = tuple(value)
    return cls(**values, **extra)


def changed(cls: type, args: argparse.Namespace) -> list[str]:
    """The flags of config class ``cls`` whose parsed value is not the field's default
    (for a command to refuse flags of a stage it is not running)."""
    out = []
    for f in _fields(cls):
        value = getattr(args, f.name, None)
        if f.metadata["repeat"] and value is None:
            continue
        if hasattr(args, f.name) and value != f.default:
            out.append(flag_of(cls, f.name))
    return out
