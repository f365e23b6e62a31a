"""Compose aed_rl's losses with your own world model, through ``set_keys``.

The losses only need a TensorDictModule that reads noisy inputs and flow
times and writes velocities (plus action hidden states for MT) — under any
key names. Here a deliberately tiny user-written model uses its own names,
and ``set_keys`` points the losses at them. Run:

    python examples/compose_losses.py --steps 50
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from aed_rl.objectives import AEDLoss, FlowMatchingLoss, MotionAwareTransitionLoss, total_loss

# -- sizes: batch, chunk H, action dims, future frames V, patches R, channels, feature tokens, widths
B, H, D_F, V, R, C_Z, B_Z, D_Z, D_A, D_OBS = 16, 8, 3, 4, 6, 5, 2, 8, 16, 7


class TinyPredictor(nn.Module):
    """``G``: start-frame feature tokens attend to the span's action hidden states."""

    def __init__(self) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(D_Z, 1, kdim=D_A, vdim=D_A, batch_first=True)
        self.head = nn.Linear(D_Z, D_Z)

    def forward(self, h, u, u_valid):
        attended, _ = self.attention(h, u, u, key_padding_mask=~u_valid)
        return self.head(attended)


class TinyWorldModel(nn.Module):
    """Action and video velocities from noisy inputs, flow times and an observation."""

    def __init__(self) -> None:
        super().__init__()
        self.observation = nn.Linear(D_OBS, D_A)
        self.action_in, self.action_out = nn.Linear(D_F + 1, D_A), nn.Linear(D_A, D_F)
        self.video = nn.Linear(C_Z + 1, C_Z)
        self.transition_predictor = TinyPredictor()

    def forward(self, obs, noisy_action, action_tau, noisy_video, video_tau):
        tau_a = action_tau[:, None, None].expand(-1, noisy_action.shape[1], 1)
        hidden = torch.tanh(self.action_in(torch.cat([noisy_action, tau_a], -1)) + self.observation(obs)[:, None])
        tau_v = video_tau[:, None, None, None].expand(*noisy_video.shape[:-1], 1)
        return self.action_out(hidden), self.video(torch.cat([noisy_video, tau_v], -1)), hidden


def make_batch(generator: torch.Generator) -> TensorDict:
    """Synthetic data under the user's own key names."""
    obs = torch.randn(B, D_OBS, generator=generator)
    chunk = torch.cumsum(0.1 * torch.randn(B, H, D_F, generator=generator), 1) + obs[:, None, :D_F]
    features = torch.cumsum(torch.randn(B, V + 1, B_Z, D_Z, generator=generator), 1)
    return TensorDict(
        {
            "obs": obs,
            "chunk": chunk,
            "chunk_pad": torch.arange(H).expand(B, H) >= H - 1,  # last step past the episode end
            "video": torch.randn(B, V, R, C_Z, generator=generator),
            "features": features,
        },
        batch_size=[B],
    )


def main(steps: int = 50, seed: int = 0) -> dict[str, float]:
    torch.manual_seed(seed)
    net = TinyWorldModel()
    model = TensorDictModule(
        net,
        in_keys=["obs", "noisy_chunk", "t_chunk", "noisy_video", "t_video"],
        out_keys=["v_chunk", "v_video", "h_chunk"],
    )
    flow_matching = FlowMatchingLoss(model)
    flow_matching.set_keys(
        action="chunk", action_is_pad="chunk_pad", latent="video",
        noisy_action="noisy_chunk", action_tau="t_chunk", noisy_latent="noisy_video", video_tau="t_video",
        action_velocity="v_chunk", video_velocity="v_video",
    )
    transition = MotionAwareTransitionLoss(net.transition_predictor, weight=0.01)
    transition.set_keys(transition_features="features", action_hidden="h_chunk", action_is_pad="chunk_pad")
    loss = AEDLoss(flow_matching, transition)  # FM then MT on the same tensordict: one model forward

    optimiser = torch.optim.AdamW(loss.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(seed)
    for step in range(steps):
        out = loss(make_batch(generator))
        optimiser.zero_grad()
        total_loss(out).backward()
        optimiser.step()
        if step % 10 == 0 or step == steps - 1:
            terms = "  ".join(f"{k}={v.item():.4f}" for k, v in sorted(out.items()) if k.startswith("loss_"))
            print(f"step {step:3d}  {terms}")
    return {k: v.item() for k, v in out.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50, help="optimiser steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(steps=args.steps, seed=args.seed)
