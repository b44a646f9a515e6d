"""Configs in and out: config files (``get_config()``), ``--set key=value`` strings, JSON.

An experiment is a Python file with ``get_config() -> Config`` (big_vision style). The shipped
ones live in ``hrjax/configs/`` (``configs/`` at the repository root points there) and can be
named without a path: ``load_config("paper_table3b_augmentation")``. Values are overridden with
``key=value`` strings (``--set loss.geometry_weight=0.2``), parsed by the field's type.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import typing
from collections.abc import Iterable
from pathlib import Path

from hrjax.config.schema import Config, validate
from hrjax.errors import HrjaxError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def _field_types(cls) -> dict[str, typing.Any]:
    return typing.get_type_hints(cls)


def _parse(text: str, annotation, key: str):
    """Parses a command-line string into the type of a config field."""
    origin = typing.get_origin(annotation)
    try:
        if annotation is bool:
            lowered = text.strip().lower()
            if lowered in ("1", "true", "yes", "on"):
                return True
            if lowered in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if annotation is int:
            return int(text)
        if annotation is float:
            return float(text)
        if annotation is str:
            return text
        if origin is tuple:
            args = typing.get_args(annotation)
            stripped = text.strip().strip("()[]")
            items = [item.strip() for item in stripped.split(",") if item.strip()]
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_parse(item, args[0], key) for item in items)
            if len(items) != len(args):
                raise ValueError(f"expected {len(args)} comma-separated values")
            return tuple(_parse(item, arg, key) for item, arg in zip(items, args))
    except ValueError as err:
        raise HrjaxError(f"--set {key}={text}: cannot read as {_type_name(annotation)} ({err})") from None
    raise HrjaxError(f"--set {key}: unsupported field type {annotation}")


def _type_name(annotation) -> str:
    return getattr(annotation, "__name__", str(annotation))


def apply_overrides(config: Config, overrides: Iterable[str]) -> Config:
    """Applies ``section.field=value`` strings; an unknown key is an error."""
    for item in overrides:
        if "=" not in item:
            raise HrjaxError(f"--set {item!r}: expected key=value, e.g. loss.geometry_weight=0.2")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        sections = _field_types(Config)
        if len(parts) == 1 and parts[0] in ("name", "description"):
            config = dataclasses.replace(config, **{parts[0]: text})
            continue
        if len(parts) != 2 or parts[0] not in sections or not dataclasses.is_dataclass(sections[parts[0]]):
            raise HrjaxError(f"--set {key}: unknown config key (sections: {', '.join(_section_names())})")
        section_name, field_name = parts
        section = getattr(config, section_name)
        fields = _field_types(type(section))
        if field_name not in fields:
            raise HrjaxError(
                f"--set {key}: unknown config key; {section_name} has {', '.join(sorted(fields))}"
            )
        value = _parse(text, fields[field_name], key)
        config = dataclasses.replace(
            config, **{section_name: dataclasses.replace(section, **{field_name: value})}
        )
    return validate(config)


def _section_names() -> list[str]:
    return [name for name, t in _field_types(Config).items() if dataclasses.is_dataclass(t)]


def available_configs() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.name.startswith("_"))


def _resolve(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".py" or len(path.parts) > 1:
        if not path.exists():
            raise HrjaxError(f"config file {path} does not exist")
        return path
    shipped = CONFIG_DIR / f"{name_or_path}.py"
    if not shipped.exists():
        raise HrjaxError(
            f"unknown config {name_or_path!r}; shipped configs: {', '.join(available_configs())}"
        )
    return shipped


def load_config(name_or_path: str, overrides: Iterable[str] = ()) -> Config:
    """Loads ``get_config()`` from a config file (or a shipped config by name) and applies overrides."""
    path = _resolve(name_or_path)
    spec = importlib.util.spec_from_file_location(f"hrjax_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # a user's config file: report where it broke
        raise HrjaxError(f"config file {path}: {type(err).__name__}: {err}") from err
    if not hasattr(module, "get_config"):
        raise HrjaxError(f"config file {path} defines no get_config()")
    try:
        config = module.get_config()
    except HrjaxError:
        raise
    except Exception as err:  # a user's get_config(): report where it broke
        raise HrjaxError(f"config file {path}: get_config() raised {type(err).__name__}: {err}") from err
    if not isinstance(config, Config):
        raise HrjaxError(f"config file {path}: get_config() returned {type(config).__name__}, not Config")
    return apply_overrides(validate(config), overrides)


def to_dict(config: Config) -> dict:
    return dataclasses.asdict(config)


def from_dict(data: dict) -> Config:
    """Inverse of ``to_dict`` (e.g. the config.json of a work directory); unknown keys are errors."""
    sections = {}
    hints = _field_types(Config)
    for key, value in data.items():
        if key not in hints:
            raise HrjaxError(f"config: unknown key {key!r}")
        cls = hints[key]
        if dataclasses.is_dataclass(cls):
            fields = _field_types(cls)
            unknown = set(value) - set(fields)
            if unknown:
                raise HrjaxError(f"config: unknown keys in {key}: {', '.join(sorted(unknown))}")
            sections[key] = cls(
                **{k: tuple(v) if typing.get_origin(fields[k]) is tuple else v for k, v in value.items()}
            )
        else:
            sections[key] = value
    return validate(Config(**sections))


def dumps(config: Config) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)
