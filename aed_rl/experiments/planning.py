"""An experiment's runs, planned: one :class:`PlannedRun` per ``(variant, seed)``, keyed by what it learns."""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from aed_rl.experiments.spec import DatasetSpec, EvalSpec, ExperimentError, ExperimentSpec, resolve_tasks
from aed_rl.trainers.configuration import RUNTIME_FIELDS, TrainConfig
from aed_rl.trainers.overrides import PROFILE_KEY, apply_overrides, config_to_dict, load_config
from aed_rl.trainers.stage_cache import fingerprint
from aed_rl.trainers.trainer import CHECKPOINT_NAME

__all__ = ["PlannedRun", "plan_runs", "run_key"]


@dataclass
class PlannedRun:
    """One ``(variant, seed)``: its config (or why it has none), dataset, evaluation and fine-tuning overrides."""

    variant: str
    seed: int
    data: DatasetSpec
    eval: EvalSpec
    cfg: TrainConfig | None = None
    error: str | None = None
    finetune_overrides: tuple[str, ...] = ()

    @property
    def checkpoint(self) -> Path:
        return Path(self.cfg.run_dir) / CHECKPOINT_NAME

    @property
    def eval_dir(self) -> Path:
        return Path(self.cfg.run_dir) / f"eval-{self.eval.key()}"

    def finetune_dir(self, name: str) -> Path:
        """Where the shipped fine-tuning ``name`` of this run goes, keyed by its overrides (but those of
        :data:`~aed_rl.finetuning.round_steps.RUNTIME_SETTINGS`, which change no result)."""
        from aed_rl.finetuning.round_steps import RUNTIME_SETTINGS

        keyed = [o for o in self.finetune_overrides if o.split("=", 1)[0].strip() not in RUNTIME_SETTINGS]
        return Path(self.cfg.run_dir) / f"finetune-{name}{f'-{fingerprint(keyed)}' if keyed else ''}"


def _route(overrides: Sequence[str]) -> tuple[list[str], list[str], list[str], list[str]]:
    """``key=value`` overrides -> (training, ``data.``-, ``eval.``-, ``finetune.``-prefixed ones, prefix removed)."""
    routed: tuple[list[str], list[str], list[str], list[str]] = ([], [], [], [])
    for item in overrides:
        item = item.strip()
        for target, prefix in ((1, "data."), (2, "eval."), (3, "finetune.")):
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
    """Every ``(variant, seed)`` of ``spec``, seed by seed: file overrides, then the ``profile=`` ones of
    ``overrides`` (a base the variants vary, as in the file), then the variant's, then the rest of ``overrides``.

    A variant whose config does not build keeps the error in ``error`` instead of a ``cfg``.

    Raises:
        ExperimentError: two variants that are one run (the same config, data, evaluation and fine-tuning), as
            where a command-line override replaces what the variants set: the report would test it against
            itself.
    """
    out = Path(out)
    profiles = [o for o in overrides if o.split("=", 1)[0].strip() == PROFILE_KEY]
    rest = [o for o in overrides if o not in profiles]
    runs, seen = [], {}
    for seed in spec.seeds:
        for variant, variant_overrides in spec.variants.items():
            train_ov, data_ov, eval_ov, finetune_ov = _route([*spec.overrides, *profiles, *variant_overrides, *rest])
            run = PlannedRun(variant, seed, spec.data, spec.eval,
                             finetune_overrides=(*spec.finetune_overrides, *finetune_ov))
            try:
                run.data = apply_overrides(spec.data, data_ov)
                run.eval = apply_overrides(spec.eval, eval_ov)
                run.eval = dataclasses.replace(run.eval, tasks=resolve_tasks(run.eval.tasks or run.data.tasks))
                cfg = load_config(TrainConfig, spec.config, train_ov).replace(seed=seed, progress=progress)
                data_dir = out / f"data-{run.data.key()}"
                run.cfg = cfg.replace(dataset=str(data_dir), run_dir=str(out / "runs" / run_key(cfg, run.data)))
            except (TypeError, ValueError) as err:
                run.error = f"{type(err).__name__}: {err}"
            else:
                same = seen.setdefault((seed, run.eval_dir, run.finetune_overrides), variant)
                if same != variant:
                    why = (f"under the overrides {list(overrides)}, which replace what the variants set" if overrides
                           else "their overrides come to the same config")
                    raise ExperimentError(f"experiment {spec.name!r}: variants {same!r} and {variant!r} are one run "
                                          f"({run.cfg.run_dir}, seed {seed}): {why}")
            runs.append(run)
    return runs
