"""Fine-tune a trained checkpoint online: DAgger with the scripted expert, or its control (more demos), or
from reward alone (a chunk critic choosing the best of N chunks, distilled into the policy).

    aed-rl finetune --config dagger checkpoint=RUN/checkpoint.pt
    aed-rl finetune --config dagger checkpoint=RUN/checkpoint.pt rounds=2 gate.mode=hg gate.threshold=0.3
    aed-rl finetune --config more_demos checkpoint=RUN/checkpoint.pt budget_from=RUN/finetune-dagger
    aed-rl finetune --config critic checkpoint=RUN/checkpoint.pt critic.n=16 critic.reward=dense

Rerun the same command after a kill: finished rounds are kept, the current one continues.
Writes OUT/round-N/{data,train,eval,round.json} (the critic's also critic/ and eval-best-of-n/) and
OUT/rounds.{md,json,png} (OUT: out_dir, default RUN/finetune-<method>).
"""
from __future__ import annotations

import argparse
import sys

from aed_rl.cli.device_flag import add_device_argument, with_device


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="dagger",
                        help="a shipped fine-tuning config (dagger, more_demos) or a path to a TOML file")
    add_device_argument(parser)
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. checkpoint=runs/x/checkpoint.pt rounds=2 train.steps=500")


def run(args: argparse.Namespace) -> int:
    from aed_rl.configs import FINETUNE_DIR, find_config
    from aed_rl.finetuning import FinetuneConfig, finetune
    from aed_rl.trainers.overrides import load_config

    try:
        cfg = load_config(FinetuneConfig, find_config(args.config, FINETUNE_DIR, what="fine-tuning config"),
                          with_device(args.overrides, args.device))
    except TypeError as err:
        print(f"aed-rl finetune: {err}", file=sys.stderr)
        return 2
    result = finetune(cfg)
    print(open(f"{result['out_dir']}/rounds.md").read(), end="")
    print(f"rounds: {result['out_dir']}/rounds.md, rounds.json, rounds.png")
    return 0
