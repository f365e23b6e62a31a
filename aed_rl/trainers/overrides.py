"""Typed configs from TOML files plus ``key=value`` command-line overrides.

Experiment configs are (nested) frozen dataclasses validated on construction;
a config file (the shipped ones: ``aed_rl/configs/``) is TOML whose tables mirror the
dataclass nesting, and ``section.field=value`` overrides go on top:

    aed-rl train --config mt10_cpu optim.lr=3e-4 steps=2000

Values are parsed as TOML literals (``3e-4``, ``true``, ``"pick-place"``,
``["reach", "push"]``); a bare word that is not a TOML literal is taken as a
string, so ``tasks=["reach"]`` and ``preset=cpu`` both work. Every value is
coerced to the field's declared type, and an unknown key is an error that lists
the valid ones. ``profile=NAME`` merges a shipped profile (``aed_rl/configs/profiles/NAME.toml``, e.g.
``reference``) at its place among the overrides: the ones after it win.
"""
from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

from aed_rl.configs import PROFILES_DIR, find_config

__all__ = ["load_config", "apply_overrides", "config_to_dict", "config_from_dict", "config_differences",
           "flat_config", "config_to_toml"]

C = TypeVar("C")
#: The override that merges a shipped profile.
PROFILE_KEY = "profile"


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected a table for {annotation.__name__}, got {value!r}")
        return _build(annotation, value, where)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in (o for o in options if o is not type(None)):
            try:
                return _coerce(value, option, where)
            except (TypeError, ValueError) as err:
                errors.append(str(err))
        raise TypeError(f"{where}: {value!r} fits none of {annotation}: {errors}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(annotation)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise TypeError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        item = args[0] if args else Any
        return origin(_coerce(v, item, where) for v in value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise TypeError(f"{where}: expected true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise TypeError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _build(cls: type[C], values: dict, where: str) -> C:
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"{where or cls.__name__}: unknown key(s) {unknown}; valid: {sorted(fields)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in values.items()}
    return cls(**kwargs)


def config_to_dict(cfg: Any) -> dict:
    """A dataclass config as plain nested dicts/lists (JSON/TOML/checkpoint friendly)."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type[C], values: dict, where: str = "") -> C:
    """Rebuild a config of type ``cls`` from :func:`config_to_dict`'s output (e.g. a checkpoint's ``config``).

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class Train:
        ...     betas: tuple[float, float] = (0.9, 0.95)
        >>> config_from_dict(Train, {"betas": [0.8, 0.9]})
        Train(betas=(0.8, 0.9))
    """
    return _build(cls, values, where)


def config_differences(saved: dict, current: dict, defaults: dict) -> dict[str, tuple[Any, Any]]:
    """``"section.field" -> (saved value, current value)`` for every leaf where two :func:`config_to_dict`
    outputs differ; a key ``saved`` lacks (a field added since it was written) takes its value in ``defaults``.

    Examples:
        >>> config_differences({"model": {"layers": 2}, "seed": 0}, {"model": {}, "seed": 0, "bf16": False},
        ...                    {"model": {}, "seed": 0, "bf16": False})
        {'model.layers': (2, None)}
    """
    old, new = _leaves(_deep_merge(defaults, saved)), _leaves(current)
    return {key: (old.get(key), new.get(key)) for key in sorted(old.keys() | new.keys())
            if old.get(key) != new.get(key)}


def _leaves(values: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return out


def flat_config(cfg: Any) -> dict[str, Any]:
    """A dataclass config as one flat ``{"section.field": value}`` dict (tuples as lists): the hyperparameters
    a run logs.

    Examples:
        >>> from dataclasses import dataclass, field
        >>> @dataclass(frozen=True)
        ... class Optim:
        ...     betas: tuple[float, float] = (0.9, 0.95)
        >>> @dataclass(frozen=True)
        ... class Train:
        ...     seed: int = 0
        ...     optim: Optim = field(default_factory=Optim)
        >>> flat_config(Train())
        {'seed': 0, 'optim.betas': [0.9, 0.95]}
    """
    return _leaves(config_to_dict(cfg))


def config_to_toml(cfg: Any) -> str:
    """A dataclass config as TOML that :func:`load_config` reads back to an equal config: the top-level fields,
    then one table per section (``[optim]``, ``[model]``, nested ones as ``[loss.sub]``). TOML has no null, so a
    ``None`` field (one whose default is ``None``) is left out.

    Examples:
        >>> from dataclasses import dataclass, field
        >>> @dataclass(frozen=True)
        ... class Optim:
        ...     lr: float = 1e-4
        ...     span: int | None = None
        >>> @dataclass(frozen=True)
        ... class Train:
        ...     name: str = 'say "hi"'
        ...     model: dict = field(default_factory=lambda: {"layers": 2})
        ...     optim: Optim = field(default_factory=Optim)
        >>> print(config_to_toml(Train()))
        name = "say \\"hi\\""
        <BLANKLINE>
        [model]
        layers = 2
        <BLANKLINE>
        [optim]
        lr = 0.0001
        <BLANKLINE>
    """
    return "\n".join(_toml_tables(config_to_dict(cfg), ()))


def _toml_tables(values: dict, path: tuple[str, ...]) -> list[str]:
    """The TOML lines of table ``values`` at ``path`` (its header unless top level), then of its sub-tables."""
    lines = [f"[{'.'.join(_toml_key(part) for part in path)}]"] if path else []
    lines += [f"{_toml_key(key)} = {_toml_value(value)}" for key, value in values.items()
              if value is not None and not isinstance(value, dict)]
    for key, value in values.items():
        if isinstance(value, dict):
            lines += ["", *_toml_tables(value, (*path, key))]
    return lines + [""] if not path else lines


def _toml_key(key: str) -> str:
    return key if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key) else _toml_string(key)


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's basic-string ones; TOML also wants DEL escaped
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)  # repr(1e-06) == "1e-06", repr(float("inf")) == "inf": TOML floats
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return f"[{', '.join(_toml_value(item) for item in value)}]"
    raise TypeError(f"config value {value!r}: no TOML form (expected a bool, number, string or list)")


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(cfg: C, overrides: Sequence[str]) -> C:
    """A new config with ``section.field=value`` overrides applied (and validated).

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class Train:
        ...     steps: int = 10
        ...     lr: float = 1e-4
        >>> apply_overrides(Train(), ["steps=20", "lr=3e-4"])
        Train(steps=20, lr=0.0003)
    """
    values = config_to_dict(cfg)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} must look like section.field=value")
        if key.strip() == PROFILE_KEY:  # a shipped set of settings, merged here: later overrides win
            values = _deep_merge(values, _read_toml(find_config(text.strip(), PROFILES_DIR, what="profile")))
            continue
        *path, leaf = key.strip().split(".")
        node = values
        for part in path:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"override {item!r}: {part!r} is not a config section")
            node = node[part]
        node[leaf] = _parse_value(text.strip())
    return _build(type(cfg), values, "")


def load_config(cls: type[C], path: str | Path | None = None, overrides: Sequence[str] = (), *,
                base: C | None = None) -> C:
    """``cls`` defaults (or ``base``, a ``cls`` to start from), then the TOML file at ``path`` (if any), then
    ``overrides``."""
    cfg = cls() if base is None else base
    if path is not None:
        merged = _deep_merge(config_to_dict(cfg), _read_toml(Path(path)))
        cfg = _build(cls, merged, "")
    return apply_overrides(cfg, overrides)


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"config file {path} not found") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from err


def _deep_merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out
