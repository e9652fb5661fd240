"""Typed options: mappings (YAML sections) turned into frozen dataclasses.

Keys must equal field names; unknown keys and values of the wrong type raise
:class:`vio.errors.ConfigError` naming the key (``where.key: expected ...``). Used by every options
dataclass of the project (``vio.config`` sections, ``TrackerConfig``, ``EstimatorConfig``, ``AidingConfig``).
"""

from __future__ import annotations

import types
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from vio.errors import ConfigError

T = TypeVar("T")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a YAML value to the annotated type ``tp``; raise ConfigError naming ``where``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: expected one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        conv = [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)] if args else list(value)
        return tuple(conv) if origin is tuple else conv
    if is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return options_from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def options_from_dict(cls: type[T], data: dict[str, Any] | None, where: str) -> T:
    """``cls(**data)`` after checking every key and converting every value to its annotated type."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    moved = getattr(cls, "MOVED", {})
    renamed = [k for k in unknown if k in moved]
    if renamed:
        section = where.split(": ")[-1]
        raise ConfigError(f"{where}: " + "; ".join(f"key '{k}' is now '{section}.{moved[k]}'" for k in renamed)
                          + f" (nested sections: {section}: {{{moved[renamed[0]].split('.')[0]}: {{...}}}})")
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; "
                          f"known keys: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


class Options:
    """Mixin for frozen options dataclasses: ``from_dict``, ``from_yaml``, ``to_dict``.

    ``SECTION`` names the options in error messages; ``validate()`` (if defined) runs after building.
    """

    SECTION = "options"

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any] | None, source: str | None = None) -> T:
        """Build from a mapping (a YAML section): unknown keys and wrong types raise ConfigError."""
        obj = options_from_dict(cls, data, source or cls.SECTION)
        validate = getattr(obj, "validate", None)
        if validate is not None:
            validate()
        return obj

    @classmethod
    def from_yaml(cls: type[T], path: str | Path) -> T:
        import yaml

        from vio.errors import InputError

        try:
            data = yaml.safe_load(Path(path).read_text())
        except FileNotFoundError:
            raise InputError("file not found", file=path) from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: malformed YAML ({getattr(e, 'problem', e)})") from None
        return cls.from_dict(data or {}, str(path))

    def to_dict(self) -> dict[str, Any]:
        """The options as plain data (nested sections as mappings, tuples as lists): YAML- and JSON-ready."""
        return as_plain_dict(self)


def as_plain_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a mapping of plain values (nested dataclasses as mappings, tuples as lists)."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if is_dataclass(v):
            v = as_plain_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def merge_changes(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` merged in: nested mappings merge key by key, and a dotted key
    ``"zupt.enabled"`` stands for ``{"zupt": {"enabled": ...}}``."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for key, value in changes.items():
        head, _, rest = str(key).partition(".")
        if rest:
            value = {rest: value}
        if isinstance(value, dict) and isinstance(out.get(head), dict):
            out[head] = merge_changes(out[head], value)
        else:
            out[head] = value
    return out
