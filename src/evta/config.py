"""Typed dataclass configs that are also the command line: each field's ``help`` is its ``--help`` text."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any


def opt(default: Any, help: str, **kwargs: Any) -> Any:  # noqa: A002 - mirrors argparse
    """A dataclass field with help text (and optional argparse ``choices``, ``metavar``, ``nargs``; ``aliases``:
    more option strings; ``positional=True``: a positional argument named after the field, not an option)."""
    if isinstance(default, (list, dict, tuple)):
        value = default
        return dataclasses.field(default_factory=lambda: type(value)(value), metadata={"help": help, **kwargs})
    return dataclasses.field(default=default, metadata={"help": help, **kwargs})


def same_as(cls: type, name: str, **override: Any) -> Any:
    """A field with the default, help and choices of ``cls``'s field ``name``, any of them overridden
    (``default=...``, ``help=...``): an option two commands share is written once."""
    field = cls.__dataclass_fields__[name]
    meta = {**field.metadata, **{k: v for k, v in override.items() if k != "default"}}
    if "default" in override:
        default = override["default"]
    elif field.default is not dataclasses.MISSING:
        default = field.default
    elif field.default_factory is not dataclasses.MISSING:
        default = field.default_factory()
    else:  # a required field stays required
        return required(meta.pop("help"), **meta)
    return opt(default, meta.pop("help"), **meta)


def required(help: str, **kwargs: Any) -> Any:  # noqa: A002 - mirrors argparse
    """A dataclass field without a default: a required option on the command line."""
    return dataclasses.field(metadata={"help": help, **kwargs})


EXPLICIT = "_explicit_options"
"""Namespace attribute holding the ``dest`` of every option given on the command line."""


def _remember(namespace: argparse.Namespace, dest: str) -> None:
    given = set(getattr(namespace, EXPLICIT, ()))
    given.add(dest)
    setattr(namespace, EXPLICIT, given)


class _Recorded(argparse.Action):
    """Mixed into an argparse action: also record that the option was given."""

    def __call__(self, parser, namespace, values, option_string=None):  # noqa: ANN001
        super().__call__(parser, namespace, values, option_string)
        _remember(namespace, self.dest)


class _Store(_Recorded, argparse._StoreAction):
    pass


class _Bool(_Recorded, argparse.BooleanOptionalAction):
    pass


def explicit_fields(cls: type, args: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The fields of ``cls`` given on the command line, whatever their value (a flag equal to its default
    still counts, so it overrides a preset)."""
    given = getattr(args, EXPLICIT, set())
    return {f.name: _field_value(cls, f.name, getattr(args, f.name))
            for f in dataclasses.fields(cls) if f.name in given and f.name not in skip}


def _field_value(cls: type, name: str, value: Any) -> Any:
    """``value`` as parsed, a list made a tuple where the field is one (argparse gives lists)."""
    if isinstance(value, list) and typing.get_origin(_unwrap_optional(typing.get_type_hints(cls)[name])) is tuple:
        return tuple(value)
    return value


def _unwrap_optional(hint: Any) -> Any:
    """``X`` for ``X | None`` (or ``Optional[X]``); any other hint as it is."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _show(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(map(str, value)) if value else "none"
    return str(value)


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (),
                            presets: dict[str, dict[str, Any]] | None = None) -> None:
    """One ``--field-name`` option per field of ``cls`` that has help text (:func:`opt`): its type, default,
    choices and help come from the field. ``presets`` (name -> field values) are listed in each field's help
    where they set it. A field's ``aliases`` metadata adds more option strings, ``nargs`` overrides a list's
    ``*`` (``+``: at least one, ``2``: exactly two), ``positional`` makes it a positional argument."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(cls.__name__)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get("help"):
            continue
        flags = ["--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
        hint = hints[f.name]
        needed = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if needed else (f.default if f.default is not dataclasses.MISSING
                                       else f.default_factory())  # type: ignore[misc]
        shown = "required" if needed else f"default: {_show(default)}"
        set_by = [f"{name} {_show(values[f.name])}" for name, values in (presets or {}).items() if f.name in values]
        if set_by:
            shown += "; presets: " + ", ".join(set_by)
        text = f.metadata["help"]
        positional = f.metadata.get("positional", False)
        if not (default is None and not needed and "(default" in text) and not (positional and needed):
            text += f" ({shown})"  # unless the help says what None means, or a positional is needed anyway
        kwargs: dict[str, Any] = {"default": default, "help": text.replace("%", "%%"),
                                  "dest": f.name}
        if needed:
            kwargs["required"] = True
        if positional:  # argparse names a positional by its dest and never calls it required
            flags = [kwargs.pop("dest")]
            if not kwargs.pop("required", False):
                kwargs["nargs"] = "?"  # a positional with a default may be left out
        for key in ("choices", "metavar", "nargs"):
            if key in f.metadata:
                kwargs[key] = f.metadata[key]
        origin = typing.get_origin(hint)
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if hint is bool or args == [bool]:  # bool | None: --flag / --no-flag, None when neither is given
            group.add_argument(*flags, action=_Bool, **kwargs)
            continue
        inner = _unwrap_optional(hint)  # list[X] | None: a list option whose default is None
        if typing.get_origin(inner) in (list, tuple):
            items = [a for a in typing.get_args(inner) if a is not Ellipsis]
            kwargs.setdefault("nargs", "*")
            group.add_argument(*flags, type=items[0] if items else str, action=_Store, **kwargs)
        elif origin is typing.Union or origin is types.UnionType or (args and origin is not None):
            group.add_argument(*flags, type=args[0], action=_Store, **kwargs)
        else:
            group.add_argument(*flags, type=hint, action=_Store, **kwargs)


def dataclass_from_args(cls: type, args: argparse.Namespace, **extra: Any) -> Any:
    values = {f.name: _field_value(cls, f.name, getattr(args, f.name))
              for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    values.update(extra)
    return cls(**values)
