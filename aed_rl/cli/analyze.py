"""Analyse a trained checkpoint: dictionary retrieval, skill similarity, composition, reconstructions."""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a checkpoint written by aed-rl training")
    parser.add_argument("--dataset", default=None, help="the demonstration dataset (default: the training one)")
    parser.add_argument("--out", default=None, help="results directory (default: analysis/ beside the checkpoint)")
    parser.add_argument("--windows-per-task", type=int, default=32,
                        help="windows per task through the model (similarity, composition)")
    parser.add_argument("--top-ids", type=int, default=20, help="most shared dictionary ids in the heat map")
    parser.add_argument("--skill-families", default=None,
                        help="TASK=FAMILY,... for tasks that are not Meta-World names (families: reach, pick, "
                             "push, pull)")
    parser.add_argument("--seed", type=int, default=0, help="window choice and flow-matching noise")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per model forward")
    parser.add_argument("--no-figures", action="store_true", help="JSON and Markdown only (no PNGs)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")


def run(args: argparse.Namespace) -> int:
    import torch

    from aed_rl.analysis.report import parse_families, run_analyses

    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    report = run_analyses(args.checkpoint, dataset=args.dataset, out=args.out,
                          windows_per_task=args.windows_per_task, top_ids=args.top_ids,
                          families=parse_families(args.skill_families), seed=args.seed, batch_size=args.batch_size,
                          figures=not args.no_figures)
    out = Path(report["out"])
    skipped = [name for name in ("retrieval", "similarity", "composition") if "skipped" in report[name]]
    print(f"analysis: {out / 'analysis.md'}, {out / 'analysis.json'}"
          + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
    return 0
