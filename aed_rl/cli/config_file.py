"""``--config FILE`` and ``key=value`` overrides for the commands that also take flags (``eval``, ``collect``,
``analyze``): each command's
settings are one typed config dataclass, loaded like a training config
(:func:`~aed_rl.trainers.overrides.load_config`), and a flag given on the command line wins over the file and
the overrides.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

from aed_rl.cli.config_keys import config_keys, keys_text

__all__ = ["add_config_arguments", "command_config"]

C = TypeVar("C")


def add_config_arguments(parser: argparse.ArgumentParser, config: Any) -> None:
    """``--config FILE`` and the ``key=value`` positionals on ``parser``, the keys of ``config`` (an instance of
    the command's config dataclass, holding its defaults) listed under its help."""
    parser.epilog = keys_text(config_keys(config), "; a flag given wins over both")
    parser.add_argument("--config", default=None, metavar="FILE", help="a TOML file of the keys listed below")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. episodes=20")


def command_config(cls: type[C], args: argparse.Namespace, flags: dict[str, Any], base: C | None = None) -> C:
    """The command's config: ``cls`` defaults (or ``base``), ``args.config``, ``args.overrides``, then each of
    ``flags`` (config key -> the flag's value, ``None`` where the flag was not given).

    Raises:
        ValueError: a key the config lacks, a value of the wrong type or out of range (naming the key).
        FileNotFoundError: no such config file.
    """
    from aed_rl.trainers.overrides import load_config

    try:
        cfg = load_config(cls, args.config, args.overrides, base=base)
    except TypeError as err:  # a value of the wrong type: bad input like every other refusal
        raise ValueError(f"{cls.__name__}: {err}") from None
    return dataclasses.replace(cfg, **{key: value for key, value in flags.items() if value is not None})
