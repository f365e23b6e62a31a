"""The main job, end to end on a CPU (what ``aed-rl demo`` runs).

Collect scripted Meta-World demonstrations of a few shared-skill MT10 tasks
-> fit the FAST tokenizer -> train and freeze the video VAE -> precompute the
frozen features -> train the AED world action model from pixels + proprio ->
evaluate on unseen task variations -> print the success table.

Every stage is cached under the work directory (the dataset by its
collection settings, the stages by their fingerprints, the trained model by
its config), so a second ``aed-rl demo`` only re-evaluates. ``--quick`` is a
smoke run of a few minutes (finite numbers and a table; success not
expected). The model is that of the shipped ``demo_cpu`` config
(``aed_rl/configs/demo_cpu.toml``, the experiments' base) with :data:`DEMO_OVERRIDES`: the
best setting measured in ``docs/results.md`` (the proprio also on every action token, history
dropout 0.5), two torch threads and the training steps they buy in the same time.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from aed_rl.objectives import LossConfig
from aed_rl.trainers.configuration import FeatureConfig, OptimConfig, TrainConfig, VAEConfig
from aed_rl.experiments import DatasetSpec, EvalSpec, collect_dataset, evaluate_checkpoint, train_to_budget
from aed_rl.trainers.overrides import apply_overrides, config_to_dict
from aed_rl.trainers.stage_cache import fingerprint

__all__ = ["DemoSettings", "DEMO", "DEMO_OVERRIDES", "QUICK", "demo_config", "run_demo"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoSettings:
    """What the demo collects and how it evaluates (the training side is :func:`demo_config`)."""

    tasks: tuple[str, ...]
    episodes_per_task: int
    eval_episodes: int
    eval_max_steps: int
    image_size: int = 64
    seed: int = 0
    eval_workers: int = 2
    eval_envs: int = 4  # envs per worker in lockstep, one policy call for all (docs/benchmarks.md)
    collect_max_steps: int = 200  # the experts need ~70 steps: a failed attempt then costs 200, not 500


#: Five MT10 tasks, one of them a grasp task (push-v3: its goal is in the proprio, the puck only in the
#: frames, 2x2 latent tokens per view); the other four share reaching, pushing and pulling skills.
DEMO = DemoSettings(tasks=("push-v3", "door-open-v3", "drawer-close-v3", "window-open-v3", "window-close-v3"),
                    episodes_per_task=15, eval_episodes=10, eval_max_steps=200)
QUICK = DemoSettings(tasks=("reach-v3", "window-close-v3"), episodes_per_task=3, eval_episodes=2,
                     eval_max_steps=60)

#: The demo's model: the ``cpu`` preset cut to its token budget (V=4 intervals, H=16, R=8 latents per frame).
DEMO_MODEL = dict(model_dim=128, video_dim=128, layers=2, heads=4, head_dim=32, aed_heads=4, dictionary_size=256,
                  memory_queries=8, memory_blocks=1, transition_blocks=1, intervals=4, history=16, horizon=16,
                  max_tokens=16, execute_steps=8, euler_steps=10)


#: What the demo changes in ``demo_cpu``: the state on the action tokens and history dropout
#: (``docs/results.md`` sections 2 and 10: the model otherwise copies its action history and ignores the goal),
#: two torch threads (the demo trains alone on the machine: 1.22x the samples/s of one thread on 2 cores)
#: and the steps that buys in the same time.
DEMO_OVERRIDES = ("model.state_conditioning=token+actions", "history_dropout=0.5", "threads=2", "optim.steps=1300")


def demo_config(workdir: str | Path, dataset: str | Path, *, quick: bool = False) -> TrainConfig:
    """The demo's training config, ``demo_cpu`` with :data:`DEMO_OVERRIDES` (``run_dir`` is filled in by :func:`run_demo`)."""
    cfg = TrainConfig(
        dataset=str(dataset), run_dir=str(Path(workdir) / "run"), preset="cpu", model=dict(DEMO_MODEL),
        loss=LossConfig(), optim=OptimConfig(steps=1000, batch_size=32, lr=3e-4, ema_decay=0.995),
        vae=VAEConfig(latent_channels=16, width=8, stages=5, steps=200, batch_size=32),
        features=FeatureConfig(target_encoder="conv", target_dim=32, target_stages=5), threads=1, log_every=25,
    )
    cfg = apply_overrides(cfg, DEMO_OVERRIDES)
    if quick:  # a smoke run, which may share the cores (the test suite)
        cfg = cfg.replace(optim=OptimConfig(steps=40, batch_size=16, lr=3e-4), threads=1,
                          vae=VAEConfig(latent_channels=16, width=8, stages=5, steps=20, batch_size=16))
    return cfg


def _stage(name: str, timings: dict, fn: Callable):
    log.info("== %s", name)
    start = time.perf_counter()
    out = fn()
    timings[name] = time.perf_counter() - start
    log.info("== %s: %.0f s", name, timings[name])
    return out


def _collect(settings: DemoSettings, workdir: Path) -> Path:
    return collect_dataset(DatasetSpec(settings.tasks, settings.episodes_per_task, settings.image_size, settings.seed,
                                       settings.collect_max_steps),
                           workdir)


def run_demo(workdir: str | Path = "runs/demo", *, quick: bool = False, overrides: Sequence[str] = (),
             evaluate_policy: bool = True) -> dict:
    """Collect, run every stage, train, evaluate; returns the evaluation summary (plus ``timings``).

    Args:
        workdir: where the dataset, caches, run and results go.

    Keyword Args:
        quick: the smoke settings (:data:`QUICK`).
        overrides: ``key=value`` overrides of the training config.
        evaluate_policy: run the evaluation (``False``: train only; the summary then holds the checkpoint).
    """
    settings = QUICK if quick else DEMO
    workdir = Path(workdir) / ("quick" if quick else "default")
    timings: dict[str, float] = {}
    dataset = _stage("collect", timings, lambda: _collect(settings, workdir))
    cfg = apply_overrides(demo_config(workdir, dataset, quick=quick), overrides)
    keyed = {k: v for k, v in config_to_dict(cfg.replace(run_dir="")).items()
             if k != "eval"}  # how the run is evaluated, not what it learns: the key stays the one from before it
    cfg = cfg.replace(run_dir=str(workdir / f"run-{fingerprint(keyed)}"))
    checkpoint = _stage("train (stages + world model)", timings, lambda: train_to_budget(cfg))
    summary = {"checkpoint": str(checkpoint)}
    if evaluate_policy:
        summary = _stage("evaluate", timings, lambda: _evaluate(checkpoint, settings, Path(cfg.run_dir), cfg.device))
    summary["timings"] = timings
    return summary


def _evaluate(checkpoint: Path, settings: DemoSettings, run_dir: Path, device: str) -> dict:
    spec = EvalSpec(settings.tasks, settings.eval_episodes, settings.eval_max_steps, settings.seed,
                    settings.eval_workers, settings.eval_envs)
    out_dir = run_dir / f"eval-{spec.key()}"  # keyed as an experiment's: other settings evaluate anew
    return dict(evaluate_checkpoint(checkpoint, spec, out_dir, device=device), eval_dir=str(out_dir))
