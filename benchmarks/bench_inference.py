"""Latency and peak memory of one action chunk (paper Tab. latency; DESIGN.md Sec. 1).

At a preset (default ``cpu``), batch 1, for K Euler steps in {1, 4, 10, 15},
with and without the AED prefix (``prefix="aed"`` vs ``"none"``, i.e. the
Fast-WAM baseline), with and without the K/V cache. Each configuration runs
in a fresh subprocess so its peak RSS (``ru_maxrss``) is its own; memory is
reported as the peak above the process's RSS after building the model.
Latency is the best (and the median) of ``--repeats`` chunks after a warm-up;
FLOPs are counted with ``torch.utils.flop_counter``, also at the ``paper``
preset on the ``meta`` device. Also times
the AED's CPU-side preprocessing (Eq. 1 aggregation + FAST tokenization of
one history). Prints a Markdown table:

    PYTHONPATH=. python benchmarks/bench_inference.py --threads 1
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import time

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel, FASTActionTokenizer, FlowMatchingSampler, aggregate_history

D_F, D_S, C_Z, TEXT = 4, 39, 16, 384  # Meta-World actions/state, VAE channels, MiniLM width


def _inputs(cfg, latent_tokens: int, vocab: int, *, c_z: int = C_Z, d_f: int = D_F, d_s: int = D_S) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    V, M = cfg.intervals, cfg.max_tokens
    mask = torch.arange(M).expand(1, V, M) < 4  # ~4 FAST ids per endpoint, as measured on smooth histories
    return TensorDict(
        {
            K.HISTORY_LATENT_KEY: torch.randn(1, V + 1, latent_tokens, c_z, generator=g),
            K.STATE_KEY: torch.randn(1, d_s, generator=g),
            K.INSTRUCTION_EMBEDDING_KEY: torch.randn(1, 1, TEXT, generator=g),
            K.TOKEN_IDS_KEY: torch.randint(0, vocab, (1, V, M), generator=g).masked_fill(~mask, vocab),
            K.TOKEN_MASK_KEY: mask,
        },
        batch_size=[1],
    )


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _worker(args: dict, queue) -> None:
    torch.set_num_threads(args["threads"])
    cfg = get_preset(args["preset"])
    torch.manual_seed(0)
    model = AEDWorldActionModel.from_config(cfg, action_dim=D_F, state_dim=D_S, latent_channels=C_Z,
                                            latent_tokens=args["latent_tokens"], vocab_size=cfg.dictionary_size,
                                            text_dim=TEXT, prefix=args["prefix"]).eval()
    model.requires_grad_(False)
    sampler = FlowMatchingSampler(model, steps=args["steps"], shift=cfg.tau_shift, cached=args["cached"])
    td = _inputs(cfg, args["latent_tokens"], cfg.dictionary_size).expand(args["batch"]).clone()
    sampler.sample(td)  # warm-up
    before = _rss_mib()
    times = []
    for _ in range(args["repeats"]):
        start = time.perf_counter()
        sampler.sample(td)
        times.append(time.perf_counter() - start)
    with FlopCounterMode(display=False) as flops:
        sampler.sample(td)
    # best of N: the machine is shared, and other jobs only ever add time
    queue.put((min(times) * 1e3, statistics.median(times) * 1e3, max(_rss_mib() - before, 0.0), before,
               flops.get_total_flops() / 1e9))


def run(config: dict) -> tuple[float, float, float, float, float]:
    """(best ms, median ms, peak +MiB, RSS after build MiB, GFLOP) of one configuration, in a fresh process."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_worker, args=(config, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def paper_flops(steps: int = 10) -> dict[str, float]:
    """GFLOP of one chunk at the ``paper`` preset, AED vs none, counted on the ``meta`` device."""
    cfg, out = get_preset("paper"), {}
    for prefix in ("aed", "none"):
        with torch.device("meta"):
            model = AEDWorldActionModel.from_config(cfg, action_dim=7, state_dim=8, latent_channels=48,
                                                    latent_tokens=392, vocab_size=cfg.dictionary_size,
                                                    text_dim=TEXT, prefix=prefix).eval().requires_grad_(False)
            sampler = FlowMatchingSampler(model, steps=steps, shift=cfg.tau_shift)
        td = _inputs(cfg, 392, cfg.dictionary_size, c_z=48, d_f=7, d_s=8).to("meta")
        with FlopCounterMode(display=False) as flops:
            sampler.sample(td)
        out[prefix] = flops.get_total_flops() / 1e9
    return out


def tokenization_ms(cfg, threads: int) -> float:
    torch.set_num_threads(threads)
    tok = FASTActionTokenizer.fit(torch.rand(4000, D_F) * 2 - 1, vocab_size=cfg.dictionary_size, max_tokens=cfg.max_tokens)
    history = torch.randn(1, cfg.history, D_F) * 0.1
    times = []
    for _ in range(50):
        start = time.perf_counter()
        tok.encode(aggregate_history(history, [True, True, True, False], cfg.intervals))
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--latent-tokens", type=int, default=128, help="R: 8 x 16 latents of a 64 x 128 frame")
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 4, 10, 15])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=1)
    args = parser.parse_args()
    cfg = get_preset(args.preset)
    base = dict(preset=args.preset, latent_tokens=args.latent_tokens, repeats=args.repeats, threads=args.threads,
                batch=args.batch)
    results = {}
    for cached in (True, False):
        for steps in args.steps:
            for prefix in ("aed", "none"):
                results[cached, prefix, steps] = run({**base, "cached": cached, "prefix": prefix, "steps": steps})

    print(f"preset={args.preset} R={args.latent_tokens} threads={args.threads} batch={args.batch} "
          f"best of {args.repeats} (median in brackets)")
    print("| cache | K | AED ms | no AED ms | AED overhead (best) | AED GFLOP | no AED GFLOP | FLOP overhead "
          "| AED peak +MiB | no AED peak +MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cached in (True, False):
        for steps in args.steps:
            a, n = results[cached, "aed", steps], results[cached, "none", steps]
            print(f"| {'cached' if cached else 'uncached'} | {steps} | {a[0]:.1f} ({a[1]:.1f}) | {n[0]:.1f} ({n[1]:.1f}) "
                  f"| {100 * (a[0] / n[0] - 1):+.1f} % | {a[4]:.3f} | {n[4]:.3f} | {100 * (a[4] / n[4] - 1):+.1f} % "
                  f"| {a[2]:.1f} | {n[2]:.1f} |")
    first, last = min(args.steps), max(args.steps)
    for cached in (True, False):
        for prefix in ("aed", "none"):
            ratio = results[cached, prefix, last][0] / results[cached, prefix, first][0]
            print(f"{'cached' if cached else 'uncached'} {prefix}: latency(K={last}) / latency(K={first}) = {ratio:.2f}")
    print(f"RSS after build (AED, cached, K={first}): {results[True, 'aed', first][3]:.0f} MiB")
    print(f"AED preprocessing (aggregate + FAST encode, one history): {tokenization_ms(cfg, args.threads):.2f} ms")
    flops = paper_flops()
    print(f"paper preset, K=10, cached: AED {flops['aed']:.0f} GFLOP vs none {flops['none']:.0f} GFLOP "
          f"({100 * (flops['aed'] / flops['none'] - 1):+.2f} %)")


if __name__ == "__main__":
    main()
