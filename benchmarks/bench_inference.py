"""Latency and peak memory of one action chunk (paper Table 4).

At a preset (default ``cpu``), batch 1, for K Euler steps in {1, 4, 10, 15},
with and without the AED prefix (``prefix="aed"`` vs ``"none"``, i.e. the
Fast-WAM baseline), with and without the K/V cache.

Latency: all configurations live in ONE process and are timed in rounds;
within a round every configuration runs one chunk, AED and no-AED back to
back (which goes first alternates between rounds), so a change of load on a
shared machine hits both sides of a ratio alike. The ratios the targets are
about (AED / no AED at the same K; K=15 / K=1) are taken per round and
summarised by their median and inter-quartile range; per-configuration
times by their median. Both wall time and the thread's CPU time
(``time.thread_time``) are recorded: with one thread and other jobs on the
machine, CPU time leaves out the time the process waits for a core, which is
the other jobs' doing, not the model's. Memory: each configuration once more in
a fresh subprocess, so its peak RSS (``ru_maxrss``) is its own, reported as
the peak above the process's RSS after building the model. FLOPs come from
``flop_counting.flop_counter`` (attention counted), also at the ``paper`` preset on the ``meta``
device. Also times the AED's CPU-side preprocessing (Eq. 2 aggregation +
FAST tokenization of one history). Prints Markdown tables:

    PYTHONPATH=. python benchmarks/bench_inference.py --threads 1
    PYTHONPATH=. python benchmarks/bench_inference.py --threads 1 --latent-tokens 128 32 --compile
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import time

import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel, FASTActionTokenizer, FlowMatchingSampler, aggregate_history
from flop_counting import flop_counter  # a sibling: benchmarks/ is the script's directory

D_F, D_S, C_Z, TEXT = 4, 39, 16, 384  # Meta-World actions/state, VAE channels, MiniLM width
PREFIXES = ("aed", "none")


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


def _model(cfg, prefix: str, latent_tokens: int) -> AEDWorldActionModel:
    torch.manual_seed(0)
    model = AEDWorldActionModel.from_config(cfg, action_dim=D_F, state_dim=D_S, latent_channels=C_Z,
                                            latent_tokens=latent_tokens, vocab_size=cfg.dictionary_size,
                                            text_dim=TEXT, prefix=prefix).eval()
    return model.requires_grad_(False)


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _quartiles(xs: list[float]) -> tuple[float, float, float]:
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return q[0], statistics.median(xs), q[2]


def _modes(args) -> list[str]:
    return ["cached"] + (["compiled"] if args.compile else []) + ["uncached"]


def latency(args) -> dict:
    """Per-round (wall, thread CPU) chunk times in ms of every (mode, K, prefix), in this process, interleaved."""
    torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    models = {p: _model(cfg, p, args.latent_tokens) for p in PREFIXES}
    td = _inputs(cfg, args.latent_tokens, cfg.dictionary_size).expand(args.batch).clone()
    samplers = {
        (mode, steps, p): FlowMatchingSampler(models[p], steps=steps, shift=cfg.tau_shift, cached=mode != "uncached",
                                              **({"compile": True} if mode == "compiled" else {}))
        for mode in _modes(args) for steps in args.steps for p in PREFIXES
    }
    for sampler in samplers.values():
        sampler.sample(td)  # warm-up
    times = {key: [] for key in samplers}
    for r in range(args.repeats):
        for mode in _modes(args):
            for steps in args.steps:
                for p in PREFIXES if r % 2 == 0 else PREFIXES[::-1]:
                    wall, cpu = time.perf_counter(), time.thread_time()
                    samplers[mode, steps, p].sample(td)
                    times[mode, steps, p].append(((time.perf_counter() - wall) * 1e3, (time.thread_time() - cpu) * 1e3))
    return times


def _memory_worker(config: dict, queue) -> None:
    torch.set_num_threads(config["threads"])
    cfg = get_preset(config["preset"])
    model = _model(cfg, config["prefix"], config["latent_tokens"])
    sampler = FlowMatchingSampler(model, steps=config["steps"], shift=cfg.tau_shift, cached=config["cached"])
    td = _inputs(cfg, config["latent_tokens"], cfg.dictionary_size).expand(config["batch"]).clone()
    sampler.sample(td)  # warm-up
    before = _rss_mib()
    for _ in range(3):
        sampler.sample(td)
    with flop_counter() as flops:
        sampler.sample(td)
    queue.put((max(_rss_mib() - before, 0.0), before, flops.get_total_flops() / 1e9))


def memory_and_flops(config: dict) -> tuple[float, float, float]:
    """(peak +MiB, RSS after build MiB, GFLOP) of one configuration, in a fresh process."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_memory_worker, args=(config, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def paper_flops(steps: int = 10) -> dict[str, float]:
    """GFLOP of one chunk at the ``paper`` preset, AED vs none, counted on the ``meta`` device."""
    cfg, out = get_preset("paper"), {}
    for prefix in PREFIXES:
        with torch.device("meta"):
            model = AEDWorldActionModel.from_config(cfg, action_dim=7, state_dim=8, latent_channels=48,
                                                    latent_tokens=392, vocab_size=cfg.dictionary_size,
                                                    text_dim=TEXT, prefix=prefix).eval().requires_grad_(False)
            sampler = FlowMatchingSampler(model, steps=steps, shift=cfg.tau_shift)
        td = _inputs(cfg, 392, cfg.dictionary_size, c_z=48, d_f=7, d_s=8).to("meta")
        with flop_counter() as flops:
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


def report(args, times: dict, mem: dict) -> dict:
    """Print the tables for one R; return the summary (for ``--json``)."""
    summary = {"R": args.latent_tokens, "load": os.getloadavg(), "rows": [], "ratios": []}
    print(f"\npreset={args.preset} R={args.latent_tokens} threads={args.threads} batch={args.batch}; "
          f"{args.repeats} interleaved rounds; load average {os.getloadavg()[0]:.2f}")
    print("| cache | K | AED ms CPU (wall) | no AED ms CPU (wall) | AED overhead, CPU [IQR] | AED overhead, wall [IQR] "
          "| AED GFLOP | no AED GFLOP | FLOP overhead | AED peak +MiB | no AED peak +MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for mode in _modes(args):
        cached = mode != "uncached"
        for steps in args.steps:
            a, n = times[mode, steps, "aed"], times[mode, steps, "none"]
            over = [_quartiles([100 * (x[j] / y[j] - 1) for x, y in zip(a, n)]) for j in (0, 1)]
            # memory and FLOPs are measured eagerly (a compiled chunk's FLOPs are the same)
            ma, mn = (mem.get((cached, steps, "aed")), mem.get((cached, steps, "none"))) if mode != "compiled" else (None, None)
            fl = f"{ma[2]:.3f} | {mn[2]:.3f} | {100 * (ma[2] / mn[2] - 1):+.1f} % | {ma[0]:.1f} | {mn[0]:.1f}" \
                if ma and mn else "— | — | — | — | —"
            med = {name: [statistics.median(t[j] for t in ts) for j in (0, 1)] for name, ts in (("a", a), ("n", n))}
            print(f"| {mode} | {steps} | {med['a'][1]:.1f} ({med['a'][0]:.1f}) | {med['n'][1]:.1f} ({med['n'][0]:.1f}) "
                  f"| **{over[1][1]:+.1f} %** [{over[1][0]:+.1f}, {over[1][2]:+.1f}] "
                  f"| {over[0][1]:+.1f} % [{over[0][0]:+.1f}, {over[0][2]:+.1f}] | {fl} |")
            summary["rows"].append(dict(mode=mode, K=steps, aed_ms=med["a"], none_ms=med["n"],
                                        overhead_cpu=over[1], overhead_wall=over[0]))
    first, last = min(args.steps), max(args.steps)
    for mode in _modes(args):
        for p in PREFIXES:
            r = [_quartiles([x[j] / y[j] for x, y in zip(times[mode, last, p], times[mode, first, p])]) for j in (0, 1)]
            print(f"{mode} {p}: latency(K={last}) / latency(K={first}) = **{r[1][1]:.2f}** CPU "
                  f"[IQR {r[1][0]:.2f}, {r[1][2]:.2f}], {r[0][1]:.2f} wall [IQR {r[0][0]:.2f}, {r[0][2]:.2f}]")
            summary["ratios"].append(dict(mode=mode, prefix=p, ratio_cpu=r[1], ratio_wall=r[0]))
    if mem:
        print(f"RSS after build (AED, cached, K={first}): {mem[True, first, 'aed'][1]:.0f} MiB")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--latent-tokens", type=int, nargs="+", default=[128],
                        help="R per frame: 128 = 8 x 16 latents of a 64 x 128 frame (default 3-stage VAE); "
                             "32 with a 4-stage VAE")
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 4, 10, 15])
    parser.add_argument("--repeats", type=int, default=30, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--compile", action="store_true",
                        help="also time FlowMatchingSampler(compile=True) (compiled before the timed rounds)")
    parser.add_argument("--no-memory", action="store_true", help="skip the per-configuration memory/FLOP processes")
    parser.add_argument("--json", help="also write the summary here")
    args = parser.parse_args()
    cfg = get_preset(args.preset)
    summaries = []
    for latent_tokens in args.latent_tokens:
        run = argparse.Namespace(**{**vars(args), "latent_tokens": latent_tokens})
        times = latency(run)
        mem = {} if args.no_memory else {
            (cached, steps, p): memory_and_flops(dict(preset=args.preset, latent_tokens=latent_tokens,
                                                      threads=args.threads, batch=args.batch, cached=cached,
                                                      steps=steps, prefix=p))
            for cached in (True, False) for steps in args.steps for p in PREFIXES
        }
        summaries.append(report(run, times, mem))
    print(f"\nAED preprocessing (aggregate + FAST encode, one history): {tokenization_ms(cfg, args.threads):.2f} ms")
    if not args.no_memory:
        flops = paper_flops()
        print(f"paper preset, K=10, cached: AED {flops['aed']:.0f} GFLOP vs none {flops['none']:.0f} GFLOP "
              f"({100 * (flops['aed'] / flops['none'] - 1):+.2f} %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summaries, f)


if __name__ == "__main__":
    main()
