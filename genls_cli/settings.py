"""Settings fields that carry their flag's help (no torch, no numpy: --help stays fast).

A library settings dataclass owns each default and the sentence that explains it; the typer
option of a command reads both from the field (commands/_common.py ``setting_option``), so a
default is written once and ``--help`` shows what the library does (docs/design.md, "Layers").
"""

from __future__ import annotations

from dataclasses import MISSING, Field, field, fields
from typing import Any


def setting(default: Any, help: str) -> Any:
    """A dataclass field with ``default`` and the help text of the flag that sets it."""
    return field(default=default, metadata={"help": help})


def setting_field(cls: type, name: str) -> Field:
    """The field ``name`` of the settings dataclass ``cls`` (KeyError when there is none)."""
    for f in fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no setting {name!r}")


def help_of(cls: type, name: str) -> str:
    return setting_field(cls, name).metadata["help"]


def default_of(cls: type, name: str) -> Any:
    f = setting_field(cls, name)
    return f.default_factory() if f.default is MISSING else f.default


def from_flags(cls: type, flags: dict[str, Any], **given: Any) -> Any:
    """``cls`` built from a command's flags: every entry of ``flags`` (the command's parameters,
    ``locals()``) named like one of the dataclass's fields, then ``given`` (flags converted or
    renamed on the way) over them."""
    names = {f.name for f in fields(cls) if f.init}
    return cls(**{**{k: v for k, v in flags.items() if k in names}, **given})
