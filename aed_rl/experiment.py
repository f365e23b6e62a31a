"""Experiments: variants x seeds of one training config on one cached dataset, trained, evaluated, compared.

An experiment file (``configs/experiments/NAME.toml``) names a dataset to
collect (:class:`DatasetSpec`), a base training config (a TOML file, path
relative to the experiment file), common ``overrides``, ``seeds``, the
evaluation (:class:`EvalSpec`) and ``[variants]``: name -> a list of
``key=value`` overrides. An override whose key starts with ``data.`` changes
the variant's dataset (``data.tasks=["reach-v3"]``), one with ``eval.`` its
evaluation, any other its :class:`~aed_rl.trainers.TrainConfig`
(``ablation=-MT``, ``model.injection=cross_attention``, ``optim.steps=100``).

:func:`run_experiment` works through the runs seed by seed (every variant's
seed 0 first, so a budget cut short still compares all variants):

1. collect the dataset once per :class:`DatasetSpec`, cached as ``<out>/data-<key>``;
2. train each run into ``<out>/runs/<key>``, the key hashing the run's config
   (its changes from the defaults) and dataset: a finished run is skipped, a
   killed one resumes from its last checkpoint, and experiments that share a
   run (the full model of ``ablation`` and ``design_ablations``) train it once;
3. evaluate each finished run once, cached as ``<run>/eval-<key>/results.json``;
4. write ``<out>/NAME/results.{json,md,png}`` (:mod:`aed_rl.analysis.comparison`); with
   command-line overrides ``<out>/NAME--key=value/`` instead (:func:`report_dir`).

Rerunning the command continues where it stopped; ``report_only`` aggregates
whatever has finished and runs nothing.

    aed-rl experiment ablation                   # configs/experiments/ablation.toml
    aed-rl experiment ablation --only Full --seeds 0 --steps 500 eval.episodes_per_task=2
    aed-rl experiment ablation --report
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aed_rl.analysis.comparison import RunOutcome, compare_variants, write_comparison
from aed_rl.collectors.collection import POST_SUCCESS_STEPS
from aed_rl.collectors.episode_log import EPISODE_LOG_NAME
from aed_rl.files import LOCK_NAME, exclusive_directory
from aed_rl.trainers.checkpoint import load_checkpoint
from aed_rl.trainers.configuration import RUNTIME_FIELDS, TrainConfig
from aed_rl.trainers.overrides import apply_overrides, config_to_dict, load_config
from aed_rl.trainers.stage_cache import fingerprint
from aed_rl.trainers.trainer import CHECKPOINT_NAME, train

__all__ = ["DatasetSpec", "EvalSpec", "ExperimentSpec", "ExperimentError", "EXPERIMENTS_DIR", "load_experiment",
           "plan_runs", "run_key", "run_experiment", "collect_dataset", "train_to_budget", "evaluate_checkpoint",
           "add_experiment_arguments", "run_experiment_command"]

#: Where ``aed-rl experiment NAME`` looks for ``NAME.toml``.
EXPERIMENTS_DIR = Path(__file__).resolve().parents[1] / "configs" / "experiments"


class ExperimentError(ValueError):
    """An unknown experiment or variant, or an experiment file that does not describe one."""


def _resolve_tasks(tasks: Sequence[str]) -> tuple[str, ...]:
    from aed_rl.collectors.registry import resolve_tasks

    return tuple(resolve_tasks(list(tasks)))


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
        return _resolve_tasks(self.tasks)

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
        episodes_per_task, max_steps, seed, workers: as in ``evaluate``.
    """

    tasks: tuple[str, ...] = ()
    episodes_per_task: int = 20
    max_steps: int | None = None
    seed: int = 0
    workers: int = 1

    def __post_init__(self) -> None:
        _check_positive("EvalSpec", episodes_per_task=self.episodes_per_task, workers=self.workers,
                        max_steps=1 if self.max_steps is None else self.max_steps)

    def key(self) -> str:
        """Hash of what changes the episodes (not ``workers``: results do not depend on it)."""
        return fingerprint(self.tasks, self.episodes_per_task, self.max_steps, self.seed)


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

    def __post_init__(self) -> None:
        for name, overrides in self.variants.items():
            if not isinstance(overrides, list) or not all(isinstance(o, str) and "=" in o for o in overrides):
                raise ExperimentError(f"experiment {self.name!r}: variant {name!r} must be a list of "
                                      f"'key=value' strings, got {overrides!r}")


@dataclass
class PlannedRun:
    """One ``(variant, seed)``: its config (or why it has none), dataset and evaluation."""

    variant: str
    seed: int
    data: DatasetSpec
    eval: EvalSpec
    cfg: TrainConfig | None = None
    error: str | None = None

    @property
    def checkpoint(self) -> Path:
        return Path(self.cfg.run_dir) / CHECKPOINT_NAME

    @property
    def eval_dir(self) -> Path:
        return Path(self.cfg.run_dir) / f"eval-{self.eval.key()}"


def load_experiment(name: str | Path) -> ExperimentSpec:
    """``configs/experiments/NAME.toml`` (or a path to a TOML file) -> a checked :class:`ExperimentSpec`."""
    path = Path(name)
    if path.suffix != ".toml" or not path.is_file():
        path = EXPERIMENTS_DIR / f"{name}.toml"
    if not path.is_file():
        available = sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.toml"))
        raise ExperimentError(f"unknown experiment {str(name)!r}; available: {available} "
                              f"(in {EXPERIMENTS_DIR}), or a path to an experiment .toml file")
    try:
        spec = load_config(ExperimentSpec, path)
    except (TypeError, ValueError) as err:
        raise ExperimentError(f"{path}: {err}") from err
    if not spec.variants or not spec.config or not spec.seeds:
        raise ExperimentError(f"{path}: an experiment needs `config`, `seeds` and at least one [variants] entry")
    config = Path(spec.config) if Path(spec.config).is_absolute() else path.parent / spec.config
    if not config.is_file():
        raise ExperimentError(f"{path}: its base config {config} is not a file")
    return dataclasses.replace(spec, name=spec.name or path.stem, config=str(config.resolve()))


def _route(overrides: Sequence[str]) -> tuple[list[str], list[str], list[str]]:
    """``key=value`` overrides -> (training, ``data.``-prefixed, ``eval.``-prefixed ones, prefix removed)."""
    routed: tuple[list[str], list[str], list[str]] = ([], [], [])
    for item in overrides:
        item = item.strip()
        for target, prefix in ((1, "data."), (2, "eval.")):
            if item.startswith(prefix):
                routed[target].append(item[len(prefix):])
                break
        else:
            routed[0].append(item)
    return routed


def _changes(values: dict, defaults: dict) -> dict:
    """The entries of ``values`` that differ from ``defaults`` (nested dicts compared entry by entry)."""
    out = {}
    for key, value in values.items():
        default = defaults.get(key)
        if isinstance(value, dict) and isinstance(default, dict):
            if sub := _changes(value, default):
                out[key] = sub
        elif value != default:
            out[key] = value
    return out


def run_key(cfg: TrainConfig, data: DatasetSpec) -> str:
    """What a run learns: its config's changes from the defaults (so a new config field with a default
    keeps old runs) minus :data:`~aed_rl.trainers.configuration.RUNTIME_FIELDS`, and its dataset."""
    changes = _changes(config_to_dict(cfg), config_to_dict(TrainConfig()))
    return fingerprint({k: v for k, v in changes.items() if k not in RUNTIME_FIELDS}, data.key())


def plan_runs(spec: ExperimentSpec, out: str | Path = "runs/experiments", *, overrides: Sequence[str] = (),
              progress: bool = True) -> list[PlannedRun]:
    """Every ``(variant, seed)`` of ``spec``, seed by seed: file overrides, then the variant's, then ``overrides``.

    A variant whose config does not build keeps the error in ``error`` instead of a ``cfg``.
    """
    out = Path(out)
    runs = []
    for seed in spec.seeds:
        for variant, variant_overrides in spec.variants.items():
            train_ov, data_ov, eval_ov = _route([*spec.overrides, *variant_overrides, *overrides])
            run = PlannedRun(variant, seed, spec.data, spec.eval)
            try:
                run.data = apply_overrides(spec.data, data_ov)
                run.eval = apply_overrides(spec.eval, eval_ov)
                run.eval = dataclasses.replace(run.eval, tasks=_resolve_tasks(run.eval.tasks or run.data.tasks))
                cfg = load_config(TrainConfig, spec.config, train_ov).replace(seed=seed, progress=progress)
                data_dir = out / f"data-{run.data.key()}"
                run.cfg = cfg.replace(dataset=str(data_dir), run_dir=str(out / "runs" / run_key(cfg, run.data)))
            except (TypeError, ValueError) as err:
                run.error = f"{type(err).__name__}: {err}"
            runs.append(run)
    return runs


def collect_dataset(spec: DatasetSpec, root: str | Path, *, progress: bool = True) -> Path:
    """``<root>/data-<spec.key()>``, collected unless a complete one is there (an interrupted one is redone)."""
    from aed_rl.collectors import collect_demonstrations
    from aed_rl.data.manifest import MANIFEST_NAME

    path = Path(root) / f"data-{spec.key()}"
    if (path / MANIFEST_NAME).exists():
        print(f"dataset {path} exists: reused")
        return path
    if path.exists():  # an interrupted collection (the writer refuses it), unless one is still running there
        with exclusive_directory(path, "aed-rl collect"):
            for entry in path.iterdir():
                if entry.name != LOCK_NAME:
                    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    report = collect_demonstrations(list(spec.resolved_tasks()), spec.episodes_per_task, path,
                                    image_size=spec.image_size, seed=spec.seed, max_steps=spec.max_steps,
                                    action_noise=spec.action_noise, post_success_steps=spec.post_success_steps,
                                    progress=progress)
    print(report.table())
    return path


def _checkpoint_step(checkpoint: Path) -> tuple[int, float | None]:
    """``(step, train_seconds)`` of a checkpoint; ``(0, None)`` without one."""
    if not checkpoint.exists():
        return 0, None
    state = load_checkpoint(checkpoint)
    return int(state["step"]), state.get("train_seconds")


def train_to_budget(cfg: TrainConfig) -> Path:
    """Train ``cfg`` to ``cfg.optim.steps``: skip a finished run, resume a checkpointed one; the checkpoint."""
    checkpoint = Path(cfg.run_dir) / CHECKPOINT_NAME
    step, _ = _checkpoint_step(checkpoint)
    if step >= cfg.optim.steps:
        print(f"{checkpoint} is trained ({step} steps): reused")
        return checkpoint
    if step:
        print(f"resuming {checkpoint} at step {step}/{cfg.optim.steps}")
    result = train(cfg, resume=checkpoint.exists())
    print(f"trained {result.steps} steps, final loss {result.losses[-1]:.4f}, "
          f"{result.samples_per_second:.0f} samples/s")
    return result.checkpoint


def evaluate_checkpoint(checkpoint: str | Path, spec: EvalSpec, out_dir: str | Path, *, progress: bool = True) -> dict:
    """Evaluate a trained checkpoint on ``spec.tasks``; writes ``out_dir/results.{json,md}``.

    Resumes from the episodes ``out_dir/episodes.jsonl`` logged: ``out_dir`` is the run's, keyed by
    what it learnt and how it is evaluated, so its episodes are this checkpoint's."""
    import torch

    from aed_rl.collectors import evaluate
    from aed_rl.trainers.policy_loading import load_policy

    if not spec.tasks:
        raise ValueError("evaluate_checkpoint: EvalSpec.tasks is empty; name the tasks to evaluate")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 inference gains nothing from a second thread
    try:
        policy = load_policy(checkpoint)
        summary = evaluate(policy, list(spec.tasks), spec.episodes_per_task, out_dir=out_dir, seed=spec.seed,
                           max_steps=spec.max_steps, workers=spec.workers, progress=progress, resume=True,
                           env_kwargs={"image_size": policy.image_size})
    finally:
        torch.set_num_threads(threads)
    summary["checkpoint"] = str(checkpoint)
    return summary


def _write_run_info(run: PlannedRun) -> None:
    """``run.json`` beside the checkpoint: the run's config and dataset, for whoever browses ``runs/``."""
    info = Path(run.cfg.run_dir) / "run.json"
    if not info.exists():
        info.parent.mkdir(parents=True, exist_ok=True)
        info.write_text(json.dumps({"config": config_to_dict(run.cfg), "data": dataclasses.asdict(run.data),
                                    "first_variant": run.variant}, indent=1))


def _execute(run: PlannedRun, out: Path, progress: bool) -> None:
    """Collect (cached), train (skipped / resumed), evaluate (cached) one run."""
    if (run.eval_dir / "results.json").exists():
        print(f"{run.eval_dir} exists: evaluated, reused")
        return
    collect_dataset(run.data, out, progress=progress)
    _write_run_info(run)
    checkpoint = train_to_budget(run.cfg)
    print(f"evaluating (resumable; finished episodes: {run.eval_dir / EPISODE_LOG_NAME})", flush=True)
    summary = evaluate_checkpoint(checkpoint, run.eval, run.eval_dir, progress=progress)
    print(f"mean success {100 * summary['mean_success_rate']:.1f} % over {summary['episodes']} episodes "
          f"({summary['seconds']:.0f} s)")


def _outcome(run: PlannedRun) -> RunOutcome:
    if run.cfg is None:
        return RunOutcome(run.variant, run.seed, "invalid", error=run.error)
    step, seconds = _checkpoint_step(run.checkpoint)
    target = run.cfg.optim.steps
    results = run.eval_dir / "results.json"
    evaluation = json.loads(results.read_text()) if results.exists() else None
    status = "evaluated" if evaluation else "trained" if step >= target else "partial" if step else "not started"
    return RunOutcome(run.variant, run.seed, status, run_dir=run.cfg.run_dir, steps=step, target_steps=target,
                      train_seconds=seconds, evaluation=evaluation)


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it lies below it."""
    relative = os.path.relpath(path)
    return path if relative.startswith("..") else relative


def _settings(spec: ExperimentSpec, runs: Sequence[PlannedRun], overrides: Sequence[str]) -> dict:
    """The experiment's settings as short lines for the report."""
    cfgs = [r.cfg for r in runs if r.cfg is not None]
    data, ev = spec.data, next((r.eval for r in runs if r.cfg is not None), spec.eval)
    steps = sorted({c.optim.steps for c in cfgs})
    batches = sorted({c.optim.batch_size for c in cfgs})
    return {
        "data": f"{', '.join(data.tasks)}: {data.episodes_per_task} scripted demonstrations attempted per task "
                f"(successful ones kept), {data.image_size} px views, collection seed {data.seed}",
        "training": f"`{_shown(spec.config)}`, then {list(spec.overrides)}, the variant's overrides and "
                    f"{list(overrides)}",
        "budget": f"{'/'.join(map(str, steps))} optimiser steps per run at batch {'/'.join(map(str, batches))}"
                  " (wall time per run below)",
        "evaluation": f"{ev.episodes_per_task} episodes per task on {', '.join(ev.tasks)} (unseen variations), "
                      f"at most {ev.max_steps or 'the env default'} steps, evaluation seed {ev.seed}",
        "seeds": ", ".join(map(str, spec.seeds)),
        "variants": "; ".join(f"{name}: {' '.join(o) or '(base)'}" for name, o in spec.variants.items()),
    }


def report_dir(spec: ExperimentSpec, out: str | Path, overrides: Sequence[str] = ()) -> Path:
    """``OUT/NAME``, or ``OUT/NAME--key=value--...`` with command-line overrides, so that a report at
    another budget (``--steps 4000``) does not overwrite the one at the file's settings."""
    if not overrides:
        return Path(out) / spec.name
    suffix = "--".join(re.sub(r"[^\w.,=+-]", "_", o.strip()) for o in overrides)
    if len(suffix) > 100:  # a file name has at most 255 bytes
        suffix = fingerprint(list(overrides))
    return Path(out) / f"{spec.name}--{suffix}"


def run_experiment(spec: ExperimentSpec, out: str | Path = "runs/experiments", *, only: Sequence[str] = (),
                   overrides: Sequence[str] = (), report_only: bool = False, progress: bool = True) -> dict:
    """Train, evaluate and compare every run of ``spec`` that is not done yet; returns the results dict.

    Args:
        spec: the experiment (:func:`load_experiment`).
        out: the root of datasets (``data-*``), runs (``runs/*``) and reports (:func:`report_dir`).

    Keyword Args:
        only: train and evaluate only these variants (the report still covers all of them).
        overrides: ``key=value`` overrides of every run, applied last (``optim.steps=500``,
            ``data.episodes_per_task=2``, ``eval.episodes_per_task=2``).
        report_only: run nothing; aggregate what has finished.
        progress: progress bars.

    Raises:
        ExperimentError: an unknown variant in ``only``, or a variant to run whose config is invalid.
    """
    out = Path(out)
    unknown = [v for v in only if v not in spec.variants]
    if unknown:
        raise ExperimentError(f"experiment {spec.name!r}: unknown variant(s) {unknown}; "
                              f"variants: {list(spec.variants)}")
    runs = plan_runs(spec, out, overrides=overrides, progress=progress)
    todo = [r for r in runs if not only or r.variant in only]
    if not report_only:
        invalid = [f"{r.variant} (seed {r.seed}): {r.error}" for r in todo if r.error]
        if invalid:
            raise ExperimentError(f"experiment {spec.name!r}: invalid variant config(s): " + "; ".join(invalid))
        start = time.perf_counter()
        for i, run in enumerate(todo, 1):
            print(f"== [{i}/{len(todo)}] {spec.name}: {run.variant}, seed {run.seed} -> {run.cfg.run_dir} "
                  f"({time.perf_counter() - start:.0f} s so far)", flush=True)
            _execute(run, out, progress)
    variants = compare_variants([_outcome(r) for r in runs], list(spec.variants))
    for name, v in variants.items():
        v["overrides"] = spec.variants[name]
    results = {"experiment": spec.name, "description": spec.description,
               "settings": _settings(spec, runs, overrides), "variants": variants}
    paths = write_comparison(results, report_dir(spec, out, overrides))
    print(f"results: {', '.join(map(str, paths))}")
    return results


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers, got {text!r}") from None


def add_experiment_arguments(parser: argparse.ArgumentParser) -> None:
    available = ", ".join(sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.toml")))
    parser.add_argument("name", help=f"an experiment of configs/experiments ({available}) or a .toml path")
    parser.add_argument("--out", default="runs/experiments",
                        help="root of datasets, runs and reports (report: OUT/NAME/results.{json,md,png}; "
                             "OUT/NAME--key=value/ with overrides or --steps)")
    parser.add_argument("--only", action="append", default=[], metavar="VARIANT",
                        help="train/evaluate only this variant (repeatable; write --only=-MT for names that "
                             "start with '-'); the report still covers every variant")
    parser.add_argument("--seeds", type=_seed_list, default=None, help="seeds instead of the file's, e.g. 0,1")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps per run (= optim.steps=N)")
    parser.add_argument("--report", action="store_true", help="aggregate what has finished; run nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="overrides of every run: training config keys, data.* and eval.*")


def run_experiment_command(args: argparse.Namespace) -> int:
    try:
        spec = load_experiment(args.name)
        if args.seeds:
            spec = dataclasses.replace(spec, seeds=args.seeds)
        overrides = [*args.overrides, *([f"optim.steps={args.steps}"] if args.steps else [])]
        run_experiment(spec, args.out, only=args.only, overrides=overrides, report_only=args.report,
                       progress=not args.no_progress)
    except ExperimentError as err:
        print(f"aed-rl experiment: {err}", file=sys.stderr)
        return 2
    print((report_dir(spec, args.out, overrides) / "results.md").read_text(), end="")
    return 0
