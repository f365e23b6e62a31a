"""The chunk critic's TD losses: IQL's value and Q terms (Kostrikov et al. 2022) on chunk transitions.

In-sample: no chunk is sampled from the policy, so a batch costs two small MLPs, not the world model. With
``u = min_e Qbar_e(o, a) - V(o)`` (``Qbar``: the target critic, a slow copy of the critic updated by TorchRL's
``SoftUpdate``) and the chunk transition's return ``R`` and bootstrap factor ``d`` (``gamma^L``, 0 at a
terminal end: :func:`~aed_rl.data.chunk_transitions.chunk_transitions`):

    L_V = E[ |tau - 1(u < 0)| u^2 ]                          (an upper expectile of the data's chunks)
    L_Q = E[ sum_e (Q_e(o, a) - (R + d V(o')))^2 ]           (V(o') detached)

IDQL (Hansen-Estruch et al. 2023) pairs exactly this critic with best-of-N sampling from a generative policy
(:class:`~aed_rl.modules.BestOfNPlanner`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey

from aed_rl import keys
from aed_rl.modules import ChunkCritic, ObservationValue
from aed_rl.objectives.common import AEDLossModule

__all__ = ["ChunkCriticLoss"]


class ChunkCriticLoss(AEDLossModule):
    """``L_V + L_Q`` of the module docstring on a batch of chunk transitions.

    Args:
        critic: ``Q``, an ensemble (its target copy is made here: ``target_critic_params``, for
            ``torchrl.objectives.SoftUpdate(loss, tau=...)``).
        value: ``V`` over the critic's observation vector.

    Keyword Args:
        expectile: ``tau`` in ``(0, 1)``; 0.5 fits the data's mean chunk (SARSA), higher tends to the best.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` (:class:`~aed_rl.objectives.common.AEDLossModule`).

    Reads (keys: :class:`ChunkCriticLoss._AcceptedKeys`) the observation the critic reads, at ``o`` and under
    ``"next"`` at ``o'``, the executed chunk ``[*B, n, d_f]``, the return ``("next", "reward")`` ``[*B]`` (or
    ``[*B, 1]``) and the bootstrap factor ``CHUNK_DISCOUNT_KEY`` ``[*B]``. Writes ``loss_value``,
    ``loss_q`` and the metrics ``q_mean`` (``q_min``, ``q_max``: the batch's extremes), ``value_mean``,
    ``td_error``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            reward (NestedKey): the chunk's return ``R`` (TorchRL's ``("next", "reward")``).
            discount (NestedKey): its bootstrap factor ``d``.
        """

        reward: NestedKey = ("next", "reward")
        discount: NestedKey = keys.CHUNK_DISCOUNT_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    critic: ChunkCritic
    critic_params: TensorDictParams
    target_critic_params: TensorDictParams
    value: ObservationValue
    value_params: TensorDictParams
    target_value_params: TensorDictParams

    def __init__(self, critic: ChunkCritic, value: ObservationValue, *, expectile: float = 0.7,
                 reduction: str = "mean") -> None:
        if not 0 < expectile < 1:
            raise ValueError(f"ChunkCriticLoss: expectile must lie in (0, 1), got {expectile!r}")
        super().__init__(reduction=reduction)
        self.convert_to_functional(critic, "critic", create_target_params=True)
        self.convert_to_functional(value, "value")
        self.expectile = float(expectile)

    def _default_out_keys(self) -> list[str]:
        return ["loss_value", "loss_q", "q_mean", "q_min", "q_max", "value_mean", "td_error"]

    @property
    def in_keys(self) -> list[NestedKey]:
        observed = self.critic.in_keys[:3]
        return [*observed, *(("next", key) if isinstance(key, str) else ("next", *key) for key in observed),
                self.critic.in_keys[3], self.tensor_keys.reward, self.tensor_keys.discount]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        flat = self._flat(tensordict)
        batch = flat.batch_size[0]
        keep = self._sample_mask(flat)
        valid = torch.ones(batch, dtype=torch.bool, device=flat.device) if keep is None else keep
        reward = flat.get(k.reward).reshape(batch)
        discount = flat.get(k.discount).reshape(batch)
        chunk = flat.get(self.critic.in_keys[3])
        with self.critic_params.to_module(self.critic, preserve_module_state=False):
            observation = self.critic.read_observation(flat)
            next_observation = self.critic.read_observation(flat.get("next"))
            q = self.critic.value(observation, chunk)  # [B, E]
        with self.target_critic_params.to_module(self.critic, preserve_module_state=False), torch.no_grad():
            target_q = self.critic.value(observation, chunk).amin(-1)
        with self.value_params.to_module(self.value, preserve_module_state=False):
            v = self.value(observation.detach())
            with torch.no_grad():
                next_v = self.value(next_observation)
        u = target_q - v
        weight = torch.where(u < 0, 1.0 - self.expectile, self.expectile)
        value_loss = torch.where(valid, weight * u.square(), 0.0)
        target = reward + discount * next_v
        q_loss = torch.where(valid, (q - target[:, None]).square().sum(-1), 0.0)
        n = valid.sum().clamp_min(1)
        td_error = (q - target[:, None]).abs()
        return TensorDict({
            "loss_value": self._reduced(value_loss, valid, tensordict),
            "loss_q": self._reduced(q_loss, valid, tensordict),
            "q_mean": (torch.where(valid[:, None], q, 0.0).sum() / (n * q.shape[-1])).detach(),
            "q_min": torch.where(valid[:, None], q, torch.inf).min().detach(),
            "q_max": torch.where(valid[:, None], q, -torch.inf).max().detach(),
            "value_mean": (torch.where(valid, v, 0.0).sum() / n).detach(),
            "td_error": (torch.where(valid[:, None], td_error, 0.0).sum() / (n * q.shape[-1])).detach(),
        }, batch_size=[])

    def _reduced(self, loss: torch.Tensor, valid: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """``loss [B]`` reduced; under ``"none"`` in the input's batch shape."""
        reduced = self._reduce(loss, valid)
        return reduced.reshape(tensordict.batch_size) if self.reduction == "none" else reduced
