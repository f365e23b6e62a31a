"""The ``aed-rl`` command line.

Each sub-command lives in the package that owns it and registers itself here
through :data:`COMMANDS` (name -> ``(add_arguments, run)``), so this file stays a
thin dispatcher.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable

#: Set to 1 to see the traceback behind a refusal.
TRACEBACK_ENV = "AED_RL_TRACEBACK"

__all__ = ["main", "COMMANDS"]


def _info_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-gl", action="store_true", help="skip the rendering-backend probe")


def _info(args: argparse.Namespace) -> int:
    import tensordict
    import torch
    import torchrl

    import aed_rl
    from aed_rl.config import PRESETS

    print(f"aed_rl {aed_rl.__version__}  torch {torch.__version__}  torchrl {torchrl.__version__}  "
          f"tensordict {tensordict.__version__}")
    for name, cfg in PRESETS.items():
        print(f"preset {name:5s}: d_a={cfg.model_dim} d_v={cfg.video_dim} layers={cfg.layers} "
              f"N={cfg.dictionary_size} L={cfg.memory_queries} V={cfg.intervals} H={cfg.horizon}")
    if not args.no_gl:
        from aed_rl.collectors.rendering import RenderingUnavailableError, select_mujoco_gl

        try:
            print(f"MuJoCo rendering: MUJOCO_GL={select_mujoco_gl()}")
        except RenderingUnavailableError as err:
            print(err, file=sys.stderr)
            return 1
    return 0


def _collect_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.collectors.collection import add_collect_arguments

    add_collect_arguments(parser)


def _collect(args: argparse.Namespace) -> int:
    from aed_rl.collectors.collection import run_collect

    return run_collect(args)


def _train_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.trainers.train_cli import add_train_arguments

    add_train_arguments(parser)


def _train(args: argparse.Namespace) -> int:
    from aed_rl.trainers.train_cli import run_train

    return run_train(args)


def _eval_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.collectors._arguments import int_at_least
    from aed_rl.collectors.evaluation import EVAL_TASK_SET_SEED

    parser.add_argument("checkpoint", help="a checkpoint written by aed-rl training")
    parser.add_argument("--tasks", default=None,
                        help="task names or groups, comma separated (default: the checkpoint's training tasks)")
    parser.add_argument("--episodes", type=int_at_least(1), default=10, help="evaluation episodes per task")
    parser.add_argument("--out", default=None, help="results directory (default: eval/ beside the checkpoint)")
    parser.add_argument("--resume", action="store_true",
                        help="finish the interrupted evaluation in --out (same checkpoint and settings): its "
                             "finished episodes are kept, not rerun; without it, an --out holding episodes is refused")
    parser.add_argument("--videos", type=int_at_least(0), default=0, help="videos of the first N episodes of each task")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="evaluation seed")
    parser.add_argument("--task-set-seed", type=int_at_least(0), default=EVAL_TASK_SET_SEED,
                        help=f"Meta-World variation set (default {EVAL_TASK_SET_SEED}; collection uses 0)")
    parser.add_argument("--max-steps", type=int_at_least(1), default=None, help="step limit (default: the env's)")
    parser.add_argument("--execute-steps", type=int_at_least(1), default=None,
                        help="actions executed per predicted chunk before replanning (default: the training config's)")
    parser.add_argument("--euler-steps", type=int_at_least(1), default=None,
                        help="flow-matching Euler steps K per chunk (default: the training config's)")
    parser.add_argument("--workers", type=int_at_least(1), default=1, help="processes with one torch thread each")
    parser.add_argument("--threads", type=int_at_least(1), default=1,
                        help="torch threads in this process (default 1: batch-1 inference gains nothing from more, "
                             "and oversubscribed cores slow it down many times)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _eval(args: argparse.Namespace) -> int:
    import hashlib
    from pathlib import Path

    import torch

    from aed_rl.collectors.evaluation import evaluate
    from aed_rl.trainers import load_policy

    torch.set_num_threads(args.threads)
    policy_settings = {name: value for name, value in (("execute_steps", args.execute_steps),
                                                       ("steps", args.euler_steps)) if value is not None}
    policy = load_policy(args.checkpoint, **policy_settings)  # a foreign checkpoint, settings it does not take
    tasks = args.tasks
    if tasks is None:
        tasks = list(getattr(policy, "tasks", None) or [])
        if not tasks:
            raise ValueError(f"{args.checkpoint} records no training tasks; pass --tasks")
    out = Path(args.out) if args.out else Path(args.checkpoint).parent / "eval"
    with open(args.checkpoint, "rb") as f:  # which checkpoint: a resumed evaluation must be of the same one
        policy_settings["checkpoint_sha256"] = hashlib.file_digest(f, "sha256").hexdigest()
    evaluate(policy, tasks, args.episodes, out_dir=out, seed=args.seed, task_set_seed=args.task_set_seed,
             max_steps=args.max_steps, video_episodes=args.videos, workers=args.workers,
             progress=not args.no_progress, resume=args.resume, policy_settings=policy_settings,
             env_kwargs={"image_size": policy.image_size})  # load_policy records it
    print((out / "results.md").read_text(), end="")
    print(f"results: {out / 'results.json'}, {out / 'results.md'}")
    return 0


def _demo_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.demo import add_demo_arguments

    add_demo_arguments(parser)


def _demo(args: argparse.Namespace) -> int:
    from aed_rl.demo import run_demo_command

    return run_demo_command(args)


def _analyze_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.analysis.report import add_analyze_arguments

    add_analyze_arguments(parser)


def _analyze(args: argparse.Namespace) -> int:
    from aed_rl.analysis.report import run_analyze

    return run_analyze(args)


def _experiment_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.experiment import add_experiment_arguments

    add_experiment_arguments(parser)


def _experiment(args: argparse.Namespace) -> int:
    from aed_rl.experiment import run_experiment_command

    return run_experiment_command(args)


def _compare_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.analysis.significance import add_compare_arguments

    add_compare_arguments(parser)


def _compare(args: argparse.Namespace) -> int:
    from aed_rl.analysis.significance import run_compare

    return run_compare(args)


COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {
    "info": (_info_args, _info),
    "collect": (_collect_args, _collect),
    "train": (_train_args, _train),
    "eval": (_eval_args, _eval),
    "demo": (_demo_args, _demo),
    "analyze": (_analyze_args, _analyze),
    "experiment": (_experiment_args, _experiment),
    "compare": (_compare_args, _compare),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aed-rl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, _) in COMMANDS.items():
        add_arguments(sub.add_parser(name))
    args, extra = parser.parse_known_args(argv)
    # argparse takes positionals in one run, so `key=value` overrides after a flag
    # (`aed-rl experiment ablation --report optim.steps=10`) come back unparsed: they are overrides too.
    if extra and (not isinstance(getattr(args, "overrides", None), list)
                  or any(e.startswith("-") or "=" not in e for e in extra)):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if extra:
        args.overrides += extra
    return _run(args.command, COMMANDS[args.command][1], args)


def _run(command: str, run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run one sub-command; bad input (``ValueError``, a missing file), a full disk and a dead worker
    process end in one line on stderr naming the file, key or argument, with exit 2 (1 for a full disk
    or a dead worker), never a traceback (unless ``AED_RL_TRACEBACK=1``); anything else is a bug and raises."""
    try:
        return run(args)
    except Exception as err:
        refusal = _refusal(err)
        if refusal is None or os.environ.get(TRACEBACK_ENV) == "1":
            raise
        message, code = refusal
        print(f"aed-rl {command}: {message}", file=sys.stderr)
        return code


def _refusal(err: Exception) -> tuple[str, int] | None:
    """``(one-line message, exit code)`` for an error of the input or of the machine; ``None`` for a bug."""
    from aed_rl.collectors.workers import WorkerDied
    from aed_rl.files import DiskFull, disk_full_cause

    def one_line(e: BaseException) -> str:
        return str(e).strip().replace("\n", " ") or type(e).__name__

    if isinstance(err, (DiskFull, WorkerDied)):
        return one_line(err), 1
    if (full := disk_full_cause(err)) is not None:
        return f"disk full: {one_line(full)}", 1
    if isinstance(err, (ValueError, FileNotFoundError)):
        return one_line(err), 2
    return None


if __name__ == "__main__":
    sys.exit(main())
