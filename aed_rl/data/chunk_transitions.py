"""The macro-step view of an episode: one transition per executed chunk (Q-chunking, Li, Zhou & Levine 2025).

A policy that executes ``n`` actions per chunk visits observations ``o_0, o_n, o_2n, ...``; from ``o_{kn}``
the chunk ``a_{kn : kn+L}`` runs (``L = n``, fewer at the episode's end) and earns
``R_k = sum_{i<L} gamma^i r_{kn+i}``; the critic bootstraps from ``o_{kn+L}`` with ``gamma^L``, or not at all
where the episode terminated within the chunk. An episode cut by the step limit is not terminal: its last
chunk bootstraps from the observation after the last step.

Rewards are Meta-World's dense shaped reward, or the sparse success reward (:func:`success_reward`): 1 at the
first step that solves the task, which ends the episode there.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["ChunkTransitions", "chunk_transitions", "success_reward", "REWARDS"]

#: The rewards a critic can learn from: Meta-World's shaped reward, or 1 at the first success.
REWARDS = ("dense", "success")


@dataclass
class ChunkTransitions:
    """One episode's chunk transitions, ``M`` of them.

    Attributes:
        start: ``long [M]``, the step of each chunk's observation (``0, n, 2n, ...``).
        length: ``long [M]``, the actions each chunk executed (``n``, fewer for the last one).
        reward: ``[M]``, ``R_k = sum_{i<L} gamma^i r``.
        discount: ``[M]``, the bootstrap factor ``gamma^L``, 0 where the episode terminated in the chunk.
        next_start: ``long [M]``, the step of the observation the chunk ends in (``T`` after the last step).
    """

    start: torch.Tensor
    length: torch.Tensor
    reward: torch.Tensor
    discount: torch.Tensor
    next_start: torch.Tensor


def success_reward(success: torch.Tensor) -> tuple[torch.Tensor, int, bool]:
    """The sparse reward of an episode's success flags ``bool [T]``: ``(reward [T], steps, terminal)``, 1 at
    the first solving step and 0 before it; the episode ends there (``steps`` = that step + 1,
    ``terminal``), or runs its ``T`` steps unsolved (not terminal).

    Examples:
        >>> success_reward(torch.tensor([False, False, True, True]))
        (tensor([0., 0., 1.]), 3, True)
    """
    solved = success.nonzero()
    if len(solved) == 0:
        return torch.zeros(len(success)), len(success), False
    steps = int(solved[0]) + 1
    reward = torch.zeros(steps)
    reward[-1] = 1.0
    return reward, steps, True


def chunk_transitions(reward: torch.Tensor, chunk_steps: int, gamma: float, *, terminal: bool) -> ChunkTransitions:
    """The chunk transitions of one episode of ``T = len(reward)`` steps (``reward [T]``, ``r_t`` earned by
    action ``t``), executing ``chunk_steps`` actions per chunk; ``terminal``: whether the episode ended by
    termination (success under the sparse reward) rather than by the step limit.

    Examples:
        >>> t = chunk_transitions(torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0]), 2, 0.5, terminal=True)
        >>> t.start.tolist(), t.reward.tolist(), t.discount.tolist(), t.next_start.tolist()
        ([0, 2, 4], [1.5, 1.5, 1.0], [0.25, 0.25, 0.0], [2, 4, 5])
    """
    if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
        raise ValueError(f"chunk_transitions: chunk_steps must be a positive int, got {chunk_steps!r}")
    if not 0 < gamma <= 1:
        raise ValueError(f"chunk_transitions: gamma must lie in (0, 1], got {gamma!r}")
    if reward.ndim != 1 or len(reward) == 0:
        raise ValueError(f"chunk_transitions: reward: expected a non-empty [T], got {list(reward.shape)}")
    T = len(reward)
    start = torch.arange(0, T, chunk_steps)
    length = (T - start).clamp(max=chunk_steps)
    powers = gamma ** torch.arange(chunk_steps, dtype=torch.float64)
    padded = torch.zeros(len(start) * chunk_steps, dtype=torch.float64)
    padded[:T] = reward.double()
    returns = (padded.view(-1, chunk_steps) * powers).sum(-1)
    discount = gamma ** length.double()
    if terminal:
        discount[-1] = 0.0
    return ChunkTransitions(start=start, length=length, reward=returns.to(reward.dtype), discount=discount.to(reward.dtype),
                            next_start=start + length)
