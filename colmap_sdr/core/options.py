"""One idiom for every stage's options: typed keyword-only dataclasses, checked once.

Each stage has an ``@dataclass(kw_only=True)`` options class deriving from :class:`Options`; its
``__post_init__`` checks the values with the helpers below, so every message reads
``"<name>=<value> but expected <what>"``. :meth:`Options.from_dict` reads a nested dict (a parsed
TOML table): an unknown key is named with its full dotted path, a value of the wrong type is
refused before the dataclass sees it, and a fixed choice is a ``Literal`` of strings. Every integer
field is bounded by a C int, the type pycolmap's fields have (:data:`C_INT_MIN`, :data:`C_INT_MAX`),
so that a value pybind11 would refuse mid-run is refused when the options are built. Runtime objects
(clients, callbacks) are never options fields: they are keyword arguments of the function that
uses them, so options stay plain data that TOML, ``dataclasses.asdict`` and pickling handle.
The same checks serve a solver's keyword arguments, passed as a mapping (``{"delta": delta}``).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, Union

# The checks are re-exported: every options class imports them from here with the base.
from .checks import (  # noqa: F401
    check_bool,
    check_choice,
    check_number,
    check_path,
    check_positive,
    check_random_seed,
)

T = TypeVar("T", bound="Options")

# The range of a C int: pycolmap's integer options (iterations, features, overlaps, threads,
# seeds) are C ints, and pybind11 refuses anything outside it only when the value is set.
C_INT_MIN = -(2**31)
C_INT_MAX = 2**31 - 1


class Options:
    """Base of every options dataclass: construction from nested dicts and back.

    Every subclass checks, before its own ``__post_init__``, that its nested options fields hold
    options of the declared class (``MapperOptions(locations={...})`` fails at construction with
    a TypeError naming the field, not mid-run: a dict is what :meth:`from_dict` is for), and
    that each fixed-choice field, annotated ``Literal[...]``, holds one of its choices (the
    annotation is the one list of them), and that every integer field fits a C int (before
    the subclass's own checks, whose comparisons between fields would otherwise name the
    wrong one).
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self: Options) -> None:
            _check_nested(self)
            _check_choices(self)
            _check_integers(self)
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


def _check_integers(options: Options) -> None:
    for name in _integer_fields(type(options)):
        value = getattr(options, name)
        if isinstance(value, int) and not isinstance(value, bool) \
                and not C_INT_MIN <= value <= C_INT_MAX:
            raise ValueError(
                f"{name}={value!r} but expected an integer in [{C_INT_MIN}, {C_INT_MAX}], "
                "the range of the C int pycolmap takes")


_NESTED: dict[type, dict[str, type]] = {}
_CHOICES: dict[type, dict[str, tuple[tuple[Any, ...], bool]]] = {}
_INTEGERS: dict[type, tuple[str, ...]] = {}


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


def _integer_fields(cls: type) -> tuple[str, ...]:
    """The fields of ``cls`` annotated ``int`` or ``int | None`` (cached per class)."""
    if cls not in _INTEGERS:
        hints = typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}
        _INTEGERS[cls] = tuple(
            f.name for f in dataclasses.fields(cls)
            if hints.get(f.name) is int or (
                typing.get_origin(hints.get(f.name)) in (Union, types.UnionType)
                and int in typing.get_args(hints[f.name])))
    return _INTEGERS[cls]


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
    # Another options class is named by its class: its repr runs to hundreds of characters.
    given = f"{name} is a {type(value).__name__}" if isinstance(value, Options) \
        else f"{name}={value!r}"
    raise TypeError(f"{given} but expected {cls.__name__}, a dict of its fields, or None")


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
    _require_table(values, prefix)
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
    except ValueError as exc:
        # The dataclass's checks name a field ("name=value but ..."); inside a table the
        # message names it by its dotted path, as a configuration file spells it.
        text = str(exc)
        if prefix and text.partition("=")[0] in fields:
            raise ValueError(f"{prefix}{text}") from None
        raise


def _require_table(values: Any, prefix: str) -> None:
    if not isinstance(values, Mapping):
        raise ValueError(f"[{prefix.rstrip('.') or 'options'}] must be a table, got {values!r}")


def check_tables(cls: type, values: Mapping[str, Any], prefix: str = "") -> None:
    """Raise ValueError naming the first key of ``values`` that holds a value where ``cls`` has
    a table (a nested options field), at any depth; other keys are left to :func:`from_dict`.

    Run on each layer before layers are merged: merging replaces a table by a value, and a
    later layer's table would then replace the value, so the mistake would go unseen.
    """
    nested = _nested_fields(cls)
    for key, value in values.items():
        if key in nested:
            _require_table(value, f"{prefix}{key}.")
            check_tables(nested[key], value, f"{prefix}{key}.")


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
