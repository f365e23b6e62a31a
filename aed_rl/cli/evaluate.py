"""Evaluate a trained checkpoint on unseen task variations and print its success table.

    aed-rl eval CHECKPOINT [--config FILE] [key=value ...] [--flags]

The settings are :class:`~aed_rl.trainers.configuration.EvalConfig`'s keys (listed below): their defaults, then
the ``[eval]`` table of the training config the checkpoint was trained with, then ``--config FILE``, then
``key=value`` overrides, then the flags given (``--episodes 20`` wins over ``episodes=5``).
"""
from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]

#: The config keys that a flag sets too (``--task-set-seed``: ``task_set_seed``).
FLAGS = ("tasks", "episodes", "videos", "seed", "task_set_seed", "max_steps", "execute_steps", "euler_steps",
         "workers", "envs", "threads")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.cli.config_file import add_config_arguments
    from aed_rl.cli.device_flag import add_device_argument
    from aed_rl.collectors._arguments import int_at_least
    from aed_rl.collectors.evaluation import DEFAULT_ENVS, EVAL_TASK_SET_SEED
    from aed_rl.trainers.configuration import EvalConfig

    parser.add_argument("checkpoint", help="a checkpoint written by aed-rl training")
    add_config_arguments(parser, EvalConfig())
    parser.add_argument("--tasks", default=None,
                        help="task names or groups, comma separated (default: the checkpoint's training tasks)")
    parser.add_argument("--episodes", type=int_at_least(1), default=None, help="evaluation episodes per task (10)")
    parser.add_argument("--out", default=None, help="results directory (default: eval/ beside the checkpoint)")
    parser.add_argument("--resume", action="store_true",
                        help="finish the interrupted evaluation in --out (same checkpoint and settings): its "
                             "finished episodes are kept, not rerun; without it, an --out holding episodes is refused")
    parser.add_argument("--reuse", action="append", default=[], metavar="DIR",
                        help="an earlier evaluation of this checkpoint (repeatable): a new sequential evaluation "
                             "(--envs 1) takes the episodes it ran under the same settings (its log names the "
                             "checkpoint's SHA-256: another checkpoint's are never taken)")
    parser.add_argument("--videos", type=int_at_least(0), default=None,
                        help="videos of the first N episodes of each task (0)")
    parser.add_argument("--seed", type=int_at_least(0), default=None, help="evaluation seed (0)")
    parser.add_argument("--task-set-seed", type=int_at_least(0), default=None,
                        help=f"Meta-World variation set (default {EVAL_TASK_SET_SEED}; collection uses 0)")
    parser.add_argument("--max-steps", type=int_at_least(1), default=None, help="step limit (default: the env's)")
    parser.add_argument("--execute-steps", type=int_at_least(1), default=None,
                        help="actions executed per predicted chunk before replanning (default: the training config's)")
    parser.add_argument("--euler-steps", type=int_at_least(1), default=None,
                        help="flow-matching Euler steps K per chunk (default: the training config's)")
    parser.add_argument("--workers", type=int_at_least(1), default=None,
                        help="processes with one torch thread each, each stepping --envs envs (1)")
    parser.add_argument("--envs", type=int_at_least(1), default=None,
                        help=f"envs of one task stepped in lockstep per process, one policy call per step for all "
                             f"(default {DEFAULT_ENVS}, measured fastest per step in docs/benchmarks.md, 'Batched "
                             "evaluation'; 1: the sequential path); results are reproducible for a fixed --envs")
    parser.add_argument("--threads", type=int_at_least(1), default=None,
                        help="torch threads in this process (default 1: small inference batches gain little from more, "
                             "and oversubscribed cores slow it down many times)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_device_argument(parser, default="auto")


def run(args: argparse.Namespace) -> int:
    import hashlib
    from pathlib import Path

    import torch

    from aed_rl.cli.config_file import command_config
    from aed_rl.collectors.evaluation import evaluate
    from aed_rl.devices import resolve_device
    from aed_rl.trainers import load_checkpoint, load_policy
    from aed_rl.trainers.configuration import EvalConfig
    from aed_rl.trainers.overrides import config_from_dict
    from aed_rl.trainers.run_logging import log_evaluation

    resolve_device(args.device)  # a missing GPU is refused before the checkpoint loads
    state = load_checkpoint(args.checkpoint)
    trained = state.get("config", {}).get("eval")  # the run's [eval] table
    flags = {key: getattr(args, key) for key in FLAGS}
    if flags["tasks"] is not None:
        flags["tasks"] = tuple(name.strip() for name in flags["tasks"].split(",") if name.strip())
    cfg = command_config(EvalConfig, args, flags,
                         base=None if trained is None else config_from_dict(EvalConfig, trained, "eval"))
    torch.set_num_threads(cfg.threads)
    policy_settings = {name: value for name, value in (("execute_steps", cfg.execute_steps),
                                                       ("steps", cfg.euler_steps)) if value is not None}
    # a foreign checkpoint, or settings it does not take, are refused here
    policy = load_policy(args.checkpoint, state=state, **policy_settings)
    tasks = list(cfg.tasks) if cfg.tasks or flags["tasks"] is not None else None
    if tasks is None:
        tasks = list(getattr(policy, "tasks", None) or [])
        if not tasks:
            raise ValueError(f"{args.checkpoint} records no training tasks; pass --tasks")
    out = Path(args.out) if args.out else Path(args.checkpoint).parent / "eval"
    with open(args.checkpoint, "rb") as f:  # which checkpoint: a resumed evaluation must be of the same one
        policy_settings["checkpoint_sha256"] = hashlib.file_digest(f, "sha256").hexdigest()
    summary = evaluate(policy, tasks, cfg.episodes, out_dir=out, seed=cfg.seed, task_set_seed=cfg.task_set_seed,
             max_steps=cfg.max_steps, video_episodes=cfg.videos, workers=cfg.workers, envs=cfg.envs,
             progress=not args.no_progress, resume=args.resume, policy_settings=policy_settings, reuse=args.reuse,
             env_kwargs={"image_size": policy.image_size},  # load_policy records it
             device=args.device)
    log_evaluation(args.checkpoint, summary, state)  # to the tracker the run trained with
    print((out / "results.md").read_text(), end="")
    print(f"results: {out / 'results.json'}, {out / 'results.md'}")
    return 0