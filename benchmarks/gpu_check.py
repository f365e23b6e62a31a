"""The prepared GPU check: the ``paper`` preset's chunk latency next to the paper's A100 figures, its peak GPU
memory, and a few bf16 training steps. Prints ONE Markdown table, a row as soon as it is measured:

    bash benchmarks/gpu_check.sh                                            # one H100, the defaults, <= 8 min
    PYTHONPATH=. python benchmarks/gpu_check.py --device cpu --preset tiny  # smoke run of the same code, seconds

Inputs: the paper preset's, as ``bench_inference.py`` builds them (``paper_flops``): 7-D actions, 8-D state,
``R = 392`` latent tokens of ``c_z = 48`` channels per frame, one 384-wide instruction token, 4 FAST ids per
interval. ``R`` is two camera views of ``(image_size / 16)^2`` tokens (Wan2.2's VAE compresses 16x): 392 at the
paper's 224^2, 2 at the tiny preset's 16^2, which keeps the smoke run to seconds.

- **Chunk latency**: one full replan at batch 1, ``prefill`` (the video expert on the clean current frame, the
  AED prefix) plus ``K`` Euler steps of the action expert against the K/V cache (``FlowMatchingSampler``,
  cached, eager), fp32 weights under bf16 autocast; the median of ``--repeats`` chunks after ``--warmup``
  chunks, each between two device synchronisations. With the AED prefix (``prefix="aed"``) and without
  (``"none"``, the Fast-WAM baseline), one model on the device at a time; the AED rows give the paper's
  figure (167 / 285 / 521 / 709 ms for K = 1 / 4 / 10 / 15 on one A100, the prefix +4.3 %) and the overhead
  over this run's no-AED row.
- **Peak memory**: ``torch.cuda.max_memory_allocated`` over a row's timed chunks or steps (reset before
  them), the model's weights included; "—" off CUDA.
- **Training**: ``--train-steps`` steps (after 2 warm-up steps) of ``aed_rl.trainers.train_step`` (the paper's
  loss, ``make_aed_loss(model, LossConfig())``: flow matching of both experts + MT with 256 frozen feature
  tokens of 1024; fused AdamW; clipping at 1) on one synthetic batch of the right shapes, at the largest of
  ``--train-batches`` that fits in memory. Two rows: bf16 weights (``model.bfloat16()``: weights, gradients
  and both AdamW moments in bf16, 8 bytes a parameter) and fp32 weights under bf16 autocast (what
  ``aed-rl train`` does with ``optim.bf16``: 16 bytes a parameter, 85 GiB at the paper preset, so expected
  not to fit one H100; the row then says so). No activation checkpointing (the model has none).
"""
from __future__ import annotations

import argparse
import gc
import statistics
import time

import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.config import ModelConfig, get_preset
from aed_rl.modules import AEDWorldActionModel, FlowMatchingSampler
from aed_rl.objectives import LossConfig, make_aed_loss
from aed_rl.trainers import make_optimizer, train_step
from bench_inference import TEXT, _inputs

#: The paper's chunk latency with the AED prefix on one A100, ms by K, and what the prefix costs (%).
PAPER_MS = {1: 167, 4: 285, 10: 521, 15: 709}
PAPER_AED_OVERHEAD = 4.3
#: The paper preset's data-dependent sizes (``bench_inference.paper_flops``): actions, state, latent channels;
#: and the MT targets' feature tokens and width for training.
D_F, D_S, C_Z = 7, 8, 48
B_Z, D_Z = 256, 1024
TRAIN_WARMUP = 2  # untimed training steps before each training row
COLUMNS = ("measurement", "K", "batch", "ms", "paper A100 ms", f"AED overhead (paper +{PAPER_AED_OVERHEAD} %)",
           "samples/s", "peak GiB")


def latent_tokens(cfg: ModelConfig) -> int:
    """``R``: two views of ``(image_size / 16)^2`` latent tokens (392 at the paper's 224^2 views)."""
    return 2 * (cfg.image_size // 16) ** 2


def build(cfg: ModelConfig, device: torch.device | str, *, prefix: str = "aed",
          transition_dim: int | None = None) -> AEDWorldActionModel:
    """The world model of ``cfg`` at the paper's input sizes, fp32, built on ``device`` (seed 0)."""
    torch.manual_seed(0)
    with torch.device(device):
        return AEDWorldActionModel.from_config(cfg, action_dim=D_F, state_dim=D_S, latent_channels=C_Z,
                                               latent_tokens=latent_tokens(cfg), vocab_size=cfg.dictionary_size,
                                               text_dim=TEXT, transition_dim=transition_dim, prefix=prefix)


def conditioning(cfg: ModelConfig, batch: int) -> TensorDict:
    """What a replan reads, batch ``[batch]``: ``bench_inference``'s paper-preset inputs, repeated."""
    return _inputs(cfg, latent_tokens(cfg), cfg.dictionary_size, c_z=C_Z, d_f=D_F, d_s=D_S).expand(batch).clone()


def training_batch(cfg: ModelConfig, batch: int, dtype: torch.dtype, device: torch.device) -> TensorDict:
    """A synthetic window batch: :func:`conditioning` plus the targets the loss reads (chunk ``[B, H, d_f]``,
    future latents ``[B, V, R, c_z]``, MT features ``[B, V+1, B_z, d_z]``, nothing padded), floats in ``dtype``."""
    g = torch.Generator().manual_seed(1)
    V, H = cfg.intervals, cfg.horizon
    td = conditioning(cfg, batch)
    td.update({
        K.ACTION_CHUNK_KEY: torch.rand(batch, H, D_F, generator=g) * 2 - 1,
        K.ACTION_IS_PAD_KEY: torch.zeros(batch, H, dtype=torch.bool),
        K.FUTURE_LATENT_KEY: torch.randn(batch, V, latent_tokens(cfg), C_Z, generator=g),
        K.FUTURE_IS_PAD_KEY: torch.zeros(batch, V, dtype=torch.bool),
        K.TRANSITION_FEATURES_KEY: torch.randn(batch, V + 1, B_Z, D_Z, generator=g),
    })
    return td.apply(lambda t: t.to(dtype) if t.is_floating_point() else t).to(device)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> str:
    return f"{torch.cuda.max_memory_allocated(device) / 2**30:.1f}" if device.type == "cuda" else "—"


def release(device: torch.device) -> None:
    """Free what the last row left (call once its tensors are out of scope)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def row(*cells) -> None:
    print("| " + " | ".join(map(str, cells)) + " |", flush=True)


def chunk_latency(model: AEDWorldActionModel, cfg: ModelConfig, device: torch.device, steps: int, *,
                  warmup: int, repeats: int) -> tuple[float, str]:
    """(median ms, peak GiB) of one replan: ``prefill`` + ``steps`` cached Euler steps at batch 1, bf16 autocast."""
    sampler = FlowMatchingSampler(model, steps=steps, shift=cfg.tau_shift).to(device)
    td = conditioning(cfg, 1).to(device)

    def chunk() -> float:
        synchronize(device)
        start = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16):
            sampler.sample(td)
        synchronize(device)
        return (time.perf_counter() - start) * 1e3

    for _ in range(warmup):
        chunk()
    reset_peak(device)
    return statistics.median(chunk() for _ in range(repeats)), peak_gib(device)


def latency_rows(args: argparse.Namespace, cfg: ModelConfig, device: torch.device) -> None:
    """The chunk rows: every K without the AED prefix, then with it (and its overhead)."""
    baseline = {}
    for prefix in ("none", "aed"):
        model = build(cfg, device, prefix=prefix).eval().requires_grad_(False)
        for steps in args.steps:
            ms, peak = chunk_latency(model, cfg, device, steps, warmup=args.warmup, repeats=args.repeats)
            if prefix == "none":
                baseline[steps] = ms
                row("chunk, no AED", steps, 1, f"{ms:.1f}", "—", "—", "—", peak)
            else:
                row("chunk, AED", steps, 1, f"{ms:.1f}", PAPER_MS.get(steps, "—"),
                    f"{100 * (ms / baseline[steps] - 1):+.1f} %", "—", peak)
        del model
        release(device)


def training_ms(cfg: ModelConfig, device: torch.device, batch: int, *, bf16_weights: bool,
                steps: int) -> tuple[float, str]:
    """(median ms, peak GiB) of ``steps`` training steps of the paper's loss on a fresh model (bf16 weights, or
    fp32 ones under bf16 autocast) at ``batch``, after :data:`TRAIN_WARMUP` untimed ones."""
    dtype = torch.bfloat16 if bf16_weights else torch.float32
    model = build(cfg, device, transition_dim=D_Z).to(dtype)
    loss = make_aed_loss(model, LossConfig())
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params)
    data = training_batch(cfg, batch, dtype, device)

    def step() -> float:
        synchronize(device)
        start = time.perf_counter()
        train_step(loss, data.copy(), optimizer, params, bf16=not bf16_weights)  # copy: the loss writes into it
        synchronize(device)
        return (time.perf_counter() - start) * 1e3

    for _ in range(TRAIN_WARMUP):
        step()
    reset_peak(device)
    return statistics.median(step() for _ in range(steps)), peak_gib(device)


def training_row(args: argparse.Namespace, cfg: ModelConfig, device: torch.device, name: str, *,
                 bf16_weights: bool) -> None:
    """One training row at the largest of ``--train-batches`` that fits (or the out-of-memory note)."""
    too_large = []
    for batch in sorted(args.train_batches, reverse=True):
        try:
            result = training_ms(cfg, device, batch, bf16_weights=bf16_weights, steps=args.train_steps)
        except torch.OutOfMemoryError:
            result = None
        release(device)  # the attempt's model, optimiser and batch are unreachable once it has returned or failed
        if result is None:
            too_large.append(batch)
            continue
        ms, peak = result
        row(name, "—", batch, f"{ms:.0f}", "—", "—", f"{batch / ms * 1e3:.2f}", peak)
        return
    row(name, "—", ", ".join(map(str, too_large)), "out of memory", "—", "—", "—", "—")


def describe(device: torch.device, cfg: ModelConfig, preset: str) -> str:
    """One line: the device, torch, the preset's sizes and parameter count (counted on ``meta``)."""
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        where = f"{props.name} ({props.total_memory / 2**30:.1f} GiB), CUDA {torch.version.cuda}"
    else:
        where = f"{device.type} ({torch.get_num_threads()} threads)"
    params = sum(p.numel() for p in build(cfg, "meta", transition_dim=D_Z).parameters())
    return (f"{where}, torch {torch.__version__}; preset {preset} (d_a={cfg.model_dim}, d_v={cfg.video_dim}, "
            f"{cfg.layers} layers, {params / 1e6:,.1f} M parameters with G), R={latent_tokens(cfg)}, c_z={C_Z}, "
            f"d_f={D_F}, H={cfg.horizon}, V={cfg.intervals}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, nargs="+", default=list(PAPER_MS), help="Euler steps K")
    parser.add_argument("--warmup", type=int, default=3, help="untimed chunks before each chunk row")
    parser.add_argument("--repeats", type=int, default=10, help="timed chunks per chunk row (the median)")
    parser.add_argument("--train-batches", type=int, nargs="+", default=[2, 1],
                        help="training batch sizes to try, largest first; a row takes the first that fits")
    parser.add_argument("--train-steps", type=int, default=5, help="timed training steps per row (the median)")
    args = parser.parse_args(argv)
    device, cfg = torch.device(args.device), get_preset(args.preset)
    print(describe(device, cfg, args.preset))
    print()
    row(*COLUMNS)
    row(*["---"] * len(COLUMNS))
    latency_rows(args, cfg, device)
    training_row(args, cfg, device, "train step, bf16 weights, fused AdamW", bf16_weights=True)
    training_row(args, cfg, device, "train step, fp32 weights + bf16 autocast, fused AdamW", bf16_weights=False)


if __name__ == "__main__":
    main()
