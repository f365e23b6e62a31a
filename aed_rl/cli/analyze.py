"""Analyse a trained checkpoint: dictionary retrieval, skill similarity, composition, reconstructions.

    aed-rl analyze CHECKPOINT [--config FILE] [key=value ...] [--flags]

The settings are :class:`~aed_rl.analysis.report.AnalyzeConfig`'s keys (listed below): their defaults, then
``--config FILE``, then ``key=value`` overrides, then the flags given.
"""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments", "run"]

#: The config keys that a flag of the same name sets too (``--no-figures``: ``figures=false``).
FLAGS = ("dataset", "out", "windows_per_task", "top_ids", "skill_families", "seed", "batch_size", "threads")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.analysis.report import AnalyzeConfig
    from aed_rl.cli.config_file import add_config_arguments

    parser.add_argument("checkpoint", help="a checkpoint written by aed-rl training")
    add_config_arguments(parser, AnalyzeConfig())
    parser.add_argument("--dataset", default=None, help="the demonstration dataset (default: the training one)")
    parser.add_argument("--out", default=None, help="results directory (default: analysis/ beside the checkpoint)")
    parser.add_argument("--windows-per-task", type=int, default=None,
                        help="windows per task through the model (similarity, composition; 32)")
    parser.add_argument("--top-ids", type=int, default=None, help="most shared dictionary ids in the heat map (20)")
    parser.add_argument("--skill-families", default=None,
                        help="TASK=FAMILY,... for tasks that are not Meta-World names (families: reach, pick, "
                             "push, pull)")
    parser.add_argument("--seed", type=int, default=None, help="window choice and flow-matching noise (0)")
    parser.add_argument("--batch-size", type=int, default=None, help="windows per model forward (64)")
    parser.add_argument("--no-figures", action="store_true", help="JSON and Markdown only (no PNGs)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (0: torch's default)")


def run(args: argparse.Namespace) -> int:
    import torch

    from aed_rl.analysis.report import AnalyzeConfig, parse_families, run_analyses
    from aed_rl.cli.config_file import command_config

    if args.threads is not None and args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
    flags = {key: getattr(args, key) for key in FLAGS}
    cfg = command_config(AnalyzeConfig, args, {**flags, "figures": False if args.no_figures else None})
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    report = run_analyses(args.checkpoint, dataset=cfg.dataset or None, out=cfg.out or None,
                          windows_per_task=cfg.windows_per_task, top_ids=cfg.top_ids,
                          families=parse_families(cfg.skill_families or None), seed=cfg.seed,
                          batch_size=cfg.batch_size, figures=cfg.figures)
    out = Path(report["out"])
    skipped = [name for name in ("retrieval", "similarity", "composition") if "skipped" in report[name]]
    print(f"analysis: {out / 'analysis.md'}, {out / 'analysis.json'}"
          + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
    return 0
