"""Evaluation throughput: env steps per second of ``evaluate``, rendering included.

Two policies — the scripted experts and an untrained :class:`AEDPolicy` at a
preset (default ``cpu``, built with ``AEDWorldActionModel.from_config``, K=10
Euler steps, replanning every 10 steps) — each evaluated in this process
(1 and 2 torch threads) and in 2 worker processes (1 thread each). Wall time
includes building the envs (and, for workers, spawning them). Prints a
Markdown table:

    PYTHONPATH=. python benchmarks/bench_eval.py [--tasks reach-v3,drawer-close-v3] [--episodes 4] [--max-steps 100]
        [--policies expert,aed]
"""
from __future__ import annotations

import argparse

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch

from aed_rl.collectors import make_env, make_expert, resolve_tasks
from aed_rl.collectors.evaluation import evaluate
from aed_rl.config import get_preset
from aed_rl.keys import STATE_KEY
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)


def untrained_policy(preset: str, task: str) -> AEDPolicy:
    """An ``AEDPolicy`` with random weights at ``preset`` for ``task``'s env (4-D actions)."""
    torch.manual_seed(0)
    cfg = get_preset(preset)
    vae = ConvVideoVAE(cfg.image_size, latent_channels=16).freeze()
    tok = FASTActionTokenizer.fit(torch.rand(4000, 4) * 2 - 1, vocab_size=cfg.dictionary_size,
                                  max_tokens=cfg.max_tokens)
    env = make_env(task, image_size=cfg.image_size, max_steps=1)
    state_dim = env.observation_spec[STATE_KEY].shape[-1]
    env.close()
    model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=state_dim, latent_channels=16,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=64)
    aggregator = HistoryActionAggregator([True] * 3 + [False], cfg.intervals)
    return AEDPolicy(model, vae=vae, tokenizer=tok, aggregator=aggregator,
                     instruction_encoder=HashingInstructionEncoder(embed_dim=64), history=cfg.history,
                     execute_steps=cfg.execute_steps, steps=cfg.euler_steps, action_low=-torch.ones(4),
                     action_high=torch.ones(4))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="reach-v3,drawer-close-v3")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per task")
    parser.add_argument("--max-steps", type=int, default=100, help="step limit (the untrained policy never succeeds)")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--policies", default="expert,aed", help="which policies: expert, aed or both")
    args = parser.parse_args()
    tasks = resolve_tasks(args.tasks)
    cfg = get_preset(args.preset)
    chosen = args.policies.split(",")
    policies = {}
    if "expert" in chosen:
        policies["scripted expert"] = make_expert
    if "aed" in chosen:
        policies[f"untrained AEDPolicy ({args.preset})"] = untrained_policy(args.preset, tasks[0])
    runs = [("in-process, 1 thread", 1, 1), ("in-process, 2 threads", 1, 2), ("2 workers x 1 thread", 2, 1)]
    print(f"tasks={','.join(tasks)} episodes/task={args.episodes} max_steps={args.max_steps} "
          f"image=2x{cfg.image_size}^2")
    print("| policy | run | env steps | seconds | env steps/s | success |")
    print("|---|---|---|---|---|---|")
    for name, policy in policies.items():
        for label, workers, threads in runs:
            torch.set_num_threads(threads)
            out = evaluate(policy, tasks, args.episodes, max_steps=args.max_steps, workers=workers, progress=False,
                           env_kwargs={"image_size": cfg.image_size})
            print(f"| {name} | {label} | {out['env_steps']} | {out['seconds']:.1f} | "
                  f"{out['env_steps_per_second']:.1f} | {100 * out['mean_success_rate']:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
