"""Config loading: YAML file -> env overrides -> frozen dataclasses, validated once.

The file is one mapping with a section per service. Defaults live only in the
dataclasses; the file overrides them; `VLPSA__SECTION__FIELD=value` environment
variables (and `--set section.field=value` on the CLI) override the file, the
value parsed as YAML. Every error names the file, the field path and the value.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from vlpsa.errors import ConfigError

ENV_PREFIX = "VLPSA__"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, path: str) -> Any:
    """Converts a YAML value to the annotated type `tp`, or raises ConfigError at `path`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, path)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: {value!r} matches none of {tp}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{path}: expected one of {typing.get_args(tp)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin in (dict, Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, str):  # StrEnum
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{path}: expected one of {[m.value for m in tp]}, got {value!r}") from None
    raise ConfigError(f"{path}: unsupported config type {_type_name(tp)}")


def build[T](cls: type[T], data: Any, path: str = "") -> T:
    """Builds dataclass `cls` from a mapping, rejecting unknown keys."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or cls.__name__}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(f"{where}: unknown field (known: {', '.join(sorted(fields))})")
    kwargs = {
        name: _convert(value, hints[name], f"{path}.{name}" if path else name) for name, value in data.items()
    }
    try:
        return cls(**kwargs)
    except ConfigError as err:
        msg = str(err)
        if not path:
            raise
        field_name = msg.split(":", 1)[0]
        raise ConfigError(f"{path}.{msg}" if field_name in fields else f"{path}: {msg}") from None
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{path or cls.__name__}: {err}") from None


def _set_path(tree: dict[str, Any], dotted: str, raw: str, origin: str) -> None:
    parts = [p for p in dotted.split(".") if p]
    if not parts:
        raise ConfigError(f"{origin}: empty field path")
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{origin}: {dotted}: {part} is not a section")
        node = child
    try:
        node[parts[-1]] = yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(f"{origin}: {dotted}: value {raw!r} is not valid YAML ({err})") from None


def read_tree(
    path: str | Path | None, overrides: list[str] | None = None, env: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """Reads the YAML file and applies env and `section.field=value` overrides."""
    tree: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise ConfigError(f"{path}: cannot read config file ({err.strerror})") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: not valid YAML ({err})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of sections, got {type(loaded).__name__}")
        tree = loaded or {}
    env = os.environ if env is None else env
    for name in sorted(env):
        if name.startswith(ENV_PREFIX):
            dotted = name[len(ENV_PREFIX) :].lower().replace("__", ".")
            _set_path(tree, dotted, env[name], f"environment {name}")
    for item in overrides or []:
        dotted, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected section.field=value")
        _set_path(tree, dotted, raw, f"--set {item}")
    return tree


def load_config[T](
    cls: type[T],
    path: str | Path | None,
    overrides: list[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> T:
    """Loads `cls` (the stack config) from a file plus overrides; errors name the file and field."""
    tree = read_tree(path, overrides, env)
    try:
        return build(cls, tree)
    except ConfigError as err:
        raise ConfigError(f"{path or '<defaults>'}: {err}") from None


def to_dict(config: Any) -> Any:
    """A JSON-friendly dict of a config dataclass (for admin queries and summaries)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, tuple | list):
        return [to_dict(v) for v in config]
    if isinstance(config, dict):
        return {k: to_dict(v) for k, v in config.items()}
    if hasattr(config, "tolist"):
        return config.tolist()
    return config
