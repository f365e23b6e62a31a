"""``BestOfNPlanner``: act with the flow policy as a behaviour prior and a chunk critic as the judge.

Sample ``N`` chunks from the flow policy for each observation in one batched call (``N`` initial noises;
the video expert and the prefix run once, :meth:`~aed_rl.modules.FlowMatchingSampler.sample_many`),
score each with the critic, and execute the best (IDQL's selection, Hansen-Estruch et al. 2023), or one
drawn from ``softmax(Q / temperature)`` for exploration.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from aed_rl.modules._checks import check_positive_int
from aed_rl.modules.chunk_critic import ChunkCritic
from aed_rl.modules.sampler import FlowMatchingSampler, deterministic_sampling
from aed_rl.modules.sampler_planner import SamplerPlanner

__all__ = ["BestOfNPlanner", "ENSEMBLE_REDUCTIONS"]

#: How the critic's ensemble values of one chunk become its score: the pessimistic minimum (clipped
#: double-Q) or the mean.
ENSEMBLE_REDUCTIONS = ("min", "mean")


class BestOfNPlanner(SamplerPlanner):
    """A chunk planner (what :class:`~aed_rl.modules.ChunkPolicy` calls ``planner.sample`` on): the best of
    ``n`` sampled chunks by ``critic``.

    Args:
        sampler: the flow policy's sampler.
        critic: scores a chunk's first ``critic.chunk_steps`` actions (set it to the policy's
            ``execute_steps``: the actions that run).

    Keyword Args:
        n: chunks sampled per observation (``n = 1``: the sampler's own chunk, no critic call).
        temperature: 0 executes the best chunk; above 0, one drawn with probabilities
            ``softmax(score / temperature)`` (and the best under a deterministic exploration type).
        reduction: one of :data:`ENSEMBLE_REDUCTIONS`.
        margin: above 0, an anchor on the policy's own chunk: the chosen candidate runs only where its score
            beats candidate 0's (the sampler's chunk from the first noise, what ``n = 1`` would run) by more
            than ``margin``, else candidate 0 runs. A critic's errors then cost a chunk only where it is sure.

    Attributes:
        last_scores: ``[B, n]``, the scores of the last call's candidates (``None`` before a call or at
            ``n = 1``); ``last_choice``: ``long [B]``, the candidate each observation executes.
    """

    def __init__(self, sampler: FlowMatchingSampler, critic: ChunkCritic, *, n: int = 16, temperature: float = 0.0,
                 reduction: str = "min", margin: float = 0.0) -> None:
        super().__init__(sampler)
        check_positive_int("BestOfNPlanner", "n", n)
        if not temperature >= 0:
            raise ValueError(f"BestOfNPlanner: temperature must be >= 0, got {temperature!r}")
        if not margin >= 0:
            raise ValueError(f"BestOfNPlanner: margin must be >= 0, got {margin!r}")
        if reduction not in ENSEMBLE_REDUCTIONS:
            raise ValueError(f"BestOfNPlanner: reduction={reduction!r}; expected one of {ENSEMBLE_REDUCTIONS}")
        if critic.action_dim != sampler.action_dim or critic.chunk_steps > sampler.horizon:
            raise ValueError(f"BestOfNPlanner: the critic scores {critic.chunk_steps} actions of {critic.action_dim} "
                             f"dimensions, the sampler's chunks are {sampler.horizon} x {sampler.action_dim}")
        self.critic = critic
        self.n, self.temperature, self.reduction, self.margin = n, float(temperature), reduction, float(margin)
        self.last_scores: torch.Tensor | None = None
        self.last_choice: torch.Tensor | None = None

    @torch.inference_mode()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The executed chunk of each observation ``[B, H, d_f]`` (normalised actions)."""
        if self.n == 1:
            self.last_scores, self.last_choice = None, None
            return self.sampler.sample(tensordict)
        candidates = self.sampler.sample_many(tensordict, self.n).clamp(-1.0, 1.0)  # [B, n, H, d_f], as executed
        values = self.critic.value(self.critic.read_observation(tensordict)[:, None], candidates)  # [B, n, E]
        scores = values.amin(-1) if self.reduction == "min" else values.mean(-1)
        if self.temperature > 0 and not deterministic_sampling():
            choice = torch.multinomial(torch.softmax(scores / self.temperature, dim=-1), 1)[:, 0]
        else:
            choice = scores.argmax(-1)
        if self.margin > 0:
            sure = scores.gather(-1, choice[:, None])[:, 0] > scores[:, 0] + self.margin
            choice = torch.where(sure, choice, torch.zeros_like(choice))
        self.last_scores, self.last_choice = scores, choice
        return candidates[torch.arange(len(choice), device=choice.device), choice]
