"""Loss values and training-step cost with the MT loss on and off.

Builds the assembled :class:`~aed_rl.modules.AEDWorldActionModel` at a size
preset (default ``cpu``) with the data sizes of the built-in encoders for two
64x64 views (conv VAE: ``R = 8 x 16 = 128`` latent tokens of ``c_z = 16``;
conv target encoder: ``B_z = 128`` feature tokens of ``d_z = 64``), feeds it
synthetic batches and times whole training steps (loss forward, backward,
AdamW step) for each loss configuration. Each configuration trains its own
copy of one initial model; their steps are interleaved so that load from
other processes hits all of them alike, and the cost is reported as process
CPU time (one thread), which other processes' load disturbs less than wall
time. The frozen features are precomputed (as in training), so MT costs only
the predictor ``G`` and its backward.

    python benchmarks/bench_losses.py              # prints a Markdown table
    python benchmarks/bench_losses.py --batch 4 --steps 5
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel
from aed_rl.objectives import LossConfig, make_aed_loss, total_loss

#: Data-side sizes (Meta-World actions, MiniLM text, built-in conv encoders at 2x64^2).
DATA = dict(action_dim=4, state_dim=9, latent_channels=16, latent_tokens=128, text_dim=384)
FEATURE_TOKENS, FEATURE_DIM = 128, 64

CONFIGS = {
    "FM only (-MT)": LossConfig(interval_sampler="none"),
    "FM + MT, paper MSE": LossConfig(),
    "FM + MT, normalised MSE": LossConfig(transition_loss="normalized_mse"),
}


def make_batch(cfg, batch: int, generator: torch.Generator) -> TensorDict:
    """Clean conditioning and targets; features follow a random walk over frames."""
    V, H, M, R, c = cfg.intervals, cfg.horizon, cfg.max_tokens, DATA["latent_tokens"], DATA["latent_channels"]
    mask = torch.rand(batch, V, M, generator=generator) < 0.15  # ~5 FAST tokens per interval
    mask[..., 0] = True
    ids = torch.randint(0, cfg.dictionary_size, (batch, V, M), generator=generator)
    steps = torch.randn(batch, V + 1, FEATURE_TOKENS, FEATURE_DIM, generator=generator)
    return TensorDict(
        {
            K.HISTORY_LATENT_KEY: torch.randn(batch, V + 1, R, c, generator=generator),
            K.STATE_KEY: torch.randn(batch, DATA["state_dim"], generator=generator),
            K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, 12, DATA["text_dim"], generator=generator),
            K.TOKEN_IDS_KEY: ids.masked_fill(~mask, cfg.dictionary_size),
            K.TOKEN_MASK_KEY: mask,
            K.ACTION_CHUNK_KEY: torch.randn(batch, H, DATA["action_dim"], generator=generator).clamp(-1, 1),
            K.ACTION_IS_PAD_KEY: torch.zeros(batch, H, dtype=torch.bool),
            K.FUTURE_LATENT_KEY: torch.randn(batch, V, R, c, generator=generator),
            K.FUTURE_IS_PAD_KEY: torch.zeros(batch, V, dtype=torch.bool),
            K.TRANSITION_FEATURES_KEY: steps.cumsum(1) * 0.3,
        },
        batch_size=[batch],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per configuration")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = get_preset(args.preset)
    model = AEDWorldActionModel.from_config(cfg, vocab_size=cfg.dictionary_size, transition_dim=FEATURE_DIM, **DATA)
    runs = {}
    for name, config in CONFIGS.items():
        replica = copy.deepcopy(model)
        optimiser = torch.optim.AdamW(replica.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)
        runs[name] = (make_aed_loss(replica, config), optimiser)
    generator = torch.Generator().manual_seed(0)
    batches = [make_batch(cfg, args.batch, generator) for _ in range(4)]

    cpu = {name: [] for name in CONFIGS}
    wall = {name: [] for name in CONFIGS}
    values = {name: [] for name in CONFIGS}
    for step in range(args.steps + 1):  # step 0 warms up
        for name, (loss, optimiser) in runs.items():
            data = batches[step % len(batches)].clone()
            torch.manual_seed(step)  # same tau, eps and intervals for every configuration
            start_cpu, start_wall = time.process_time(), time.perf_counter()
            out = loss(data)
            optimiser.zero_grad(set_to_none=True)
            total_loss(out).backward()
            optimiser.step()
            if step:
                cpu[name].append(time.process_time() - start_cpu)
                wall[name].append(time.perf_counter() - start_wall)
                values[name].append({k: v.item() for k, v in out.items()})

    params = sum(p.numel() for p in model.parameters())
    g_params = sum(p.numel() for p in model.transition_predictor.parameters())
    print(f"preset={args.preset} batch={args.batch} threads={args.threads} steps={args.steps} "
          f"params={params / 1e6:.2f}M (G {g_params / 1e6:.2f}M)")
    base = statistics.median(cpu["FM only (-MT)"])
    print("| losses | loss_action_fm | loss_video_fm | loss_transition | transition_mse | "
          "CPU ms/step | vs -MT | wall ms/step |")
    print("|---|---|---|---|---|---|---|---|")
    for name in CONFIGS:
        mean = {k: statistics.mean(v[k] for v in values[name]) for k in values[name][0]}
        median = statistics.median(cpu[name])
        mt = f"{mean['loss_transition']:.4f}" if "loss_transition" in mean else "—"
        mse = f"{mean['transition_mse']:.3f}" if "transition_mse" in mean else "—"
        print(f"| {name} | {mean['loss_action_fm']:.3f} | {mean['loss_video_fm']:.3f} | {mt} | {mse} | "
              f"{1000 * median:.0f} | {100 * (median / base - 1):+.1f} % | {1000 * statistics.median(wall[name]):.0f} |")


if __name__ == "__main__":
    main()
