"""What can best of N gain among the policy's own chunks? Evaluates a checkpoint with the simulator as the
judge (`aed_rl.analysis.lookahead_selection`): at each replanning N chunks are sampled, each one's executed
steps run from the saved simulator state, and the one collecting the most reward runs. With a fine-tuning
round's critics it also records how each ranks the same candidates against their true returns (the critics
do not act: runs with other critics replay the same decisions).

    python examples/experiments/lookahead_selection.py CHECKPOINT OUT_DIR [--critic NAME=ROUND/critic/critic.pt ...] \
        [--tasks mt10] [--episodes 20] [--n 16] [--noise-scale 1] [--max-steps 250] [--seed 0]

OUT_DIR is an evaluation directory (pair it with another evaluation of the same seed: `aed-rl compare`)
with `lookahead.json`, the decisions' statistics. It must be new: a killed run starts over.
"""
from __future__ import annotations

import argparse
import json

import torch

from aed_rl.analysis.lookahead_selection import lookahead_evaluation
from aed_rl.collectors import resolve_tasks
from aed_rl.finetuning.critic_training import acting_critic
from aed_rl.trainers import load_policy


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("out_dir")
    parser.add_argument("--critic", action="append", default=[], metavar="NAME=PATH",
                        help="a fine-tuning round's critic.pt whose ranking is recorded, under NAME (repeatable)")
    parser.add_argument("--tasks", default="mt10")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task")
    parser.add_argument("--n", type=int, default=16, help="candidates per replanning")
    parser.add_argument("--noise-scale", type=float, default=1.0,
                        help="initial noise scale of the candidates but the policy's own (candidate 0)")
    parser.add_argument("--max-steps", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    critics = {}
    for item in args.critic:
        name, sep, path = item.partition("=")
        if not sep or not name or "." in name or name in critics:
            parser.error(f"--critic {item!r}: expected NAME=PATH with a new NAME without dots")
        critics[name] = acting_critic(path)
    result = lookahead_evaluation(policy, resolve_tasks(args.tasks), args.episodes, args.out_dir, n=args.n,
                                  noise_scale=args.noise_scale, critics=critics, seed=args.seed, max_steps=args.max_steps,
                                  progress=not args.no_progress)
    print(f"success {100 * result['mean_success_rate']:.1f} % (best of {args.n} by a one-chunk lookahead)")
    print(json.dumps({k: v for k, v in result["lookahead"].items() if k != "tasks"}, indent=1))


if __name__ == "__main__":
    main()
