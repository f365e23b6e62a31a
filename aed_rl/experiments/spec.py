"""What an experiment file describes: the dataset to collect, the evaluation, the variants (module
docstring of :mod:`aed_rl.experiments`); :func:`load_experiment` reads and checks one."""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aed_rl.collectors.collection import POST_SUCCESS_STEPS
from aed_rl.configs import EXPERIMENTS_DIR, find_config, shipped
from aed_rl.trainers.overrides import load_config
from aed_rl.trainers.stage_cache import fingerprint

__all__ = ["ExperimentError", "DatasetSpec", "EvalSpec", "ExperimentSpec", "load_experiment", "resolve_tasks"]


class ExperimentError(ValueError):
    """An unknown experiment or variant, or an experiment file that does not describe one."""


def resolve_tasks(tasks: Sequence[str]) -> tuple[str, ...]:
    """Task names with the groups (``mt10``) expanded."""
    from aed_rl.collectors import registry  # the env registry imports the simulators: only when needed

    return tuple(registry.resolve_tasks(list(tasks)))


def _check_positive(owner: str, **values: int) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{owner}: {name} must be a positive int, got {value!r}")


@dataclass(frozen=True)
class DatasetSpec:
    """Scripted demonstrations to collect (:func:`~aed_rl.collectors.collect_demonstrations`).

    Examples:
        >>> DatasetSpec(tasks=("mt10",)).key() == DatasetSpec(tasks=("reach-v3",)).key()
        False
        >>> DatasetSpec(action_noise=0.2).key() == DatasetSpec().key()
        False
        >>> DatasetSpec(post_success_steps=20).key() == DatasetSpec().key()
        False
    """

    tasks: tuple[str, ...] = ("mt10",)
    episodes_per_task: int = 10
    image_size: int = 64
    seed: int = 0
    max_steps: int | None = None  # the experts' step limit (None: the env's, 500 for Meta-World)
    action_noise: float = 0.0  # DART noise on the executed expert actions (collect_demonstrations)
    post_success_steps: int = POST_SUCCESS_STEPS  # expert steps recorded after the first success

    def __post_init__(self) -> None:
        _check_positive("DatasetSpec", episodes_per_task=self.episodes_per_task, image_size=self.image_size,
                        max_steps=1 if self.max_steps is None else self.max_steps)
        if not self.action_noise >= 0:
            raise ValueError(f"DatasetSpec: action_noise must be >= 0, got {self.action_noise!r}")
        if isinstance(self.post_success_steps, bool) or not isinstance(self.post_success_steps, int) \
                or self.post_success_steps < 0:
            raise ValueError(f"DatasetSpec: post_success_steps must be an int >= 0, got {self.post_success_steps!r}")

    def resolved_tasks(self) -> tuple[str, ...]:
        return resolve_tasks(self.tasks)

    def key(self) -> str:
        """The dataset's cache key (groups expanded, so ``mt10`` and its ten names share one)."""
        # fields at their defaults stay out: the keys of earlier datasets do not change
        limit = () if self.max_steps is None else (self.max_steps,)
        noise = (("action_noise", self.action_noise),) if self.action_noise else ()
        tail = (("post_success_steps", self.post_success_steps),) \
            if self.post_success_steps != POST_SUCCESS_STEPS else ()
        return fingerprint(self.resolved_tasks(), self.episodes_per_task, self.image_size, self.seed, *limit, *noise,
                           *tail)


@dataclass(frozen=True)
class EvalSpec:
    """Evaluation of a trained run (:func:`~aed_rl.collectors.evaluate`; unseen task variations).

    Attributes:
        tasks: tasks to evaluate (empty: the dataset's).
        episodes_per_task, max_steps, seed, workers, envs: as in ``evaluate`` (``envs`` 1 by default:
            the sequential episodes that ``docs/results.md`` reports; ``eval.envs=4`` batches them).
    """

    tasks: tuple[str, ...] = ()
    episodes_per_task: int = 20
    max_steps: int | None = None
    seed: int = 0
    workers: int = 1
    envs: int = 1

    def __post_init__(self) -> None:
        _check_positive("EvalSpec", episodes_per_task=self.episodes_per_task, workers=self.workers,
                        envs=self.envs, max_steps=1 if self.max_steps is None else self.max_steps)

    def key(self) -> str:
        """Hash of what changes the episodes (not ``workers``: results do not depend on it; ``envs`` where
        it is not 1, so the keys of sequential evaluations stay what they were)."""
        batched = () if self.envs == 1 else (self.envs,)
        return fingerprint(self.tasks, self.episodes_per_task, self.max_steps, self.seed, *batched)


@dataclass(frozen=True)
class ExperimentSpec:
    """An experiment file, parsed (see the module docstring); :func:`load_experiment` reads one."""

    name: str = ""
    description: str = ""
    config: str = ""
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    data: DatasetSpec = field(default_factory=DatasetSpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    variants: dict = field(default_factory=dict)
    finetune: tuple[str, ...] = ()
    finetune_overrides: tuple[str, ...] = ()
    #: ``[[a, b], ...]``: the variants the report also tests against each other, a against b, besides every
    #: variant against the first (the questions an experiment asks, e.g. Full against -AED at each data size).
    pairs: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        for name, overrides in self.variants.items():
            if not isinstance(overrides, list) or not all(isinstance(o, str) and "=" in o for o in overrides):
                raise ExperimentError(f"experiment {self.name!r}: variant {name!r} must be a list of "
                                      f"'key=value' strings, got {overrides!r}")
        unknown = [name for pair in self.pairs for name in pair if name not in self.variants]
        if unknown:
            raise ExperimentError(f"experiment {self.name!r}: pairs name unknown variant(s) {unknown}; "
                                  f"variants: {list(self.variants)}")


def load_experiment(name: str | Path) -> ExperimentSpec:
    """A shipped experiment by name (``ablation``: ``aed_rl/configs/experiments/ablation.toml``) or a path to
    an experiment TOML file -> a checked :class:`ExperimentSpec`.

    Its ``config`` is a path relative to the experiment file (``"../demo_cpu.toml"``), an absolute one, or
    the name of a shipped training config (``"demo_cpu"``, :func:`~aed_rl.configs.find_config`).
    """
    try:
        path = find_config(name, EXPERIMENTS_DIR, what="experiment")
    except (FileNotFoundError, ValueError) as err:
        raise ExperimentError(str(err)) from None
    try:
        spec = load_config(ExperimentSpec, path)
    except (TypeError, ValueError) as err:
        raise ExperimentError(f"{path}: {err}") from err
    if not spec.variants or not spec.config or not spec.seeds:
        raise ExperimentError(f"{path}: an experiment needs `config`, `seeds` and at least one [variants] entry")
    config = path.parent / spec.config  # an absolute spec.config stays itself
    if not config.is_file():
        try:
            config = find_config(spec.config)
        except (FileNotFoundError, ValueError):
            raise ExperimentError(f"{path}: its base config {config} is not a file, nor a shipped config's name "
                                  f"({shipped()})") from None
    return dataclasses.replace(spec, name=spec.name or path.stem, config=str(config.resolve()))
