"""The macro-step view of an episode: one transition per executed chunk (Q-chunking, Li, Zhou & Levine 2025).

A policy that executes ``n`` actions per chunk visits observations ``o_0, o_n, o_2n, ...``; from ``o_{kn}``
the chunk ``a_{kn : kn+L}`` runs (``L = n``, fewer at the episode's end) and earns
``R_k = sum_{i<L} gamma^i r_{kn+i}``; the critic bootstraps from ``o_{kn+L}`` with ``gamma^L``, or not at all
where the episode terminated within the chunk. An episode cut by the step limit is not terminal: its last
chunk bootstraps from the observation after the last step.

Rewards are the env's dense reward (Meta-World's shaped reward, kept per step by datasets with
``manifest.rewards``), or the sparse success reward (:func:`success_reward`): 1 for the action that solves the
task. Under both, the first success ends the episode there (evaluation and rollouts stop at it; the
demonstrations' steps recorded after it are left out). Under the dense reward that ending would cost the
rewards a shaped reward keeps paying for progress short of success (Meta-World pays an object grasped and
carried near its goal 7 to 10 a step, forever), so a critic would learn that finishing is worth less than
hovering. With ``absorbing_success`` the success is an absorbing state instead: it keeps paying what the
solving action earned (Meta-World: 10, its most), worth ``r / (1 - gamma)``. Which action solved it is each
row's ``NEXT_SUCCESS_KEY`` where the dataset keeps it; in a dataset written before that, the action before the
first solved observation (:func:`next_success`). :class:`ChunkTransitionSampler` gathers a dataset's
transitions as the batches a chunk critic trains on.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import Transform

from aed_rl.data.dataset import DemonstrationDataset
from aed_rl.data.normalization import MinMaxNormalizer
from aed_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    CHUNK_DISCOUNT_KEY,
    CURRENT_LATENT_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    NEXT_SUCCESS_KEY,
    REWARD_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    TASK_ID_KEY,
)

__all__ = ["ChunkTransitions", "ChunkTransitionSampler", "check_absorbing_success", "check_reward",
           "chunk_transitions", "next_success", "success_reward", "transition_buffer", "REWARDS",
           "TRANSITION_INDEX_KEY"]

#: The rewards a critic can learn from: Meta-World's shaped reward, or 1 at the first success.
REWARDS = ("dense", "success")
#: What a :func:`transition_buffer` stores: the index of each transition of its sampler ``long [*B]``.
TRANSITION_INDEX_KEY = "transition"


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


def next_success(success: torch.Tensor) -> torch.Tensor:
    """Whether each action solved the task ``bool [T]``, read from the observations' flags ``success [T]`` of
    an episode: the next observation's; the last action keeps its own observation's (its next one is not
    stored: exact for demonstrations recorded past their success, unknown for a rollout cut at it).

    Examples:
        >>> next_success(torch.tensor([False, False, True, True])).tolist()
        [False, True, True, True]
    """
    return torch.cat([success[1:], success[-1:]])


def success_reward(solved_by: torch.Tensor) -> tuple[torch.Tensor, int, bool]:
    """The sparse reward of an episode whose action ``t`` solved the task where ``solved_by [T]`` is True:
    ``(reward [T'], steps, terminal)``, 1 for the first solving action and 0 before it; the episode ends
    there (``steps = T'`` = that step + 1, ``terminal``), or runs its ``T`` steps unsolved (not terminal).

    Examples:
        >>> success_reward(torch.tensor([False, False, True, True]))
        (tensor([0., 0., 1.]), 3, True)
    """
    solved = solved_by.nonzero()
    if len(solved) == 0:
        return torch.zeros(len(solved_by)), len(solved_by), False
    steps = int(solved[0]) + 1
    reward = torch.zeros(steps)
    reward[-1] = 1.0
    return reward, steps, True


def chunk_transitions(reward: torch.Tensor, chunk_steps: int, gamma: float, *, terminal: bool,
                      terminal_value: float = 0.0) -> ChunkTransitions:
    """The chunk transitions of one episode of ``T = len(reward)`` steps (``reward [T]``, ``r_t`` earned by
    action ``t``), executing ``chunk_steps`` actions per chunk; ``terminal``: whether the episode ended by
    termination (success) rather than by the step limit. ``terminal_value``: the value of the state a
    terminal episode ends in, added to its last chunk's return discounted by ``gamma^L`` (0: the return
    ends there).

    Examples:
        >>> t = chunk_transitions(torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0]), 2, 0.5, terminal=True)
        >>> t.start.tolist(), t.reward.tolist(), t.discount.tolist(), t.next_start.tolist()
        ([0, 2, 4], [1.5, 1.5, 1.0], [0.25, 0.25, 0.0], [2, 4, 5])
        >>> chunk_transitions(torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0]), 2, 0.5, terminal=True,
        ...                   terminal_value=4.0).reward.tolist()  # the last chunk: 1 + 0.5 * 4
        [1.5, 1.5, 3.0]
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
        returns[-1] += discount[-1] * terminal_value
        discount[-1] = 0.0
    return ChunkTransitions(start=start, length=length, reward=returns.to(reward.dtype),
                            discount=discount.to(reward.dtype), next_start=start + length)


def check_reward(dataset: DemonstrationDataset, reward: str) -> None:
    """Raise ``ValueError`` unless ``dataset`` holds what ``reward`` (one of :data:`REWARDS`) reads."""
    if reward not in REWARDS:
        raise ValueError(f"reward={reward!r}; expected one of {REWARDS}")
    if reward == "dense" and not dataset.manifest.rewards:
        raise ValueError(f"{dataset.path} holds no per-step rewards ({REWARD_KEY!r}; written before aed_rl recorded "
                         "them): use reward='success', or collect the data again")


def check_absorbing_success(owner: str, absorbing_success: bool, reward: str, gamma: float) -> None:
    """Raise ``ValueError`` (prefixed ``owner``) where an absorbing success cannot apply: under the success
    reward (its 1 is the whole return) or at ``gamma >= 1`` (the absorbing state's ``r / (1 - gamma)`` is
    infinite)."""
    if absorbing_success and reward != "dense":
        raise ValueError(f"{owner}: absorbing_success=True applies to reward='dense' only (reward={reward!r}: the "
                         "success pays 1 once, which is its whole return)")
    if absorbing_success and gamma >= 1:
        raise ValueError(f"{owner}: an absorbing success needs gamma < 1 (its value r / (1 - gamma) is infinite at "
                         "gamma = 1)")


class ChunkTransitionSampler:
    """Every chunk transition of ``dataset``'s episodes under ``reward``, gathered into batches.

    Transition ``i`` starts at dataset row ``rows[i]``; a batch (``sampler(index)``, ``index: long [B]``) holds
    what :class:`~aed_rl.objectives.ChunkCriticLoss` reads: ``CURRENT_LATENT_KEY`` ``[B, R, c_z]``, the
    normalised ``STATE_KEY`` ``[B, d_s]`` and ``INSTRUCTION_EMBEDDING_KEY`` ``[B, T_c, d_c]`` at the chunk's
    start and under ``"next"`` where it ends, the executed chunk ``ACTION_CHUNK_KEY`` ``[B, n, d_f]``
    (normalised; a chunk of fewer than ``n`` executed actions repeats its last one), the return ``("next", "reward")`` and
    ``CHUNK_DISCOUNT_KEY`` ``[B]``.

    A chunk that ends after an unsolved episode's last stored step is left out: the observation it ends in
    is not in the dataset. A terminal chunk (it reaches the first success) does not bootstrap; its
    ``"next"`` observation is the episode's solving step, read but weighted 0.

    Args:
        dataset: the episodes.
        latents: ``[N, R, c_z]``, the frozen VAE's latents of every row (the stages' cache).
        instructions: ``[n_tasks, T_c, d_c]``, each task's instruction embedding.
        states: the state's min-max statistics (the policy's).

    Keyword Args:
        chunk_steps: ``n``, the actions the policy executes per chunk.
        gamma: the per-step discount.
        reward: one of :data:`REWARDS`.
        reward_scale: multiplies every reward (Meta-World's dense reward, 0 to 10 a step, sums to hundreds
            an episode; a critic fits values of order 1 far faster).
        absorbing_success: under ``reward="dense"``, the chunk that reaches the success bootstraps with the
            absorbing success state's value ``r_T / (1 - gamma)`` (``r_T``: the solving action's reward);
            False: its return ends there (module docstring). Refused under the success reward, whose 1 is its
            whole return.
        normalizer: the actions' statistics (default the dataset's).

    Raises:
        ValueError: ``latents`` not one per row; ``reward="dense"`` on a dataset without rewards; no
            transition (every episode too short to bootstrap); an absorbing success at ``gamma = 1`` or under
            the success reward.
    """

    def __init__(self, dataset: DemonstrationDataset, latents: torch.Tensor, instructions: torch.Tensor,
                 states: MinMaxNormalizer, *, chunk_steps: int, gamma: float, reward: str = "success",
                 reward_scale: float = 1.0, absorbing_success: bool = False,
                 normalizer: MinMaxNormalizer | None = None) -> None:
        if latents.ndim != 3 or len(latents) != len(dataset):
            raise ValueError(f"ChunkTransitionSampler: latents: expected [{len(dataset)}, R, c_z] (one per row of "
                             f"{dataset.path}), got {list(latents.shape)}")
        check_absorbing_success("ChunkTransitionSampler", absorbing_success, reward, gamma)
        check_reward(dataset, reward)
        outcome = dataset.manifest.rewards  # the dataset keeps whether each action solved the task
        success = dataset.steps.get(NEXT_SUCCESS_KEY if outcome else SUCCESS_KEY)
        dense = dataset.steps.get(REWARD_KEY) if reward == "dense" else None
        rows, next_rows, lengths, rewards, discounts = [], [], [], [], []
        for ep in dataset.manifest.episodes:
            start, length = ep["start"], ep["length"]
            flags = success[start:start + length]
            earned, steps, terminal = success_reward(flags if outcome else next_success(flags))
            if dense is not None:
                earned = dense[start:start + steps].float()
            # the absorbing state's value
            after = float(earned[-1]) / (1.0 - gamma) if absorbing_success and terminal else 0.0
            t = chunk_transitions(earned, chunk_steps, gamma, terminal=terminal, terminal_value=after)
            keep = (t.next_start < length) | (t.discount == 0)  # the observation it ends in is stored
            rows.append(start + t.start[keep])
            next_rows.append(start + t.next_start[keep].clamp(max=steps - 1))
            lengths.append(t.length[keep])
            rewards.append(t.reward[keep])
            discounts.append(t.discount[keep])
        self.rows, self.next_rows, self.lengths = torch.cat(rows), torch.cat(next_rows), torch.cat(lengths)
        self.reward, self.discount = torch.cat(rewards) * reward_scale, torch.cat(discounts)
        if not len(self.rows):
            raise ValueError(f"ChunkTransitionSampler: no episode of {dataset.path} has a chunk of {chunk_steps} "
                             "actions with a stored observation after it")
        self.dataset, self.latents, self.instructions, self.states = dataset, latents, instructions, states
        self.normalizer = dataset.normalizer if normalizer is None else normalizer
        self.chunk_steps = chunk_steps

    def __len__(self) -> int:
        return len(self.rows)

    def _observation(self, rows: torch.Tensor) -> dict:
        """What the critic reads at dataset ``rows``."""
        steps = self.dataset.steps
        return {CURRENT_LATENT_KEY: self.latents[rows],
                STATE_KEY: self.states.normalize(steps.get(STATE_KEY)[rows].float()),
                INSTRUCTION_EMBEDDING_KEY: self.instructions[steps.get(TASK_ID_KEY)[rows]]}

    def __call__(self, index: torch.Tensor) -> TensorDict:
        rows, next_rows = self.rows[index], self.next_rows[index]
        last = rows + self.lengths[index] - 1  # a shorter chunk repeats its last executed action
        steps = torch.minimum(rows[:, None] + torch.arange(self.chunk_steps), last[:, None])
        chunk = self.normalizer.normalize(self.dataset.steps.get(ACTION_KEY)[steps.flatten()].float())
        batch = len(index)
        return TensorDict({
            **self._observation(rows),
            ACTION_CHUNK_KEY: chunk.reshape(batch, self.chunk_steps, -1),
            CHUNK_DISCOUNT_KEY: self.discount[index],
            "next": TensorDict({**self._observation(next_rows), "reward": self.reward[index]}, batch_size=[batch]),
        }, batch_size=[batch])


class _TransitionTransform(Transform):
    """Replay-buffer transform: sampled :data:`TRANSITION_INDEX_KEY` -> the :class:`ChunkTransitionSampler` batch."""

    def __init__(self, sampler: ChunkTransitionSampler) -> None:
        super().__init__(in_keys=[TRANSITION_INDEX_KEY], out_keys=[])
        self.sampler = sampler

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.sampler(tensordict.get(TRANSITION_INDEX_KEY).reshape(-1)).reshape(tensordict.shape)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)


def transition_buffer(sampler: ChunkTransitionSampler, batch_size: int) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer over ``sampler``'s transitions, uniformly, ``batch_size`` a batch (mix several
    with ``ReplayBufferEnsemble``, as :func:`~aed_rl.finetuning.mixed_buffer` does)."""
    index = TensorDict({TRANSITION_INDEX_KEY: torch.arange(len(sampler))}, batch_size=[len(sampler)])
    return TensorDictReplayBuffer(storage=TensorStorage(index), sampler=RandomSampler(), batch_size=batch_size,
                                  transform=_TransitionTransform(sampler))
