"""Experiments: variants x seeds of one training config on one cached dataset, trained, evaluated, compared.

An experiment file (a shipped ``aed_rl/configs/experiments/NAME.toml``, or any path) names a dataset to
collect (:class:`DatasetSpec`), a base training config (a TOML file, path
relative to the experiment file, or a shipped config's name), common ``overrides``, ``seeds``, the
evaluation (:class:`EvalSpec`) and ``[variants]``: name -> a list of
``key=value`` overrides. An override whose key starts with ``data.`` changes
the variant's dataset (``data.tasks=["reach-v3"]``), one with ``eval.`` its
evaluation, any other its :class:`~aed_rl.trainers.TrainConfig`
(``ablation=-MT``, ``model.injection=cross_attention``, ``optim.steps=100``). The report tests every
variant against the first, and the ``pairs`` the file names (``[["Full", "-AED"], ...]``) against each other.

:func:`run_experiment` works through the runs seed by seed (every variant's
seed 0 first, so a budget cut short still compares all variants):

1. collect the dataset once per :class:`DatasetSpec`, cached as ``<out>/data-<key>``;
2. train each run into ``<out>/runs/<key>``, the key hashing the run's config
   (its changes from the defaults) and dataset: a finished run is skipped, a
   killed one resumes from its last checkpoint, and experiments that share a
   run (the full model of ``ablation`` and ``design_ablations``) train it once;
3. evaluate each finished run once, cached as ``<run>/eval-<key>/results.json`` (sequentially by
   default, the episodes ``docs/results.md`` reports; ``eval.envs=4 eval.workers=2`` batches them,
   ~5 minutes for 200 MT10 episodes on 2 cores);
4. write ``<out>/NAME/results.{json,md,png}`` (:mod:`aed_rl.analysis.comparison`); with
   command-line overrides ``<out>/NAME--key=value/`` instead (:func:`report_dir`).

Rerunning the command continues where it stopped; ``report_only`` aggregates
whatever has finished and runs nothing.

By default the runs go one after another in the calling process, and an error stops the experiment. A
launcher (:mod:`~aed_rl.experiments.launchers`; ``aed-rl experiment --launcher local --jobs N`` or
``--launcher submitit``) runs them in parallel instead: :class:`LocalLauncher` in up to ``N`` worker
processes of one torch thread each, :class:`SubmititLauncher` as a SLURM job array. The calling process
collects the datasets first, and assembles the report once every run has ended; the run keys, directories,
resumption and report are the sequential path's, and a run that fails is reported (status ``failed``, its
error) while the others go on.

One concept a file: :mod:`~aed_rl.experiments.spec` (the file: datasets, evaluations, variants),
:mod:`~aed_rl.experiments.planning` (runs and their keys), :mod:`~aed_rl.experiments.pipeline` (collect,
train, evaluate one run, cached), :mod:`~aed_rl.experiments.launchers` (worker processes, SLURM jobs),
:mod:`~aed_rl.experiments.running` (all runs, then the report). The
package sits above ``trainers``, ``collectors`` and ``analysis``: it drives all three.

    aed-rl experiment ablation                   # aed_rl/configs/experiments/ablation.toml
    aed-rl experiment ablation --only Full --seeds 0 --steps 500 eval.episodes_per_task=2
    aed-rl experiment ablation --report
    aed-rl experiment ablation --launcher local --jobs 2
"""
from aed_rl.configs import EXPERIMENTS_DIR
from aed_rl.experiments.export import export_runs
from aed_rl.experiments.launchers import LocalLauncher, SubmititLauncher
from aed_rl.experiments.pipeline import checkpoint_step, collect_dataset, evaluate_checkpoint, train_to_budget
from aed_rl.experiments.planning import PlannedRun, plan_runs, run_key
from aed_rl.experiments.running import report_dir, run_experiment
from aed_rl.experiments.spec import DatasetSpec, EvalSpec, ExperimentError, ExperimentSpec, load_experiment

__all__ = ["export_runs", "DatasetSpec", "EvalSpec", "ExperimentSpec", "ExperimentError", "EXPERIMENTS_DIR", "load_experiment",
           "PlannedRun", "plan_runs", "run_key", "run_experiment", "report_dir", "collect_dataset",
           "checkpoint_step", "train_to_budget", "evaluate_checkpoint", "LocalLauncher", "SubmititLauncher"]
