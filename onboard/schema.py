"""One way to read every configuration file of the product: the service's TOML
(``onboard.config``), the calibration file (``onboard.calibration_file``) and the training
experiments (``toolchain.gps.run``).

A file is TOML parsed by ``tomllib``, then turned into the program's frozen dataclasses by
``msgspec.convert``: every value is checked against its field's type (an ``int`` where a count
is expected, no ``bool`` for a number, nested tables into nested dataclasses), a key that no
field has is refused by name, and the dataclass's own ``__post_init__`` checks the ranges and
the rules between fields. Every error is one ``ConfigError`` that names the file and the key
(``[section] key``). msgspec is used because it does exactly this typed conversion, with the path
of the bad value in its message, in one small compiled module with no dependencies of its own
(the onboard core stays light).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import typing
from typing import Annotated, Any, TypeVar

import msgspec

T = TypeVar("T")

# field types with their ranges, for the dataclasses read through ``convert``
Count = Annotated[int, msgspec.Meta(ge=1)]  # how many of something: at least one
NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file and the key."""


def _label(path: tuple[str, ...]) -> str:
    """``("limits", "rate_m_s")`` -> ``[limits] rate_m_s``; top-level keys as they are."""
    if not path:
        return ""
    if len(path) == 1:
        return path[0]
    return f"[{'.'.join(path[:-1])}] {path[-1]}"


def _dataclass_of(tp: Any) -> Any:
    """The dataclass a field's type is (or holds: ``X | None``, ``list[X]``, ``tuple[X, ...]``)."""
    if dataclasses.is_dataclass(tp):
        return tp
    for arg in typing.get_args(tp):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def check_keys(doc: Any, cls: Any, path: tuple[str, ...] = ()) -> None:
    """``ConfigError`` for a key of ``doc`` that ``cls`` (a dataclass) has no field for, in any
    nested table or array of tables."""
    if not isinstance(doc, dict):
        return
    hints = typing.get_type_hints(cls, include_extras=True)
    names = [f.name for f in dataclasses.fields(cls)]
    for key, value in doc.items():
        if key not in names:
            where = f" in [{'.'.join(path)}]" if path else ""
            raise ConfigError(f"unknown key {key!r}{where} (known: {', '.join(sorted(names))})")
        inner = _dataclass_of(hints[key])
        if inner is None:
            continue
        for item in value if isinstance(value, list) else [value]:
            check_keys(item, inner, (*path, key))


_AT = re.compile(r"^(.*?)(?: - at `\$(.*)`)?$", re.S)


def convert(doc: Any, cls: type[T], source: str = "") -> T:
    """``doc`` (a parsed TOML table) as ``cls``; ``ConfigError`` naming ``source`` and the key."""
    prefix = f"{source}: " if source else ""
    try:
        check_keys(doc, cls)
        return msgspec.convert(doc, cls, strict=True)
    except ConfigError as err:
        raise ConfigError(prefix + str(err)) from None
    except msgspec.ValidationError as err:
        m = _AT.match(str(err))
        msg, at = (m.group(1), m.group(2) or "") if m else (str(err), "")
        # "$.spool[3].radius_m" -> ("spool[3]", "radius_m")
        path = tuple(re.sub(r"\[(\d+)\]", r" \1", p) for p in at.split(".") if p)
        where = _label(path)
        msg = msg.replace("`object`", "a table").replace("`array`", "an array")
        if msg.startswith("Expected"):  # a type or constraint msgspec checked: name the key
            text = f"{where}: {msg[0].lower()}{msg[1:]}" if where else msg
        elif msg.startswith("[") or not path:  # a __post_init__ rule that names its key
            text = msg
        else:  # a __post_init__ rule of the table at ``path``
            text = f"[{'.'.join(path)}] {msg}"
        raise ConfigError(prefix + text) from None


def from_toml(text: str, cls: type[T], source: str = "") -> T:
    """TOML text as ``cls`` (``convert``); not valid TOML is a ``ConfigError`` too."""
    try:
        doc = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as err:
        raise ConfigError(f"{source + ': ' if source else ''}not valid TOML ({err})") from None
    return convert(doc, cls, source)
