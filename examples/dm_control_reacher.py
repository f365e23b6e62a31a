"""dm_control reacher from two camera views: collect, fit, train a few steps, evaluate — the AED path, small.

Top to bottom: scripted-expert demonstrations of ``reacher-easy`` -> an on-disk
dataset -> training windows -> the frozen pieces (FAST tokenizer fitted on the
aggregated histories, a video VAE trained on the frames then frozen, a frozen
conv encoder for the MT targets, hashed instruction embeddings) -> the AED
world action model trained with flow matching + the motion-aware transition
loss -> an :class:`AEDPolicy` (predict H actions, execute n, replan) evaluated
on unseen initial states. At these sizes it only shows that everything runs;
success needs far more data and steps (``aed-rl demo`` does that on Meta-World).

    python examples/dm_control_reacher.py --out /tmp/reacher     # under a minute on 2 cores
    python examples/dm_control_reacher.py --out /tmp/r --episodes 2 --steps 2 --eval-episodes 1 --max-steps 20
"""
from __future__ import annotations

import argparse
from pathlib import Path

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch

from aed_rl import keys as K
from aed_rl.collectors import collect_demonstrations
from aed_rl.collectors.evaluation import evaluate
from aed_rl.config import get_preset
from aed_rl.data import DemonstrationDataset, WindowSampler
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ConvTargetEncoder,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)
from aed_rl.objectives import LossConfig, make_aed_loss, total_loss

TASK = "reacher-easy"


def frozen_features(batch, *, vae, target_encoder, text, aggregator, tokenizer):
    """Windows (frames, history actions, instruction strings) -> the model's inputs, in place.

    Writes ``HISTORY_LATENT_KEY [B, V+1, R, c_z]``, ``FUTURE_LATENT_KEY [B, V, R, c_z]``,
    ``TRANSITION_FEATURES_KEY [B, V+1, B_z, d_z]`` (frames t, t+k, ..., t+Vk),
    ``INSTRUCTION_EMBEDDING_KEY [B, T_c, d_c]`` and the FAST ids of the aggregated history.
    """
    with torch.no_grad():
        batch.set(K.HISTORY_LATENT_KEY, vae.encode(batch.get(K.HISTORY_IMAGE_KEY)))
        batch.set(K.FUTURE_LATENT_KEY, vae.encode(batch.get(K.FUTURE_IMAGE_KEY)))
        frames = torch.cat([batch.get(K.IMAGE_KEY)[:, None], batch.get(K.FUTURE_IMAGE_KEY)], dim=1)
        batch.set(K.TRANSITION_FEATURES_KEY, target_encoder(frames))
        batch.set(K.INSTRUCTION_EMBEDDING_KEY, text(batch.get(K.INSTRUCTION_KEY).tolist()))
    aggregator(batch)
    ids, mask = tokenizer.encode(batch.get(K.AGGREGATED_ACTION_KEY))
    batch.set(K.TOKEN_IDS_KEY, ids)
    batch.set(K.TOKEN_MASK_KEY, mask)
    return batch


def main(out: str, *, episodes: int = 20, steps: int = 150, batch_size: int = 16, eval_episodes: int = 5,
         max_steps: int = 100, image_size: int = 16, vae_steps: int = 30, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    out = Path(out)
    cfg = get_preset("tiny", image_size=image_size)

    # -- data: expert demonstrations -> dataset -> windows ----------------------------------------
    report = collect_demonstrations(TASK, episodes, out / "data", image_size=image_size, max_steps=max_steps,
                                    workers=1, progress=False)
    print(report.table())
    dataset = DemonstrationDataset(out / "data")
    sampler = WindowSampler(dataset, history=cfg.history, intervals=cfg.intervals, horizon=cfg.horizon)
    generator = torch.Generator().manual_seed(seed)

    # -- frozen pieces ---------------------------------------------------------------------------
    aggregator = HistoryActionAggregator(dataset.manifest.arm_mask, cfg.intervals)
    endpoints = aggregator(sampler.sample(512, generator))[K.AGGREGATED_ACTION_KEY]
    tokenizer = FASTActionTokenizer.fit(endpoints.flatten(0, 1), vocab_size=cfg.dictionary_size,
                                        max_tokens=cfg.max_tokens)
    vae = ConvVideoVAE(image_size, latent_channels=8, width=16, stages=2)
    vae_optimiser = torch.optim.AdamW(vae.parameters(), lr=1e-3)
    for _ in range(vae_steps):
        frames = dataset.steps[K.IMAGE_KEY][torch.randint(len(dataset), (32,), generator=generator)]
        vae_loss = vae.loss(frames)["loss"]
        vae_optimiser.zero_grad()
        vae_loss.backward()
        vae_optimiser.step()
    vae.freeze()
    target_encoder = ConvTargetEncoder(image_size, feature_dim=16, stages=2)
    text = HashingInstructionEncoder(embed_dim=16)
    features = dict(vae=vae, target_encoder=target_encoder, text=text, aggregator=aggregator, tokenizer=tokenizer)

    # -- model, loss, optimiser ------------------------------------------------------------------
    action_dim, state_dim = len(dataset.manifest.arm_mask), dataset.manifest.state_dim
    model = AEDWorldActionModel.from_config(cfg, action_dim=action_dim, state_dim=state_dim, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tokenizer.vocab_size,
                                            text_dim=16, transition_dim=target_encoder.feature_dim)
    loss = make_aed_loss(model, LossConfig())
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.95), weight_decay=0.01)

    # -- training loop ---------------------------------------------------------------------------
    model.train()
    for step in range(steps):
        terms = loss(frozen_features(sampler.sample(batch_size, generator), **features))
        optimiser.zero_grad()
        total_loss(terms).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        if step % 10 == 0 or step == steps - 1:
            print(f"step {step:3d}  " + "  ".join(f"{k}={v.item():.4f}" for k, v in sorted(terms.items())
                                                  if k.startswith("loss_")))

    # -- evaluation: predict H, execute n, replan, on unseen initial states ----------------------
    normalizer = dataset.normalizer
    policy = AEDPolicy(model, vae=vae, aggregator=aggregator, tokenizer=tokenizer, instruction_encoder=text,
                       history=cfg.history, execute_steps=cfg.execute_steps, steps=cfg.euler_steps,
                       action_low=normalizer.minimum, action_high=normalizer.minimum + normalizer.scale)
    results = evaluate(policy, TASK, eval_episodes, out_dir=out / "eval", max_steps=max_steps, video_episodes=1,
                       env_kwargs={"image_size": image_size}, progress=False)
    print((out / "eval" / "results.md").read_text(), end="")
    return {"loss": {k: v.item() for k, v in terms.items() if k.startswith("loss_")}, "eval": results}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="a new directory for the dataset and the results")
    parser.add_argument("--episodes", type=int, default=20, help="expert demonstrations")
    parser.add_argument("--steps", type=int, default=150, help="training steps")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=100, help="env step limit")
    parser.add_argument("--image-size", type=int, default=16, help="side of each camera view")
    parser.add_argument("--vae-steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.out, episodes=args.episodes, steps=args.steps, batch_size=args.batch_size,
         eval_episodes=args.eval_episodes, max_steps=args.max_steps, image_size=args.image_size,
         vae_steps=args.vae_steps, seed=args.seed)
