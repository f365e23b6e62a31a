"""Latency of best-of-N acting (issue 24): one chunk of the flow policy alone (N = 1) against the best of N
chunks scored by a chunk critic, at a preset (default ``cpu``), K Euler steps, batch 1 and 4.

Every configuration lives in one process and is timed in interleaved rounds (each round runs every N once,
in an order that rotates), so a change of load on the shared machine hits every N alike; the ratio to N = 1 is
taken per round and summarised by its median and inter-quartile range. Times are the thread's CPU time
(``time.thread_time``; one thread). The critic is :class:`~aed_rl.modules.ChunkCritic` with 2 members of 256
units over the observation the model reads (R latent tokens of c_z channels, the state, one 384-wide
instruction token) and the executed ``n`` actions. Prints a Markdown table:

    PYTHONPATH=. python benchmarks/bench_best_of_n.py --threads 1
"""
from __future__ import annotations

import argparse
import time

import torch

from aed_rl.config import get_preset
from aed_rl.modules import BestOfNPlanner, ChunkCritic, FlowMatchingSampler
from benchmarks.bench_inference import C_Z, D_F, D_S, TEXT, _inputs, _model, _quartiles


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--latent-tokens", type=int, default=32, help="R (32: the cpu preset's 4-stage VAE)")
    parser.add_argument("--steps", type=int, default=10, help="K")
    parser.add_argument("--execute", type=int, default=8, help="n, the actions the critic scores")
    parser.add_argument("--n", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    model = _model(cfg, "aed", args.latent_tokens)
    sampler = FlowMatchingSampler(model, steps=args.steps)
    torch.manual_seed(0)
    critic = ChunkCritic(latent_tokens=args.latent_tokens, latent_channels=C_Z, state_dim=D_S, text_tokens=1,
                         text_dim=TEXT, action_dim=D_F, chunk_steps=args.execute).eval().requires_grad_(False)
    planners = {n: BestOfNPlanner(sampler, critic, n=n) for n in args.n}
    print(f"{args.preset} preset, R={args.latent_tokens}, K={args.steps}, critic over n={args.execute} actions, "
          f"{args.threads} thread(s), {args.rounds} rounds, CPU time per chunk")
    print("| batch | N | ms per chunk (median [IQR]) | / N = 1 (median [IQR]) |\n|---|---|---|---|")
    for batch in args.batch:
        td = _inputs(cfg, args.latent_tokens, cfg.dictionary_size).expand(batch).clone()
        for planner in planners.values():  # warm-up
            planner.sample(td)
        times = {n: [] for n in planners}
        for r in range(args.rounds):
            order = list(planners)[r % len(planners):] + list(planners)[:r % len(planners)]
            for n in order:
                start = time.thread_time()
                planners[n].sample(td)
                times[n].append(time.thread_time() - start)
        base = times[min(planners)]
        for n, ts in times.items():
            q1, median, q3 = _quartiles([1e3 * t for t in ts])
            r1, ratio, r3 = _quartiles([t / b for t, b in zip(ts, base)])
            print(f"| {batch} | {n} | {median:.1f} [{q1:.1f}, {q3:.1f}] | {ratio:.2f} [{r1:.2f}, {r3:.2f}] |",
                  flush=True)


if __name__ == "__main__":
    main()
