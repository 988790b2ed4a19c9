"""One way to build the option dataclasses from user dicts (CLI, JSON, keyword options)."""

from __future__ import annotations

from dataclasses import fields


def config_from_dict(cls, options: dict, what: str):
    """``cls(**options)``, with an error naming unknown options and listing the valid ones."""
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise ValueError(f"Unknown {what} option(s) {unknown}; valid options: {sorted(valid)}.")
    return cls(**options)
