"""Config files (TOML, JSON, YAML) into the typed, validated dataclasses of each component.

``load_config_file`` parses a file into a dict; ``merge_overrides`` lays CLI flags over it;
``build_dataclass`` fills a (possibly nested) dataclass (every component's settings: TrainConfig,
AlgoConfig, SimParams, ClusterConfig), so the dataclass's ``__post_init__``
stays the one place a value is validated. Every error is a :class:`ConfigError` whose message
names the file and line, or the dotted key path (``learner.lr``), and says what would be valid.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import json
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config a person must fix; the message says where and how."""


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a ``.toml``, ``.json``, ``.yaml`` or ``.yml`` file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".json", ".yaml", ".yml"):
        raise ConfigError(f"{path}: unsupported config format {suffix!r}; use .toml, .json, .yaml or .yml")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc}") from exc
    if suffix == ".toml":
        values = _parse_toml(path, text)
    elif suffix == ".json":
        values = _parse_json(path, text)
    else:
        values = _parse_yaml(path, text)
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections, got {type(values).__name__}")
    _check_string_keys(values, path)
    return values


TOO_DEEP = "nested too deeply to be a config (sections hold values, lists and small tables)"


def _parse_toml(path: Path, text: str) -> Any:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # its message ends "(at line L, column C)"
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{path}: {TOO_DEEP}") from None


def _parse_json(path: Path, text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}:{exc.lineno}:{exc.colno}: invalid JSON: {exc.msg}") from exc
    except RecursionError:
        raise ConfigError(f"{path}: {TOO_DEEP}") from None


def _parse_yaml(path: Path, text: str) -> Any:
    try:
        import yaml  # optional: only YAML configs need PyYAML
    except ImportError:
        raise ConfigError(f"{path}: reading YAML needs PyYAML (pip install pyyaml); or use .toml") from None
    try:
        values = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: invalid YAML: {exc.problem or exc.context}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{path}: {TOO_DEEP}") from None
    return {} if values is None else values


def _check_string_keys(values: Any, path: Path, where: str = "") -> None:
    if isinstance(values, dict):
        for key, value in values.items():
            if not isinstance(key, str):
                raise ConfigError(f"{path}: key {key!r} in {where or 'the top level'} must be a string")
            _check_string_keys(value, path, _join(where, key))
    elif isinstance(values, list):
        for index, item in enumerate(values):
            _check_string_keys(item, path, f"{where}[{index}]")


def merge_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` on top (a new dict; neither input changes).

    None values are skipped (a CLI flag not given); nested mappings merge key by key; a dotted key
    ``"learner.lr"`` sets ``base["learner"]["lr"]``.
    """
    merged = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if value is None:
            continue
        *parents, leaf = key.split(".")
        target = merged
        for depth, part in enumerate(parents):
            child = target.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"override {key!r}: {'.'.join(parents[:depth + 1])} is not a section")
            target = child
        if isinstance(value, Mapping) and isinstance(target.get(leaf), dict):
            target[leaf] = merge_overrides(target[leaf], value)
        else:
            target[leaf] = copy.deepcopy(value)
    return merged


def build_dataclass(cls: type[T], values: Mapping[str, Any], where: str = "") -> T:
    """An instance of dataclass ``cls`` from ``values``, checked key by key.

    Unknown keys are rejected (listing the valid ones), missing required fields named, values
    coerced to the field types (int -> float, list -> tuple, str -> Path, nested dataclasses from
    mappings), and ``__post_init__`` errors re-raised with the path ``where`` prefixed.
    """
    if not dataclasses.is_dataclass(cls) or not isinstance(cls, type):
        raise TypeError(f"build_dataclass needs a dataclass type, got {cls!r}")
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping of fields, "
                          f"got {type(values).__name__}")
    init_fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - set(init_fields))
    if unknown:
        names = ", ".join(_join(where, key) for key in unknown)
        raise ConfigError(f"unknown config key(s) {names}; valid keys{' of ' + where if where else ''}: "
                          f"{', '.join(sorted(init_fields))}")
    missing = [name for name, f in init_fields.items() if name not in values and _is_required(f)]
    if missing:
        names = ", ".join(_join(where, name) for name in missing)
        raise ConfigError(f"missing required config key(s) {names}")
    try:
        hints = typing.get_type_hints(cls)
    except NameError:  # an annotation naming a type local to a function: coerce what we can
        hints = {f.name: f.type for f in dataclasses.fields(cls) if not isinstance(f.type, str)}
    kwargs = {name: _coerce(value, hints.get(name, Any), _join(where, name))
              for name, value in values.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _is_required(f: dataclasses.Field[Any]) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or hint is object:
        return value
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(value, args, where)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(repr(a) for a in args)}")
        return value
    if origin in (tuple, list, dict, Mapping):
        return _coerce_container(value, origin, args, where)
    if isinstance(hint, type):
        return _coerce_to_type(value, hint, where)
    return value  # a typing construct we do not model: let __post_init__ judge


def _coerce_union(value: Any, args: tuple[Any, ...], where: str) -> Any:
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in (a for a in args if a is not type(None)):
        try:
            return _coerce(value, arg, where)
        except ConfigError as exc:
            errors.append(str(exc))
    raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} fits none of {args}")


def _coerce_container(value: Any, origin: Any, args: tuple[Any, ...], where: str) -> Any:
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__} {value!r}")
        value_hint = args[1] if len(args) == 2 else Any
        return {key: _coerce(item, value_hint, f"{where}.{key}") for key, item in value.items()}
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_coerce(item, arg, f"{where}[{i}]") for i, (item, arg) in pairs)
    item_hint = args[0] if args else Any
    items = [_coerce(item, item_hint, f"{where}[{i}]") for i, item in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _coerce_to_type(value: Any, hint: type, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else build_dataclass(hint, value, where)
    if issubclass(hint, enum.Enum):
        for member in hint:
            if value == member.value or value == member.name or value is member:
                return member
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(repr(m.value) for m in hint)}")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, float) and value.is_integer():  # JSON has one number type
        return int(value)
    if issubclass(hint, Path) and isinstance(value, str):
        return Path(value)
    if hint is bool and not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {type(value).__name__} {value!r}")
    if isinstance(value, bool) and hint is not bool:
        raise ConfigError(f"{where}: expected {hint.__name__}, got a boolean {value!r}")
    if not isinstance(value, hint):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {type(value).__name__} {value!r}")
    return value
