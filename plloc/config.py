"""Option dataclasses: one source of truth for the library's and the CLI's defaults.

Every stage's options are a frozen dataclass whose fields are declared with ``option``
(default, help text, optional choices) and validated in ``__post_init__``.
``config_from_dict`` builds one from a user dict with an error listing the valid names;
``add_arguments`` / ``from_arguments`` expose the same fields, defaults and help as
command-line flags, so the CLI never types a default twice.
"""

from __future__ import annotations

import argparse
import functools
import numbers
import types
import typing
from dataclasses import MISSING, field, fields

import numpy as np


def option(default, help: str, choices=None, flag: str | None = None, cli: bool = True):
    """A dataclass field with its CLI help (``choices``: allowed values; ``flag``: the
    CLI name when it is not ``--field-name``; ``cli=False``: library only)."""
    meta = {"help": help, "choices": choices, "flag": flag, "cli": cli}
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def config_from_dict(cls, options: dict, what: str):
    """``cls(**options)``, with an error naming unknown options and listing the valid ones."""
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise ValueError(f"Unknown {what} option(s) {unknown}; valid options: {sorted(valid)}.")
    for name, tp in _scalar_fields(cls):
        if name in options:
            _check_scalar_type(options[name], tp, f"{what} option {name!r}")
    return cls(**options)


def _check_scalar_type(value, tp, name: str) -> None:
    """Refuse a value of the wrong kind for a bool / int / float / str option (e.g. the string
    "false" for a flag, which Python would read as true); other types are not checked here."""
    base = _base_type(tp)
    if base is None:
        return
    if value is None and type(None) in typing.get_args(tp):  # an optional option left unset
        return
    is_bool = isinstance(value, (bool, np.bool_))  # numpy's too
    ok = {
        bool: is_bool,
        int: isinstance(value, numbers.Integral) and not is_bool,
        float: isinstance(value, numbers.Real) and not is_bool,
        str: isinstance(value, str),
    }[base]
    if not ok:
        kind = {
            bool: "a bool (true / false in JSON, unquoted)",
            int: "an integer",
            float: "a number",
            str: "a string",
        }
        raise ValueError(f"{name} must be {kind[base]}, got {value!r}.")


@functools.cache
def _scalar_fields(cls) -> tuple[tuple[str, object], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in fields(cls) if _base_type(hints[f.name]) is not None)


def check_types(config) -> None:
    """Refuse a bool / int / float / str field of the wrong kind, with a message naming it
    (call first in ``__post_init__``: a dataclass built directly, not from a dict, is checked
    too; without it a string for a number fails later with a bare TypeError)."""
    for name, tp in _scalar_fields(type(config)):
        _check_scalar_type(getattr(config, name), tp, f"{type(config).__name__} option {name!r}")


def check_choice(value, choices, name: str) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}.")


def check_range(value, name: str, low=None, high=None, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    nan = isinstance(value, numbers.Real) and value != value
    if value is None or nan or (low is not None and value < low) or (high is not None and value > high):
        bounds = " and ".join(
            s for s in (f">= {low}" if low is not None else "", f"<= {high}" if high is not None else "") if s
        )
        raise ValueError(f"{name} must be {bounds}{' (or None)' if allow_none else ''}, got {value!r}.")


# The network's working resolution. Default: images up to 1600 px on their long side are seen at
# full size, larger ones (phones, DSLRs) resized to 1600 px (the peers resize to 1024-1600 px):
# a 4032 x 3024 photo then extracts within the 3 GB of the README's bar. 8192 px is the most
# any option may ask for (the dense maps of 8192 x 6144 px alone take tens of GB).
DEFAULT_MAX_SIDE = 1600
MAX_WORKING_SIDE = 8192


def check_working_side(value, name: str, allow_none: bool = False) -> None:
    """Refuse a working size (``resize`` / ``max_side``) no machine can run, before any
    allocation, naming its flag."""
    check_range(value, name, 8, allow_none=allow_none)
    if value is not None and value > MAX_WORKING_SIDE:
        raise ValueError(
            f"{name} {value} (--{name.replace('_', '-')}) is more than the {MAX_WORKING_SIDE} px plloc "
            f"allows: the network's maps at that size would not fit in memory. Use at most "
            f"{MAX_WORKING_SIDE} (default: {DEFAULT_MAX_SIDE} px on the long side)."
        )


def _base_type(tp):
    """int for ``int | None`` etc.; None when the type is not a scalar flag type."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 and args[0] in (int, float, str, bool) else None
    return tp if tp in (int, float, str, bool) else None


def add_arguments(parser: argparse.ArgumentParser, cls, exclude: tuple[str, ...] = (), title: str = ""):
    """Add a flag per CLI field of ``cls`` (default and help from the dataclass)."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(title) if title else parser
    for f in fields(cls):
        meta = f.metadata
        if not meta.get("cli", False) or f.name in exclude:
            continue
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        base = _base_type(hints[f.name])
        if base is None:
            continue
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        if base is bool:
            if default:
                # the help says what the option does when on; this flag turns it off
                help_ = f"turns off (on by default): {meta['help']}"
                group.add_argument("--no-" + flag[2:], dest=f.name, action="store_false", help=help_)
            else:
                group.add_argument(flag, dest=f.name, action="store_true", help=meta["help"])
            continue
        group.add_argument(
            flag, dest=f.name, type=base, default=default, choices=meta.get("choices"), help=meta["help"]
        )


def from_arguments(cls, args: argparse.Namespace, **overrides):
    """Build ``cls`` from parsed flags (fields without a flag keep their defaults)."""
    values = {f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)}
    values.update(overrides)
    return cls(**values)
