"""Frames on request inside plain TorchRL: the policy asks for the frames it will read, the env renders only those.

An (untrained, tiny) :class:`AEDPolicy` on Meta-World ``reach-v3`` in ``TransformedEnv(env, InitTracker())``:
``env.rollout(policy=...)`` renders only the frames the policy's replans read (it writes
``FRAME_REQUEST_KEY`` next to each action); the same rollout with :class:`RenderEveryFrame` renders every
frame and gives the same actions. Then two envs in TorchRL's ``SerialEnv``, auto-resetting, one policy
call per step for both.

    python examples/frames_on_request.py [--steps 30] [--image-size 16]
"""
from __future__ import annotations

import argparse

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

from aed_rl import keys as K
from aed_rl.collectors import MetaWorldEnv, RenderEveryFrame
from aed_rl.collectors.metaworld_env import STATE_DIM
from aed_rl.config import get_preset
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)


def tiny_policy(image_size: int) -> AEDPolicy:
    """An untrained ``AEDPolicy`` at the ``tiny`` preset (``H_h = 8``, ``V = 4``: ``k = 2``; ``n = 4``)."""
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    vae = ConvVideoVAE(image_size, latent_channels=8, width=16, stages=2).freeze()
    tok = FASTActionTokenizer.fit(torch.rand(300, 4) * 2 - 1, vocab_size=64, max_tokens=cfg.max_tokens)
    model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=STATE_DIM, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=16)
    return AEDPolicy(model, vae=vae, tokenizer=tok, aggregator=HistoryActionAggregator([True] * 3 + [False], cfg.intervals),
                     instruction_encoder=HashingInstructionEncoder(embed_dim=16), history=cfg.history,
                     execute_steps=cfg.execute_steps, steps=2, action_low=-torch.ones(4), action_high=torch.ones(4))


def main(steps: int = 30, image_size: int = 16) -> dict:
    """Runs the three rollouts; returns the rendered-frame counts and whether the actions agree."""
    policy = tiny_policy(image_size)

    rollouts = {}
    for name, transforms in (("on request", [InitTracker()]), ("every frame", [InitTracker(), RenderEveryFrame()])):
        env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=image_size, max_steps=steps, seed=0),
                             Compose(*transforms))
        policy.reset()
        torch.manual_seed(0)
        rollouts[name] = env.rollout(steps, policy=policy)
        env.close()
    on, every = rollouts["on request"], rollouts["every frame"]
    out = {
        "rendered on request": int(on["next", K.FRAME_RENDERED_KEY].sum()) + 1,  # + the reset
        "rendered every frame": int(every["next", K.FRAME_RENDERED_KEY].sum()) + 1,
        "same actions": torch.equal(on["action"], every["action"]),
    }
    # two envs stepped together, one policy call per step; env 1's episodes are shorter and auto-reset
    policy.reset()
    serial = TransformedEnv(SerialEnv(2, [
        lambda: MetaWorldEnv("reach-v3", image_size=image_size, max_steps=steps, seed=0),
        lambda: MetaWorldEnv("reach-v3", image_size=image_size, max_steps=steps // 2 + 1, seed=1),
    ]), InitTracker())
    batch = serial.rollout(steps, policy=policy, break_when_any_done=False)
    out["rendered per env (SerialEnv)"] = (batch["next", K.FRAME_RENDERED_KEY].sum(-1) + 1).tolist()
    serial.close()
    for key, value in out.items():
        print(f"{key}: {value}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--image-size", type=int, default=16)
    args = parser.parse_args()
    main(args.steps, args.image_size)
