"""Encode/decode throughput of the FAST tokenizer at the paper's shapes.

The paper tokenizes aggregated endpoints: 32 past 7-D actions -> 8 endpoints
of 7 dims each, at most 32 tokens, a 2,048-entry dictionary. Two kinds of
input are timed:

- ``smooth``: endpoints aggregated from smooth random trajectories (what real
  robot histories look like: many endpoints repeat after quantisation);
- ``uniform``: i.i.d. uniform endpoints, nearly all distinct (worst case for
  the per-distinct-sequence BPE pass).

Also the Tok->Agg ablation shape (4-step, 7-D chunks). Run on one core:

    python benchmarks/bench_tokenizer.py            # prints a Markdown table
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("RAYON_NUM_THREADS", "1")  # tokenizers' thread pool: one core

import numpy as np
import torch

from aed_rl.modules import FASTActionTokenizer, aggregate_history

ARM_MASK = [True] * 6 + [False]  # 6 arm dims + gripper (the paper's 7-D actions)


def smooth_histories(n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n, 32, 7]`` histories: low-frequency arm deltas, piecewise gripper."""
    t = np.linspace(0, 1, 32)[None, :, None]
    freq = rng.uniform(0.2, 1.5, size=(n, 1, 6))
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1, 6))
    arm = 0.3 * np.sin(2 * np.pi * freq * t + phase)
    grip = np.where(t[..., 0] < rng.uniform(0, 1, size=(n, 1)), -1.0, 1.0)[..., None]
    return np.concatenate([arm, grip], axis=-1)


def timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=8192, help="history windows per batch (x8 endpoints)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)

    histories = torch.from_numpy(smooth_histories(args.windows, rng))
    smooth = aggregate_history(histories, ARM_MASK, intervals=8).reshape(-1, 7)     # [N, 7]
    uniform = torch.from_numpy(rng.uniform(-1, 1, size=smooth.shape))
    chunks = histories.reshape(-1, 4, 7)                                            # Tok->Agg
    fit_smooth = FASTActionTokenizer.fit(smooth, vocab_size=2048, max_tokens=32)
    fit_uniform = FASTActionTokenizer.fit(uniform, vocab_size=2048, max_tokens=32)
    fit_chunks = FASTActionTokenizer.fit(chunks, vocab_size=2048, max_tokens=32)

    print(f"torch threads 1, RAYON_NUM_THREADS={os.environ['RAYON_NUM_THREADS']}, "
          f"best of {args.repeats}\n")
    print("| input | shape | vocab | distinct | tokens/seq | encode /s | decode /s | decode ok |")
    print("|---|---|---|---|---|---|---|---|")
    for name, tok, data in (("smooth endpoints", fit_smooth, smooth),
                            ("uniform endpoints", fit_uniform, uniform),
                            ("Tok->Agg 4x7 chunks", fit_chunks, chunks)):
        ids, mask = tok.encode(data)
        decoded, ok = tok.decode(ids, mask)
        distinct = len(np.unique(ids.numpy(), axis=0))
        t_enc = timeit(lambda: tok.encode(data), args.repeats)
        t_dec = timeit(lambda: tok.decode(ids, mask), args.repeats)
        n = data.shape[0]
        print(f"| {name} | {list(data.shape)} | {tok.vocab_size} | {distinct} | "
              f"{mask.sum(-1).float().mean():.2f} | {n / t_enc:,.0f} | {n / t_dec:,.0f} | "
              f"{ok.float().mean():.3f} |")


if __name__ == "__main__":
    main()
