"""The value checks of every options class's ``__post_init__`` and of the public functions'
arguments, one wording for every stage: ``"<name>=<value> but expected <what>"``.

Each takes the options instance, or a mapping of a function's keyword arguments to their values
(``check_number({"delta": delta}, "delta", low=0)``). :mod:`colmap_sdr.core.options`
re-exports them beside the :class:`~colmap_sdr.core.options.Options` base.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from typing import Any


def check_random_seed(random_seed: int) -> None:
    """Raise ValueError unless ``random_seed`` is -1 (unseeded, COLMAP's default) or a seed in
    [0, 2**31)."""
    check_number({"random_seed": random_seed}, "random_seed", low=-1, high=2**31 - 1,
                 integer=True)


def check_path(value: Any, name: str) -> None:
    """Raise TypeError unless ``value`` is a path (str or os.PathLike), ValueError when it is
    empty (which the file system would read as the current folder)."""
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{name}={value!r} but expected a path (str or pathlib.Path)")
    if not os.fspath(value).strip():
        raise ValueError(f"{name}={os.fspath(value)!r} is empty but expected a path")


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
        The value must be an integer (not a bool). An options field must also fit a C int,
        which :class:`~colmap_sdr.core.options.Options` checks for every integer field.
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
        # An int is finite; math.isfinite overflows on one beyond a float (TOML allows them).
        ok = ok and (isinstance(value, int) or math.isfinite(value))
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
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not (isinstance(value, int) or math.isfinite(value)) or value <= 0 or (integer and isinstance(value, float) and not value.is_integer()):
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


def _bound_text(bound: float) -> str:
    """A bound as written: an integer in full (2147483647, not 2.14748e+09)."""
    if float(bound).is_integer() and abs(bound) < 2**53:
        return str(int(bound))
    return f"{bound:g}"


def _range_text(low, high, low_open, high_open, integer, optional) -> str:
    kind = "an integer" if integer else "a number"
    lo, hi = (None if b is None else _bound_text(b) for b in (low, high))
    if low is not None and high is not None:
        text = f"{kind} in {'(' if low_open else '['}{lo}, {hi}{')' if high_open else ']'}"
    elif low is not None:
        text = f"{kind} {'>' if low_open else '>='} {lo}"
    elif high is not None:
        text = f"{kind} {'<' if high_open else '<='} {hi}"
    else:
        text = f"a finite {'integer' if integer else 'number'}"
    return f"None or {text}" if optional else text
