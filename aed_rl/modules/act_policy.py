"""The ACT baseline: TorchRL's ``ACTModel`` (Zhao et al., 2023) on the flat observation, as a chunk planner.

Training goes through TorchRL's ``ACTLoss`` (L1 chunk reconstruction + beta KL
of the CVAE latent; :func:`~aed_rl.objectives.make_act_loss`); at inference
the decoder runs at the prior mean ``z = 0`` and its chunk is executed like
any other (:class:`~aed_rl.modules.ChunkPolicy`).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules.models import ACTModel

from aed_rl import keys as K
from aed_rl.modules.flat_observation import FlatObservation

__all__ = ["make_act_actor", "ACTPlanner"]


def make_act_actor(*, observation_dim: int, action_dim: int, horizon: int, model_dim: int, heads: int, layers: int,
                   mlp_ratio: float = 4.0, latent_dim: int = 32, dropout: float = 0.1) -> TensorDictModule:
    """``ACTModel`` wrapped as ``ACTLoss`` expects: reads ``"observation"``, ``"action_chunk"``; writes
    ``"action_pred"``, ``"mu"``, ``"log_var"``.

    ``layers`` CVAE-encoder and ``layers`` decoder layers of width ``model_dim`` (FFN ``mlp_ratio * model_dim``),
    predicting ``horizon`` actions of ``action_dim``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_act_actor(observation_dim=10, action_dim=4, horizon=8, model_dim=32, heads=2, layers=1)
        >>> actor(TensorDict({"observation": torch.randn(3, 10)}, [3]))["action_pred"].shape  # no chunk: z = 0
        torch.Size([3, 8, 4])
    """
    model = ACTModel(obs_dim=observation_dim, action_dim=action_dim, chunk_size=horizon, hidden_dim=model_dim,
                     nheads=heads, num_encoder_layers=layers, num_decoder_layers=layers, latent_dim=latent_dim,
                     dropout=dropout, dim_feedforward=int(mlp_ratio * model_dim))
    return TensorDictModule(model, in_keys=["observation", "action_chunk"], out_keys=["action_pred", "mu", "log_var"])


class ACTPlanner(TensorDictModuleBase):
    """A :class:`~aed_rl.modules.ChunkPlanner`: the ACT decoder at ``z = 0`` on the flat observation.

    Reads what ``observation`` reads; writes ``out_key`` ``[B, H, d_f]`` (normalised actions).

    Args:
        actor: :func:`make_act_actor`'s module (trained). observation: builds its input vector.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> planner = ACTPlanner(make_act_actor(observation_dim=flat.dim, action_dim=4, horizon=8, model_dim=32,
        ...     heads=2, layers=1), flat)
        >>> td = TensorDict({K.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 4)}, batch_size=[2])
        >>> planner.sample(td).shape
        torch.Size([2, 8, 4])
    """

    def __init__(self, actor: TensorDictModule, observation: FlatObservation, *,
                 out_key: NestedKey = K.ACTION_CHUNK_KEY) -> None:
        super().__init__()
        self.actor, self.observation = actor, observation
        self.horizon, self.action_dim = actor.module.chunk_size, actor.module.action_dim
        self.in_keys, self.out_keys = list(observation.in_keys), [out_key]

    @torch.no_grad()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The chunk ``[B, H, d_f]``."""
        vector = self.observation(tensordict.copy()).get(self.observation.out_keys[0])
        return self.actor(TensorDict({"observation": vector}, batch_size=vector.shape[:1])).get("action_pred")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.sample(tensordict))
        return tensordict
