"""``BestOfNPlanner``: act with the flow policy as a behaviour prior and a chunk critic as the judge.

Sample ``N`` chunks from the flow policy for each observation in one batched call (``N`` initial noises;
the video expert and the prefix run once, :meth:`~aed_rl.modules.FlowMatchingSampler.sample_many`),
score each with the critic, and execute the best (IDQL's selection, Hansen-Estruch et al. 2023), or one
drawn from ``softmax(Q / temperature)`` for exploration.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from aed_rl.modules._checks import check_positive_int, check_shape
from aed_rl.modules.chunk_critic import ChunkCritic
from aed_rl.modules.sampler import FlowMatchingSampler, deterministic_sampling
from aed_rl.modules.sampler_planner import SamplerPlanner

__all__ = ["BestOfNPlanner", "ENSEMBLE_REDUCTIONS", "check_selection", "ensemble_score", "sample_candidates",
           "selection_statistics"]

#: How the critic's ensemble values of one chunk become its score: the pessimistic minimum (clipped
#: double-Q) or the mean.
ENSEMBLE_REDUCTIONS = ("min", "mean")


def ensemble_score(values: torch.Tensor, reduction: str = "min") -> torch.Tensor:
    """``[*B, n]``: the candidates' scores from a critic's ensemble ``values [*B, n, E]`` (one of
    :data:`ENSEMBLE_REDUCTIONS`)."""
    return values.amin(-1) if reduction == "min" else values.mean(-1)


def check_selection(owner: str, reduction: str, noise_scale: float) -> None:
    """Refuses a ``reduction`` outside :data:`ENSEMBLE_REDUCTIONS` or a ``noise_scale`` that is not above 0,
    naming ``owner`` (the planner being built)."""
    if reduction not in ENSEMBLE_REDUCTIONS:
        raise ValueError(f"{owner}: reduction={reduction!r}; expected one of {ENSEMBLE_REDUCTIONS}")
    if not noise_scale > 0:
        raise ValueError(f"{owner}: noise_scale must be > 0, got {noise_scale!r}")


def sample_candidates(sampler: FlowMatchingSampler, tensordict: TensorDictBase, n: int,
                      noise_scale: float = 1.0) -> torch.Tensor:
    """``n`` chunks of each observation, as executed (clamped to ``[-1, 1]``) ``[B, n, H, d_f]``, in one
    :meth:`~aed_rl.modules.FlowMatchingSampler.sample_many` call. Candidate 0 starts from ``N(0, I)`` noise
    (the chunk ``n = 1`` samples); the others from ``N(0, noise_scale^2 I)``: above 1, wider than the policy's
    own samples, for a policy whose noises all map to nearly one chunk. Under a deterministic exploration
    type every candidate starts from zero noise."""
    if noise_scale == 1.0 or deterministic_sampling():
        return sampler.sample_many(tensordict, n).clamp(-1.0, 1.0)
    batch = tensordict.batch_size[0] if tensordict.batch_dims else 1
    noise = torch.randn(batch, n, sampler.horizon, sampler.action_dim, device=sampler.taus.device,
                        dtype=sampler.model.param_dtype)
    noise[:, 1:] *= noise_scale
    return sampler.sample_many(tensordict, n, noise=noise).clamp(-1.0, 1.0)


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
        noise_scale: the candidates' initial noise scale but candidate 0's (:func:`sample_candidates`).

    Attributes:
        last_scores: ``[B, n]``, the scores of the last call's candidates (``None`` before a call or at
            ``n = 1``); ``last_choice``: ``long [B]``, the candidate each observation executes.
    """

    def __init__(self, sampler: FlowMatchingSampler, critic: ChunkCritic, *, n: int = 16, temperature: float = 0.0,
                 reduction: str = "min", margin: float = 0.0, noise_scale: float = 1.0) -> None:
        super().__init__(sampler)
        check_positive_int("BestOfNPlanner", "n", n)
        if not temperature >= 0:
            raise ValueError(f"BestOfNPlanner: temperature must be >= 0, got {temperature!r}")
        if not margin >= 0:
            raise ValueError(f"BestOfNPlanner: margin must be >= 0, got {margin!r}")
        check_selection("BestOfNPlanner", reduction, noise_scale)
        if critic.action_dim != sampler.action_dim or critic.chunk_steps > sampler.horizon:
            raise ValueError(f"BestOfNPlanner: the critic scores {critic.chunk_steps} actions of {critic.action_dim} "
                             f"dimensions, the sampler's chunks are {sampler.horizon} x {sampler.action_dim}")
        self.critic = critic
        self.n, self.temperature, self.reduction, self.margin = n, float(temperature), reduction, float(margin)
        self.noise_scale = float(noise_scale)
        self.last_scores: torch.Tensor | None = None
        self.last_choice: torch.Tensor | None = None

    def score(self, values: torch.Tensor) -> torch.Tensor:
        """``[*B, n]``: the candidates' scores from the critic's ensemble ``values [*B, n, E]``."""
        return ensemble_score(values, self.reduction)

    def choose(self, scores: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``long [B]``: the candidate each observation executes, from ``scores [B, n]`` (the softmax draw
        only with ``explore`` and a temperature; the margin's anchor on candidate 0 either way)."""
        if explore and self.temperature > 0:
            choice = torch.multinomial(torch.softmax(scores / self.temperature, dim=-1), 1)[:, 0]
        else:
            choice = scores.argmax(-1)
        if self.margin > 0:
            sure = scores.gather(-1, choice[:, None])[:, 0] > scores[:, 0] + self.margin
            choice = torch.where(sure, choice, torch.zeros_like(choice))
        return choice

    @torch.inference_mode()
    def candidates(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` chunks of each observation, as executed (clamped) ``[B, n, H, d_f]``, and the critic's
        ensemble values of each ``[B, n, E]``."""
        candidates = sample_candidates(self.sampler, tensordict, self.n, self.noise_scale)
        return candidates, self.critic.value(self.critic.read_observation(tensordict)[:, None], candidates)

    @torch.inference_mode()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The executed chunk of each observation ``[B, H, d_f]`` (normalised actions)."""
        if self.n == 1:
            self.last_scores, self.last_choice = None, None
            return self.sampler.sample(tensordict)
        candidates, values = self.candidates(tensordict)
        scores = self.score(values)
        choice = self.choose(scores, explore=not deterministic_sampling())
        self.last_scores, self.last_choice = scores, choice
        return candidates[torch.arange(len(choice), device=choice.device), choice]


def selection_statistics(planner: BestOfNPlanner, values: torch.Tensor) -> dict[str, float]:
    """How far to trust ``planner``'s choice among its candidates, from the critic's ensemble values
    ``values [M, n, E]`` of ``n`` candidates on ``M`` observations (:meth:`BestOfNPlanner.candidates`; the
    choice as evaluations make it, without exploration). Means over the observations of:

    - ``changed``: the share where the choice is not candidate 0 (the policy's own chunk, what ``N = 1`` runs);
    - ``gain``: the chosen candidate's score minus candidate 0's, what the critic expects to win;
    - ``candidate_range``: the best candidate's score minus the worst's;
    - ``member_spread``: the ensemble's highest value of a candidate minus its lowest, over the candidates:
      how much the members disagree on one chunk's value (what the pessimistic minimum acts on);
    - ``gain_spread``: the members' highest gain of the chosen candidate over candidate 0 minus their lowest:
      how much they disagree on the advantage itself (a value offset shared by a member's candidates cancels);
    - ``member_agreement``: the share of members whose own best candidate is the chosen one (``1 / n`` by
      chance; 1 when every member ranks the same chunk first).

    A ``gain`` below the ``gain_spread`` is a choice within the critic's own disagreement.
    """
    check_shape("selection_statistics values", values, ("M", planner.n, "E"))
    values = values.float()
    scores = planner.score(values)
    choice = planner.choose(scores)
    chosen = scores.gather(-1, choice[:, None])[:, 0]
    member_gains = values[torch.arange(len(choice)), choice] - values[:, 0]  # [M, E]
    members_best = values.argmax(-2)  # [M, E]
    return {"observations": values.shape[0], "candidates": values.shape[1], "members": values.shape[2],
            "changed": (choice != 0).float().mean().item(),
            "gain": (chosen - scores[:, 0]).mean().item(),
            "candidate_range": (scores.amax(-1) - scores.amin(-1)).mean().item(),
            "member_spread": (values.amax(-1) - values.amin(-1)).mean().item(),
            "gain_spread": (member_gains.amax(-1) - member_gains.amin(-1)).mean().item(),
            "member_agreement": (members_best == choice[:, None]).float().mean().item()}
