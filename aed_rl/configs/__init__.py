"""The TOML files shipped with the package, found by name or by path.

* training configs (``aed-rl train --config NAME``): ``tiny`` (seconds, tests), ``demo_cpu``
  (what ``aed-rl demo`` trains) and ``mt10_cpu`` (all of MT10 at the ``cpu`` preset);
* experiments (``aed-rl experiment NAME``): ``experiments/NAME.toml`` (:mod:`aed_rl.experiments`);
* online fine-tuning (``aed-rl finetune --config NAME``): ``finetune/NAME.toml`` (:mod:`aed_rl.finetuning`);
* profiles (the override ``profile=NAME`` of ``train`` and ``experiment``): ``profiles/NAME.toml``, a set of
  training settings applied at once (``reference``: the released code's settings).

They ship in the wheel as package data, so the commands find them without a source checkout.

Examples:
    >>> find_config("tiny") == CONFIGS_DIR / "tiny.toml" == find_config("tiny.toml")
    True
    >>> find_config("ablation", EXPERIMENTS_DIR).name
    'ablation.toml'
    >>> find_config("nope")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: unknown config 'nope'; available: ['demo_cpu', 'mt10_cpu', 'tiny'] (in .../configs), or a path to a .toml file
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CONFIGS_DIR", "EXPERIMENTS_DIR", "FINETUNE_DIR", "PROFILES_DIR", "find_config", "shipped"]

#: The shipped training configs.
CONFIGS_DIR = Path(__file__).resolve().parent
#: The shipped experiment files.
EXPERIMENTS_DIR = CONFIGS_DIR / "experiments"
#: The shipped fine-tuning files.
FINETUNE_DIR = CONFIGS_DIR / "finetune"
#: The shipped profiles (``profile=NAME``).
PROFILES_DIR = CONFIGS_DIR / "profiles"


def shipped(directory: Path = CONFIGS_DIR) -> list[str]:
    """The names (file stems) of the ``.toml`` files in ``directory``, sorted."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def find_config(name: str | os.PathLike, directory: Path = CONFIGS_DIR, *, what: str = "config") -> Path:
    """The ``.toml`` file ``name`` names: an existing ``.toml`` file or path as given, else ``directory/NAME.toml``.

    Args:
        name: a path to a TOML file, or the name of a shipped one (with or without ``.toml``).
        directory: where the shipped ones lie (:data:`CONFIGS_DIR` or :data:`EXPERIMENTS_DIR`).

    Keyword Args:
        what: the word for the file in errors (``"config"``, ``"experiment"``).

    Raises:
        FileNotFoundError: ``name`` is a path (it has a directory part) to no file.
        ValueError: ``name`` is neither a file nor a shipped name (the message lists the shipped ones).
    """
    path = Path(name)
    if path.is_file() and (path.suffix == ".toml" or path.parent != Path(".")):
        return path
    if path.parent != Path("."):
        raise FileNotFoundError(f"{what} file {path} not found")
    candidate = directory / f"{path.stem if path.suffix == '.toml' else path.name}.toml"
    if candidate.is_file():
        return candidate
    raise ValueError(f"unknown {what} {str(name)!r}; available: {shipped(directory)} (in {directory}), "
                     f"or a path to a .toml file")
