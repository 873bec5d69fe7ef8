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
    owner = cls
    while name in routes(owner):  # a nested config's field: from the config it is in
        holder, name = routes(owner)[name]
        owner = _nested_cls(owner, owner.__dataclass_fields__[holder])
    field = owner.__dataclass_fields__[name]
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


def nested(factory: Any, only: tuple[str, ...] | None = None, skip: tuple[str, ...] = (),
           rename: dict[str, str] | None = None, options: dict[str, dict[str, Any]] | None = None) -> Any:
    """A field holding another config (``factory()``: its default, e.g. ``lambda: TrainConfig(epochs=2)``). Its
    fields become options of the outer config under their own names (``--epochs``), all of them or ``only``
    those, less ``skip``; ``rename`` (inner name -> outer name) gives some of them another name in the outer
    config, ``options`` (inner name -> metadata) another help text or choices there. With :func:`flat_fields`
    the outer class also takes them as keywords and attributes, under their outer names."""
    return dataclasses.field(default_factory=factory, metadata={
        "nested": True, "only": only, "skip": tuple(skip), "rename": dict(rename or {}), "options": dict(options or {})})


def _is_nested(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("nested"))


def _exposed(f: dataclasses.Field, name: str) -> bool:
    only = f.metadata.get("only")
    return (only is None or name in only) and name not in f.metadata.get("skip", ())


def _nested_cls(cls: type, f: dataclasses.Field) -> type:
    return _unwrap_optional(typing.get_type_hints(cls)[f.name])


def _source(f: dataclasses.Field) -> str:
    """The name a (possibly renamed) option field has in the config class it belongs to."""
    return f.metadata.get("source", f.name)


def routes(cls: type) -> dict[str, tuple[str, str]]:
    """``{outer name: (nested field, name there)}`` of every field a nested config exposes (:func:`nested`),
    e.g. ``{"d_model": ("model", "d_model")}`` (the name there may route on into a config nested in that one);
    a config's own fields are not in it."""
    out: dict[str, tuple[str, str]] = {}
    for f in dataclasses.fields(cls):
        if not _is_nested(f):
            continue
        sub = _nested_cls(cls, f)
        inner = [g.name for g in dataclasses.fields(sub) if not _is_nested(g)] + list(routes(sub))
        out.update({f.metadata["rename"].get(name, name): (f.name, name) for name in inner if _exposed(f, name)})
    return out


def flat_fields(cls: type) -> type:
    """Class decorator for a dataclass with :func:`nested` fields: its constructor also takes the nested
    configs' exposed fields by their own names (``TrainConfig(d_model=64)`` sets ``model.d_model``), a nested
    config may be given as a dict (a saved config), and each exposed field reads and writes as an attribute
    (``cfg.d_model``). So code and saved configs written before a field moved into a nested config still work."""
    own = {f.name for f in dataclasses.fields(cls)}
    table = {name: path for name, path in routes(cls).items() if name not in own}
    nested_fields = [f for f in dataclasses.fields(cls) if _is_nested(f)]
    init = cls.__init__

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # noqa: N807
        moved: dict[str, dict[str, Any]] = {}
        for name in [k for k in kwargs if k in table]:
            holder, inner = table[name]
            moved.setdefault(holder, {})[inner] = kwargs.pop(name)
        for f in nested_fields:
            value = kwargs.get(f.name, dataclasses.MISSING)
            if isinstance(value, dict):
                value = _nested_cls(cls, f)(**value)
            if f.name in moved:
                base = f.default_factory() if value is dataclasses.MISSING else value  # type: ignore[misc]
                value = dataclasses.replace(base, **moved[f.name])
            if value is not dataclasses.MISSING:
                kwargs[f.name] = value
        init(self, *args, **kwargs)

    __init__.__doc__ = init.__doc__
    cls.__init__ = __init__  # type: ignore[method-assign]
    for name, (holder, inner) in table.items():
        setattr(cls, name, property(
            lambda self, _n=inner, _h=holder: getattr(getattr(self, _h), _n),
            lambda self, value, _n=inner, _h=holder: setattr(getattr(self, _h), _n, value)))
    return cls


def flat_dict(config: Any) -> dict[str, Any]:
    """A config's fields as one flat ``{name: value}`` dict: its own, then each nested config's exposed ones
    (the layout configs were saved in before they nested)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if _is_nested(f):
            out.update({f.metadata["rename"].get(k, k): v for k, v in flat_dict(value).items() if _exposed(f, k)})
        else:
            out[f.name] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else \
                (type(value)(value) if isinstance(value, (list, dict)) else value)
    return out


def option_fields(cls: type, defaults: Any = None) -> list[tuple[type, dataclasses.Field, Any, bool]]:
    """``(owner class, field, default, needed)`` of every field of ``cls`` that is an option (has help text), a
    nested config's exposed fields included, in order; ``defaults``: an instance whose values are the defaults
    (a nested config's default), else the fields' own."""
    out = []
    for f in dataclasses.fields(cls):
        if _is_nested(f):
            sub_default = getattr(defaults, f.name) if defaults is not None else f.default_factory()  # type: ignore[misc]
            out += [(owner, _as_outer(f, g), default, needed)
                    for owner, g, default, needed in option_fields(_nested_cls(cls, f), sub_default)
                    if _exposed(f, g.name)]
            continue
        if not f.metadata.get("help"):
            continue
        needed = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and defaults is None
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = None if needed else (f.default if f.default is not dataclasses.MISSING
                                           else f.default_factory())  # type: ignore[misc]
        out.append((cls, f, default, needed))
    return out


def _as_outer(holder: dataclasses.Field, f: dataclasses.Field) -> dataclasses.Field:
    """A nested config's field as the outer config shows it: renamed, and with other metadata, where ``holder``
    (the :func:`nested` field) says so; else the field itself."""
    name, extra = holder.metadata["rename"].get(f.name, f.name), holder.metadata["options"].get(f.name, {})
    if name == f.name and not extra:
        return f
    default = {"default": f.default} if f.default is not dataclasses.MISSING else {"default_factory": f.default_factory}
    outer = dataclasses.field(**default, metadata={**f.metadata, **extra, "source": _source(f)})
    outer.name, outer.type = name, f.type
    return outer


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


class _Append(_Recorded, argparse._AppendAction):
    """One item per use; the first use replaces the default instead of adding to it."""

    def __call__(self, parser, namespace, values, option_string=None):  # noqa: ANN001
        if self.dest not in getattr(namespace, EXPLICIT, set()):
            setattr(namespace, self.dest, [])
        super().__call__(parser, namespace, values, option_string)


def explicit_fields(cls: type, args: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The fields of ``cls`` given on the command line, whatever their value (a flag equal to its default
    still counts, so it overrides a preset)."""
    given = getattr(args, EXPLICIT, set())
    return {f.name: _field_value(owner, _source(f), getattr(args, f.name))
            for owner, f, _, _ in option_fields(cls) if f.name in given and f.name not in skip}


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
    ``*`` (``+``: at least one, ``2``: exactly two), ``repeat`` makes a list an option given once per item
    (``--arm a --arm b``), ``positional`` makes it a positional argument."""
    groups: dict[str, Any] = {}
    table = routes(cls)
    for owner, f, default, needed in option_fields(cls):
        if f.name in skip:
            continue
        # a nested config's options (its own nested ones too) in one group, named after the outer field's class
        title = _nested_cls(cls, cls.__dataclass_fields__[table[f.name][0]]).__name__ if f.name in table \
            else cls.__name__
        if title not in groups:
            groups[title] = parser.add_argument_group(title)
        group = groups[title]
        flags = ["--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
        hint = typing.get_type_hints(owner)[_source(f)]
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
        if callable(kwargs.get("choices")):  # choices read from a registry when the parser is built
            kwargs["choices"] = list(kwargs["choices"]())
        origin = typing.get_origin(hint)
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if hint is bool or args == [bool]:  # bool | None: --flag / --no-flag, None when neither is given
            group.add_argument(*flags, action=_Bool, **kwargs)
            continue
        inner = _unwrap_optional(hint)  # list[X] | None: a list option whose default is None
        if typing.get_origin(inner) in (list, tuple):
            items = [a for a in typing.get_args(inner) if a is not Ellipsis]
            if f.metadata.get("repeat"):
                group.add_argument(*flags, type=items[0] if items else str, action=_Append, **kwargs)
                continue
            kwargs.setdefault("nargs", "*")
            group.add_argument(*flags, type=items[0] if items else str, action=_Store, **kwargs)
        elif origin is typing.Union or origin is types.UnionType or (args and origin is not None):
            group.add_argument(*flags, type=args[0], action=_Store, **kwargs)
        else:
            group.add_argument(*flags, type=hint, action=_Store, **kwargs)


def dataclass_from_args(cls: type, args: argparse.Namespace, **extra: Any) -> Any:
    """``cls`` from parsed options; a nested config's exposed fields go in by their own names (:func:`flat_fields`)."""
    names = [(cls, f) for f in dataclasses.fields(cls) if not _is_nested(f)]
    names += [(owner, f) for owner, f, _, _ in option_fields(cls) if owner is not cls]
    values = {f.name: _field_value(owner, _source(f), getattr(args, f.name))
              for owner, f in names if hasattr(args, f.name)}
    values.update(extra)
    return cls(**values)
