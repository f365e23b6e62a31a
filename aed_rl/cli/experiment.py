"""Run a shipped (or your own) experiment: variants x seeds trained, evaluated and compared, resumable.

    aed-rl experiment ablation                   # aed_rl/configs/experiments/ablation.toml
    aed-rl experiment ablation --only Full --seeds 0 --steps 500 eval.episodes_per_task=2
    aed-rl experiment ablation --report          # the table of whatever has finished
    aed-rl experiment ablation --export docs     # the runs' logs and results to docs/runs/ (to commit)
    aed-rl experiment ablation --report --out docs   # the report again from them, without the runs
    aed-rl experiment ablation --launcher local --jobs 2        # two runs at once, one core each
    aed-rl experiment ablation --launcher submitit --slurm-partition cpu --slurm-time 240   # SLURM jobs
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from aed_rl.cli.device_flag import add_device_argument

__all__ = ["add_arguments", "run"]


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers, got {text!r}") from None


#: ``--launcher submitit``'s flags -> the keyword of :class:`~aed_rl.experiments.SubmititLauncher` each sets.
_SUBMITIT_FLAGS = {"--submitit-cluster": "cluster", "--slurm-partition": "partition", "--slurm-time": "time_minutes",
                   "--slurm-cpus": "cpus_per_task", "--slurm-gpus": "gpus_per_node"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.collectors._arguments import int_at_least
    from aed_rl.configs import EXPERIMENTS_DIR, shipped

    parser.add_argument("name", help=f"a shipped experiment ({', '.join(shipped(EXPERIMENTS_DIR))}) "
                                     "or a path to an experiment .toml file")
    parser.add_argument("--out", default="runs/experiments",
                        help="root of datasets, runs and reports (report: OUT/NAME/results.{json,md,png}; "
                             "OUT/NAME--key=value/ with overrides or --steps)")
    parser.add_argument("--only", action="append", default=[], metavar="VARIANT",
                        help="train/evaluate only this variant (repeatable; write --only=-MT for names that "
                             "start with '-'); the report still covers every variant")
    parser.add_argument("--seeds", type=_seed_list, default=None,
                        help="train/evaluate only these seeds, e.g. 0,1 (the file's or others); the report covers "
                             "the file's seeds and these")
    parser.add_argument("--steps", type=int_at_least(1), default=None,
                        help="optimiser steps per run (= optim.steps=N)")
    parser.add_argument("--report", action="store_true", help="aggregate what has finished; run nothing")
    parser.add_argument("--export", metavar="DEST", default=None,
                        help="run nothing; copy what the report reads of every evaluated run (settings, per-episode "
                             "logs, results, fine-tuning rounds; no checkpoint or dataset) to DEST/runs/<run key>/, "
                             "then report from there (--report --out DEST)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_device_argument(parser)
    parser.add_argument("--launcher", choices=("local", "submitit"), default="local",
                        help="local (default): on this machine, one run after another in this process, or up to "
                             "--jobs runs at once in worker processes of one torch thread each; submitit: every run "
                             "a SLURM job (pip install 'aed-rl[cluster]'). With --jobs > 1 or submitit this process "
                             "collects the datasets first and writes the report once every run has ended, and a "
                             "run that fails is reported while the others go on (exit 1)")
    parser.add_argument("--jobs", type=int_at_least(1), default=None,
                        help="runs at once: local, at most the usable cores (default 1: the sequential path); "
                             "submitit, the jobs of the array running at once (default: as many as SLURM gives)")
    parser.add_argument("--log-dir", default=None,
                        help="the launchers' logs (default OUT/logs): local --jobs > 1, one RUN-KEY.log per run "
                             "directory; submitit, its folder (job pickles and logs)")
    slurm = parser.add_argument_group("--launcher submitit")
    slurm.add_argument("--submitit-cluster", choices=("slurm", "local"), default=None,
                       help="slurm (default), or local: submitit runs the jobs on this machine, all at once "
                            "(to try a set-up)")
    slurm.add_argument("--slurm-partition", default=None, help="the partition (default: the cluster's)")
    slurm.add_argument("--slurm-time", type=int_at_least(1), default=None, metavar="MINUTES",
                       help="each job's time limit (default 720)")
    slurm.add_argument("--slurm-cpus", type=int_at_least(1), default=None, metavar="N",
                       help="cores per job, its torch threads (default 4)")
    slurm.add_argument("--slurm-gpus", type=int_at_least(0), default=None, metavar="N",
                       help="GPUs per job (default 0; with one, training runs on it)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="overrides of every run: training config keys, data.* and eval.*, after the "
                             "variants' own (profile=NAME: before them, a base the variants vary)")


def _launcher(args: argparse.Namespace, name: str):
    """The launcher the flags ask for (its jobs named ``name``); ``None``: one run after another in this
    process (the default)."""
    from aed_rl.experiments import ExperimentError, LocalLauncher, SubmititLauncher

    given = {flag: value for flag in _SUBMITIT_FLAGS  # read by the flag's argparse dest
             if (value := vars(args)[flag[2:].replace("-", "_")]) is not None}
    log_dir = args.log_dir or Path(args.out) / "logs"
    if args.launcher == "submitit":
        return SubmititLauncher(log_dir, jobs=args.jobs, name=f"aed-rl-{name}",
                                **{_SUBMITIT_FLAGS[flag]: value for flag, value in given.items()})
    if given:
        raise ExperimentError(f"{', '.join(given)}: settings of --launcher submitit, not of --launcher local")
    return None if args.jobs in (None, 1) else LocalLauncher(args.jobs, log_dir)


def run(args: argparse.Namespace) -> int:
    from aed_rl.experiments import ExperimentError, export_runs, load_experiment, report_dir, run_experiment

    try:
        spec = load_experiment(args.name)
        launcher = None if args.report or args.export else _launcher(args, spec.name)  # refused before anything runs
        if args.seeds:  # the report keeps the file's seeds: one seed's run does not replace their table
            spec = dataclasses.replace(spec, seeds=tuple(dict.fromkeys((*spec.seeds, *args.seeds))))
        overrides = [*args.overrides, *([f"optim.steps={args.steps}"] if args.steps else [])]
        if args.export:
            for path in export_runs(spec, args.out, args.export, overrides=overrides):
                print(path)
            return 0
        results = run_experiment(spec, args.out, only=args.only, seeds=args.seeds or (), overrides=overrides,
                                 report_only=args.report, progress=not args.no_progress, launcher=launcher,
                                 device=args.device)
    except ExperimentError as err:
        print(f"aed-rl experiment: {err}", file=sys.stderr)
        return 2
    print((report_dir(spec, args.out, overrides) / "results.md").read_text(), end="")
    failed = [f"{r['variant']} (seed {r['seed']})" for v in results["variants"].values() for r in v["runs"]
              if r["status"] == "failed"]
    if failed:
        print(f"aed-rl experiment: {len(failed)} run(s) failed: {', '.join(failed)}; their errors are in the "
              "report's Runs table", file=sys.stderr)
        return 1
    return 0
