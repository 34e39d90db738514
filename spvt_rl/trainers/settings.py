"""Typed trainer settings from plain config values, by one rule for every settings class.

`settings_from(SACRCBFSettings, values)` fills a settings dataclass from a mapping of the config
sections that configure it (`section_values(cfg-as-dict, "train", "loss", "trainer")`: later
sections win, nested mappings flatten to `outer_inner`, so `trainer.cbf.gamma` is the field
`cbf_gamma`). Each field's value is checked against its annotation (a list becomes the tuple a
`tuple[int, ...]` field wants; an int is a float where a float is wanted; anything else of the
wrong type is an error naming the field), a field that has no value takes its default, and a
field without a default and without a value is an error. Range checks live in each class's
`__post_init__`, so a settings object built in code is checked like one built from config.

The entry points validate the whole config against `spvt_rl/schema.py` once; this module only
turns the validated values into the objects that the trainers take, so no trainer reads a
config.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def section_values(config: Mapping[str, Any], *sections: str) -> dict[str, Any]:
    """The flat values of `sections` of a plain config mapping, later sections winning."""
    values: dict[str, Any] = {}
    for name in sections:
        section = config.get(name)
        if section is None:
            continue
        if not isinstance(section, Mapping):
            raise TypeError(f"config section {name!r} must be a mapping, got {type(section)}")
        values.update(flatten(section))
    return values


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"cbf": {"gamma": 1}} -> {"cbf_gamma": 1} (the settings' field names)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}_"))
        else:
            out[name] = value
    return out


def settings_from(cls: type[T], values: Mapping[str, Any], **given: Any) -> T:
    """An instance of the settings dataclass `cls` from `values` (and `given`, which win)."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        value = given[f.name] if f.name in given else values.get(f.name)
        has_default = (
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        )
        if value is None and not _allows_none(hints[f.name]):
            if has_default:
                continue
            raise ValueError(f"{cls.__name__} needs a value for {f.name!r}")
        kwargs[f.name] = _typed(value, hints[f.name], f"{cls.__name__}.{f.name}")
    return cls(**kwargs)


def _allows_none(hint: Any) -> bool:
    return hint is Any or type(None) in typing.get_args(hint)


def _typed(value: Any, hint: Any, where: str) -> Any:
    """`value` as the type `hint` names (the few types settings use), else a TypeError."""
    if hint is Any or value is None:
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _typed(value, inner[0], where) if len(inner) == 1 else value
    if origin is tuple:
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise TypeError(f"{where} must be a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(_typed(v, item, where) for v in value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if origin is None and isinstance(hint, type) and not isinstance(value, hint):
        raise TypeError(f"{where} must be {hint.__name__}, got {value!r}")
    if hint is int and isinstance(value, bool):
        raise TypeError(f"{where} must be int, got {value!r}")
    return value
