"""Where do a checkpoint's failed Meta-World episodes end? Rolls each checkpoint out on the evaluation
episodes of the given tasks (the same episodes as `aed-rl eval` with the same seed) and prints, per
task, the successes and the median closest and final hand–goal and object–goal distances of the
failed episodes (`aed_rl.analysis.end_states`), with a top-view figure of the final hand positions.

    python examples/experiments/end_states.py CHECKPOINT [CHECKPOINT ...] \
        [--tasks reach-v3,push-v3,pick-place-v3] [--episodes 20] [--max-steps 250] [--out end_states.png]

With several checkpoints the figure gets one panel file each: `end_states_<i>.png`.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from aed_rl.analysis.end_states import end_state_table, end_states, plot_end_states
from aed_rl.trainers import load_policy


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    parser.add_argument("--out", default="end_states.png")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    for i, checkpoint in enumerate(args.checkpoints):
        policy = load_policy(checkpoint)
        states = end_states(policy, args.tasks.split(","), args.episodes, seed=args.seed, max_steps=args.max_steps,
                            image_size=policy.image_size, progress=not args.no_progress)
        figure = out if len(args.checkpoints) == 1 else out.with_name(f"{out.stem}_{i}{out.suffix}")
        plot_end_states(states, figure, title=f"final hand positions: {Path(checkpoint).parent.name}")
        print(f"## {checkpoint}\n\n{end_state_table(states)}\n\nfigure: {figure}\n")


if __name__ == "__main__":
    main()
