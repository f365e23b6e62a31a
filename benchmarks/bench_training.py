"""Training throughput of the world model, fed by the real replay buffer (issue 6, "Speed").

For a config (default: the ``cpu`` preset, V=8, H=32, R=32 latent tokens per
frame; ``--demo``: the demo's model) on a synthetic dataset in the real
on-disk format, after the (cached) stages: samples/s of full training steps
(``buffer.sample()`` + forward + backward + AdamW), the share of a step spent
waiting on data, the achieved FLOP/s of a step (``flop_counting.flop_counter``: attention counted) as a
share of the fp32 matmul peak measured in the same run, MT on vs off, and
bf16 autocast vs fp32. Prints a Markdown table:

    PYTHONPATH=. python benchmarks/bench_training.py --threads 2

``--profile``: instead, where a step's time goes (``torch.profiler``, 5 steps of the fp32 FM + MT setting):
the self CPU time of the top ops, and their shares grouped as matmul / attention / elementwise and
copies / norms and activations / optimiser / the rest.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from aed_rl.data import write_synthetic_dataset
from aed_rl.demo import demo_config
from aed_rl.objectives import make_aed_loss
from aed_rl.trainers import FeatureConfig, TrainConfig, VAEConfig, make_training_buffer, make_window_sampler
from aed_rl.trainers import make_optimizer, prepare_stages, train_step
from aed_rl.trainers.deployment import build_world_model, model_dims
from aed_rl.trainers.training_buffer import state_normalizer
from flop_counting import flop_counter  # a sibling: benchmarks/ is the script's directory


def matmul_peak(dtype: torch.dtype, n: int = 1024, repeats: int = 10) -> float:
    """Best FLOP/s of an ``n x n`` matmul."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


def measure(cfg: TrainConfig, dataset, prepared, *, steps: int, bf16: bool) -> dict:
    """samples/s, data-wait share and FLOP/s of ``steps`` training steps (after 2 warm-up steps)."""
    torch.manual_seed(0)
    sampler = make_window_sampler(dataset, cfg, prepared, state_normalizer(dataset))
    buffer = make_training_buffer(dataset, sampler, cfg.optim.batch_size)
    transition = cfg.loss_config().transition
    dims = model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions,
                      prepared.tokenizer.vocab_size, transition)
    model = build_world_model(dataclasses.asdict(cfg.model_config()), cfg.model_switches(), dims)
    loss = make_aed_loss(model, cfg.loss_config())
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=1e-4)  # fused, as training uses
    for _ in range(2):
        train_step(loss, buffer.sample(), optimizer, params, bf16=bf16)
    with flop_counter() as counter:
        train_step(loss, buffer.sample(), optimizer, params, bf16=bf16)
    wait = compute = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = buffer.sample()
        t1 = time.perf_counter()
        train_step(loss, batch, optimizer, params, bf16=bf16)
        t2 = time.perf_counter()
        wait, compute = wait + t1 - t0, compute + t2 - t1
    total = wait + compute
    return {"samples_s": steps * cfg.optim.batch_size / total, "step_ms": 1000 * total / steps,
            "wait": wait / total, "flops": counter.get_total_flops() * steps / total,
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6}


#: ``--profile``'s groups: an op goes to the first whose name fragment it contains (else "the rest").
OP_GROUPS = {"matmul (mm, addmm, bmm)": ("aten::mm", "aten::addmm", "aten::bmm"),
             "attention (SDPA forward and backward)": ("scaled_dot_product", "flash_attention"),
             "norms and activations": ("norm", "gelu", "silu", "softmax"),
             "optimiser (fused AdamW, zero_grad)": ("adam", "zero_grad"),
             "elementwise, copies, reductions": ("aten::mul", "aten::add", "aten::copy_", "aten::cat", "aten::sum",
                                                 "aten::fill_", "aten::div", "aten::pow", "aten::sub", "aten::where",
                                                 "aten::index", "aten::clone", "aten::_to_copy", "aten::addcmul",
                                                 "aten::empty", "aten::as_strided", "aten::view", "aten::t",
                                                 "aten::transpose", "aten::mean", "aten::neg", "aten::exp")}


def profile_step(cfg: TrainConfig, dataset, prepared, *, steps: int = 5, top: int = 15) -> None:
    """Print where ``steps`` training steps spend their time: the ``top`` ops, then the groups of :data:`OP_GROUPS`."""
    from torch.profiler import ProfilerActivity, profile

    torch.manual_seed(0)
    sampler = make_window_sampler(dataset, cfg, prepared, state_normalizer(dataset))
    buffer = make_training_buffer(dataset, sampler, cfg.optim.batch_size)
    dims = model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions,
                      prepared.tokenizer.vocab_size, cfg.loss_config().transition)
    loss = make_aed_loss(build_world_model(dataclasses.asdict(cfg.model_config()), cfg.model_switches(), dims),
                         cfg.loss_config())
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=1e-4)
    batch = buffer.sample()
    for _ in range(2):
        train_step(loss, batch, optimizer, params)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            train_step(loss, batch, optimizer, params)
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events)
    print(f"{total / steps / 1e3:.0f} ms of self CPU time per step")
    print("| op | calls per step | ms per step | share |\n|---|---|---|---|")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]:
        print(f"| `{e.key[:60]}` | {e.count // steps} | {e.self_cpu_time_total / steps / 1e3:.1f} | "
              f"{100 * e.self_cpu_time_total / total:.1f} % |")
    groups = dict.fromkeys([*OP_GROUPS, "the rest"], 0.0)
    for e in events:
        name = next((g for g, parts in OP_GROUPS.items() if any(p in e.key.lower() for p in parts)), "the rest")
        groups[name] += e.self_cpu_time_total
    print("\n| group | ms per step | share |\n|---|---|---|")
    for name, value in groups.items():
        print(f"| {name} | {value / steps / 1e3:.1f} | {100 * value / total:.1f} % |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--demo", action="store_true", help="the demo's model instead of the cpu preset")
    parser.add_argument("--profile", action="store_true", help="where a step's time goes, instead of the table")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = Path(tempfile.mkdtemp())
    dataset = write_synthetic_dataset(root / "ds", lengths=[120] * 20, num_tasks=5, image_size=64)
    if args.demo:
        cfg = demo_config(root, root / "ds")
    else:
        cfg = TrainConfig(dataset=str(root / "ds"), preset="cpu",
                          vae=VAEConfig(latent_channels=16, width=16, stages=4, steps=2),
                          features=FeatureConfig(target_dim=64, target_stages=4))
    cfg = cfg.replace(progress=False, optim=dataclasses.replace(cfg.optim, batch_size=args.batch))
    prepared = prepare_stages(dataset, cfg)
    if args.profile:
        profile_step(cfg, dataset, prepared)
        return
    fp32_peak, bf16_peak = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    mc = cfg.model_config()
    print(f"{'demo' if args.demo else 'cpu'} model: V={mc.intervals} H={mc.horizon} "
          f"R={prepared.latents.shape[1]} d_a={mc.model_dim} d_v={mc.video_dim} layers={mc.layers}, "
          f"batch {args.batch}, {args.threads} threads; matmul peak fp32 {fp32_peak / 1e9:.0f} GFLOP/s, "
          f"bf16 {bf16_peak / 1e9:.0f} GFLOP/s (1024^3)")
    print("| setting | samples/s | ms/step | data wait | GFLOP/s | share of fp32 peak | params (M) |")
    print("|---|---|---|---|---|---|---|")
    for name, setting, bf16 in (("FM + MT, fp32", cfg, False), ("FM only (-MT), fp32", cfg.replace(ablation="-MT"), False),
                                ("FM + MT, bf16 autocast", cfg, True)):
        r = measure(setting, dataset, prepared, steps=args.steps, bf16=bf16)
        print(f"| {name} | {r['samples_s']:.1f} | {r['step_ms']:.0f} | {100 * r['wait']:.1f} % | "
              f"{r['flops'] / 1e9:.1f} | {100 * r['flops'] / fp32_peak:.0f} % | {r['params_m']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
