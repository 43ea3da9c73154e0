"""The one strict round trip between a config dataclass and the dict or JSON on disk.

Every config md writes to a file (a run's config.json, its training and network configs, the
noise schedule, camera.json, a sampling config) is a frozen dataclass that derives from
:class:`StrictConfig`. Reading one back is exact: a key the class does not know, a key it
requires (a field without a default) that is missing, or a value of the wrong type is one
:class:`ConfigError` naming the file and the key. Fields with defaults may be missing, so a
file written before a field was added still loads. Range checks stay in each class's
``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Self

from mdcore.errors import FieldError, MdError


class ConfigError(MdError):
    """A config file or mapping that does not fit its class, named with the key."""


def _describe(hint: Any) -> str:
    """What a value of type ``hint`` looks like in JSON, for an error message."""
    origin = typing.get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        return f"a list of {len(args)} {_plural(args[0])}"
    if origin is list:
        return f"a list of {_plural(typing.get_args(hint)[0])}"
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return "an object"
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        return " or ".join("null" if a is type(None) else _describe(a) for a in options)
    if isinstance(hint, type) and issubclass(hint, StrictConfig):
        return f"an object ({hint.__name__})"
    return str(hint)


def _plural(hint: Any) -> str:
    return {int: "integers", float: "numbers", str: "strings", bool: "booleans"}.get(
        hint, _describe(hint)
    )


class _Mismatch(Exception):
    """A value that is not of its field's type (turned into a ConfigError with the key)."""


def _coerce(hint: Any, value: Any) -> Any:
    """``value`` as a field of type ``hint`` holds it (JSON lists become tuples, integers
    become floats where a float is wanted); raises :class:`_Mismatch` if it cannot be."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(option, value)
            except _Mismatch:
                continue
        raise _Mismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise _Mismatch
        args = typing.get_args(hint)
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            items = [_coerce(args[0] if args else Any, v) for v in value]
        elif len(args) != len(value):
            raise _Mismatch
        else:
            items = [_coerce(a, v) for a, v in zip(args, value, strict=True)]
        return tuple(items) if origin is tuple else items
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if isinstance(value, Mapping):
            return dict(value)
        raise _Mismatch
    if isinstance(hint, type) and issubclass(hint, StrictConfig):
        if isinstance(value, hint):
            return value
        if isinstance(value, Mapping):
            return hint.from_dict(value)
        raise _Mismatch
    return value


def _json_safe(value: Any) -> Any:
    if isinstance(value, StrictConfig):
        return value.to_dict()
    if isinstance(value, tuple | list):
        return [_json_safe(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


class StrictConfig:
    """Base of the frozen dataclasses md writes to disk: ``to_dict``/``from_dict`` and
    ``to_json``/``from_json``/``load``, strict about keys and types (see the module).

    :cvar KIND: what the config is called in errors ("run config", "camera file").
    :cvar DOCS: where its keys are documented, for the errors about keys and types ("" for
        none).
    """

    KIND: ClassVar[str] = "config"
    DOCS: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-safe values (tuples become lists), in field order."""
        return {f.name: _json_safe(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_json(self) -> str:
        """The fields as an indented JSON object, in field order, with a final newline."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, values: Any, where: str | Path | None = None) -> Self:
        """The config ``values`` describe.

        :param where: the file (or other source) the values came from, for errors.
        :raises ConfigError: not a mapping, an unknown or missing key, a value of the wrong
            type, and a value ``__post_init__`` refuses (a :class:`~mdcore.errors.FieldError`)
            when the values come from a file, ``where``.
        :raises FieldError: a value ``__post_init__`` refuses, for values given in code.
        """
        prefix = f"{where}: " if where is not None else ""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if not isinstance(values, Mapping):
            raise cls._key_error(
                f"{prefix}the {cls.KIND} must be an object with keys {', '.join(fields)}; "
                f"got {type(values).__name__}"
            )
        unknown = sorted(set(values) - set(fields), key=str)
        if unknown:
            raise cls._key_error(
                f"{prefix}unknown {cls.KIND} key(s) {', '.join(map(str, unknown))}; known: "
                f"{', '.join(fields)}"
            )
        required = [
            name
            for name, f in fields.items()
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ]
        missing = [name for name in required if name not in values]
        if missing:
            raise cls._key_error(
                f"{prefix}missing {', '.join(missing)}; the {cls.KIND} holds {', '.join(fields)}"
            )
        hints = typing.get_type_hints(cls)
        given = {}
        for key, value in values.items():
            try:
                given[key] = _coerce(hints[key], value)
            except _Mismatch:
                raise cls._key_error(
                    f"{prefix}{key} is {json.dumps(value)[:60]}, expected {_describe(hints[key])}"
                ) from None
        try:
            return cls(**given)
        except FieldError as exc:
            if where is None:
                raise
            raise ConfigError(f"{prefix}{exc}") from None

    @classmethod
    def _key_error(cls, message: str) -> ConfigError:
        return ConfigError(f"{message} ({cls.DOCS} lists the fields)" if cls.DOCS else message)

    @classmethod
    def from_json(cls, text: str, where: str | Path) -> Self:
        """The config in the JSON ``text`` of the file ``where``."""
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{where}: not JSON ({exc})") from None
        return cls.from_dict(values, where)

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """The config in the JSON file ``path``; an unreadable file is one ConfigError."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text file; the {cls.KIND} is JSON") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read it ({exc.strerror or exc})") from None
        return cls.from_json(text, path)
