"""One idiom for every stage's options: typed keyword-only dataclasses, checked once.

Each stage has an ``@dataclass(kw_only=True)`` options class deriving from :class:`Options`; its
``__post_init__`` checks the values with the helpers below, so every message reads
``"<name>=<value> but expected <what>"``. :meth:`Options.from_dict` reads a nested dict (a parsed
TOML table): an unknown key is named with its full dotted path, a value of the wrong type is
refused before the dataclass sees it, and a fixed choice is a ``Literal`` of strings. Runtime objects
(clients, callbacks) are never options fields: they are keyword arguments of the function that
uses them, so options stay plain data that TOML, ``dataclasses.asdict`` and pickling handle.
The same checks serve a solver's keyword arguments, passed as a mapping (``{"delta": delta}``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, Literal, TypeVar, Union

T = TypeVar("T", bound="Options")


class Options:
    """Base of every options dataclass: construction from nested dicts and back.

    Every subclass checks, before its own ``__post_init__``, that its nested options fields hold
    options of the declared class (``MapperOptions(locations={...})`` fails at construction with
    a TypeError naming the field, not mid-run: a dict is what :meth:`from_dict` is for), and
    that each fixed-choice field, annotated ``Literal[...]``, holds one of its choices (the
    annotation is the one list of them).
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self: Options) -> None:
            _check_nested(self)
            _check_choices(self)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__  # type: ignore[attr-defined]

    @classmethod
    def from_dict(cls: type[T], values: Mapping[str, Any]) -> T:
        """Options from a nested dict (a parsed TOML file); unknown keys raise ValueError.

        Tables are named like the fields.
        """
        return from_dict(cls, values)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only: nested dicts, lists, strings and numbers."""
        return _plain(dataclasses.asdict(self))  # type: ignore[call-overload]


def _check_nested(options: Options) -> None:
    cls = type(options)
    if not dataclasses.is_dataclass(cls):
        return
    for name, hint in _nested_fields(cls).items():
        value = getattr(options, name)
        if not isinstance(value, hint):
            raise TypeError(
                f"{cls.__name__}.{name}={value!r} but expected a {hint.__name__}; build nested "
                f"options from a dict with {cls.__name__}.from_dict"
            )


def _check_choices(options: Options) -> None:
    for name, (choices, optional) in _choice_fields(type(options)).items():
        value = getattr(options, name)
        if not (value is None and optional):
            check_choice(options, name, choices)


_NESTED: dict[type, dict[str, type]] = {}
_CHOICES: dict[type, dict[str, tuple[tuple[Any, ...], bool]]] = {}


def choices(hint: Any) -> tuple[Any, ...]:
    """The values of a ``Literal[...]`` type (or of ``Literal[...] | None``), in order."""
    if typing.get_origin(hint) in (Union, types.UnionType):
        return tuple(value for arg in typing.get_args(hint) for value in choices(arg))
    return typing.get_args(hint) if typing.get_origin(hint) is Literal else ()


def _choice_fields(cls: type) -> dict[str, tuple[tuple[Any, ...], bool]]:
    """The fixed-choice fields of ``cls``: name -> (choices, None allowed), cached per class."""
    if cls not in _CHOICES:
        hints = typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}
        _CHOICES[cls] = {
            f.name: (choices(hints[f.name]), type(None) in typing.get_args(hints[f.name]))
            for f in dataclasses.fields(cls) if choices(hints.get(f.name))}
    return _CHOICES[cls]


def _nested_fields(cls: type) -> dict[str, type]:
    """The fields of ``cls`` whose type is itself an options dataclass (cached per class)."""
    if cls not in _NESTED:
        hints = typing.get_type_hints(cls)
        _NESTED[cls] = {f.name: hints[f.name] for f in dataclasses.fields(cls)
                        if dataclasses.is_dataclass(hints.get(f.name))}
    return _NESTED[cls]


def coerce_options(value: Any, cls: type[T], name: str = "options") -> T:
    """``value`` as options of ``cls``: None gives the defaults, a mapping goes through
    :func:`from_dict`, an instance is kept; anything else is a TypeError naming ``name``."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        return from_dict(cls, value)
    raise TypeError(f"{name}={value!r} but expected {cls.__name__}, a dict of its fields, or None")


def check_random_seed(random_seed: int) -> None:
    """Raise ValueError unless ``random_seed`` is -1 (unseeded, COLMAP's default) or a seed in
    [0, 2**31)."""
    check_number({"random_seed": random_seed}, "random_seed", low=-1, high=2**31 - 1,
                 integer=True)


def check_path(value: Any, name: str) -> None:
    """Raise TypeError unless ``value`` is a path (str or os.PathLike)."""
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{name}={value!r} but expected a path (str or pathlib.Path)")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def from_dict(cls: type[T], values: Mapping[str, Any], prefix: str = "") -> T:
    """Build the dataclass ``cls`` from a nested mapping, checking keys and types.

    Parameters
    ----------
    cls : type
        An options dataclass.
    values : mapping
        Field names to values; dataclass fields take nested mappings.
    prefix : str
        Dotted path of ``values`` inside the whole configuration, for the messages.

    Raises
    ------
    ValueError
        ``values`` is not a table, holds a key that is no field (named with its dotted path),
        a value of the wrong type, or one that the dataclass's own checks refuse.
    """
    if not isinstance(values, Mapping):
        raise ValueError(f"[{prefix.rstrip('.') or 'options'}] must be a table, got {values!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(values) - fields)
    moved = getattr(cls, "MOVED", {})
    for key in unknown:
        if key in moved:
            table, _, name = moved[key].rpartition(".")
            raise ValueError(f"option {prefix}{key} is now {prefix}{moved[key]} (key {name} of "
                             f"the table [{prefix}{table}] in a configuration file)")
    if unknown:
        raise ValueError(f"unknown option {prefix}{unknown[0]}; expected one of {sorted(fields)}")
    kwargs = {key: _convert(hints[key], value, f"{prefix}{key}") for key, value in values.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"options [{prefix.rstrip('.') or cls.__name__}]: {exc}") from None


class _Mismatch(Exception):
    """A value does not fit a type hint (internal to :func:`_convert`)."""


def _convert(hint: Any, value: Any, key: str) -> Any:
    try:
        return _fit(hint, value, key)
    except _Mismatch:
        raise ValueError(f"{key}={value!r} but expected {_describe(hint)}") from None


def _fit(hint: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _fit(arg, value, key)
            except _Mismatch:
                continue
        raise _Mismatch
    if origin is Literal:
        if value in typing.get_args(hint) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        return from_dict(hint, value, f"{key}.")  # type: ignore[arg-type]
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if hint is dict or origin in (dict, Mapping):
        if isinstance(value, Mapping):
            return dict(value)
        raise _Mismatch
    if origin in (list, tuple) or hint in (list, tuple):
        if isinstance(value, (list, tuple)):
            return (tuple if (origin or hint) is tuple else list)(value)
        raise _Mismatch
    return value


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint))
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "none"
    if dataclasses.is_dataclass(hint):
        return "a table"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             dict: "a table"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


# ------------------------------------------------------------------------------------------
# value checks for __post_init__, one wording for every stage


def check_number(
    options: object,
    *names: str,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    optional: bool = False,
) -> None:
    """Raise ValueError naming the first field of ``options`` outside the given range.

    Parameters
    ----------
    options : object or mapping
        The options instance, or a mapping of a function's keyword arguments to their values.
    *names : str
        Fields to check.
    low, high : float, optional
        Bounds, closed unless ``low_open`` / ``high_open``.
    integer : bool
        The value must be an integer (not a bool).
    optional : bool
        None is accepted.
    """
    for name in names:
        value = _value(options, name)
        if value is None and optional:
            continue
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok and integer:
            ok = float(value).is_integer() if isinstance(value, float) else True
        ok = ok and math.isfinite(value)
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value < high if high_open else value <= high
        if not ok:
            raise ValueError(f"{name}={value!r} but expected {_range_text(low, high, low_open, high_open, integer, optional)}")


def check_positive(options: object, *names: str, integer: bool = False) -> None:
    """Raise ValueError naming the first field of ``options`` that is not a positive number."""
    for name in names:
        value = _value(options, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value <= 0 or (integer and float(value) != int(value)):
            kind = "a positive integer" if integer else "a positive number"
            raise ValueError(f"{name}={value!r} but expected {kind}")


def check_choice(options: object, name: str, choices: Iterable[Any]) -> None:
    """Raise ValueError when the field ``name`` is not one of ``choices``."""
    choices = tuple(choices)
    value = _value(options, name)
    if isinstance(value, bool) or value not in choices:
        raise ValueError(f"{name}={value!r} but expected one of {', '.join(repr(c) for c in choices)}")


def check_bool(options: object, *names: str) -> None:
    """Raise ValueError naming the first field that is not True or False."""
    for name in names:
        value = _value(options, name)
        if not isinstance(value, bool):
            raise ValueError(f"{name}={value!r} but expected true or false")


def _value(options: object, name: str) -> Any:
    return options[name] if isinstance(options, Mapping) else getattr(options, name)


def _range_text(low, high, low_open, high_open, integer, optional) -> str:
    kind = "an integer" if integer else "a number"
    if low is not None and high is not None:
        text = f"{kind} in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        text = f"{kind} {'>' if low_open else '>='} {low:g}"
    elif high is not None:
        text = f"{kind} {'<' if high_open else '<='} {high:g}"
    else:
        text = f"a finite {'integer' if integer else 'number'}"
    return f"None or {text}" if optional else text
