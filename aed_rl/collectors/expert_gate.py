"""``ExpertGate``: who executes each chunk of a learner's rollout, the learner or the scripted expert.

Interactive imitation rolls the learner out, lets the expert label (and sometimes take over) what it does.
The gate wraps a :class:`~aed_rl.modules.ChunkPolicy` (the AED policy or a baseline's) in an env labelled by
:class:`~aed_rl.collectors.ExpertLabeller`; at each replan it compares the learner's new chunk with the
expert's label of the same state and decides, per env, which one is executed for the next ``n`` steps:

- ``"learner"`` (DAgger's beta = 0): always the learner's;
- ``"dagger"`` (Ross et al. 2011): the expert's with probability ``beta``, drawn per chunk;
- ``"hg"`` (HG-DAgger, Kelly et al. 2019): the expert's when the two chunks disagree by more than
  ``threshold`` (mean ``||a_learner - a_expert||_2`` over the ``n`` steps to execute), or when progress
  stalls: the state moved less than ``stall_distance`` over each of the last ``stall_chunks`` chunks.

An expert chunk is executed through the learner's plan, so the learner's action history holds what was
executed: the history it reads next, as a dataset of the rollout stores it.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from aed_rl.keys import (
    DISAGREEMENT_KEY,
    EXPERT_ACTED_KEY,
    EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_VALID_KEY,
    LEARNER_ACTION_KEY,
    PLAN_STEP_KEY,
    STATE_KEY,
)
from aed_rl.modules import ChunkPolicy

__all__ = ["ExpertGate", "GATE_MODES"]

GATE_MODES = ("learner", "dagger", "hg")


class ExpertGate(TensorDictModuleBase):
    """The learner's receding-horizon policy with the expert taking over some of its chunks.

    Reads what ``learner`` reads plus ``EXPERT_CHUNK_KEY`` ``[*B, H_e, d_f]`` and
    ``EXPERT_CHUNK_VALID_KEY`` ``[*B, H_e]`` (env units; a label at every replanning step, as an
    :class:`~aed_rl.collectors.ExpertLabeller` with ``every = learner.execute_steps`` writes them). Writes
    the learner's outputs and, per step: ``EXPERT_ACTED_KEY`` ``bool [*B]``, ``LEARNER_ACTION_KEY``
    ``[*B, d_f]`` (the learner's own action, executed or not) and ``DISAGREEMENT_KEY`` ``[*B]``.

    Args:
        learner: the policy; the gate takes over its replanning (``learner.chunk_gate``).

    Keyword Args:
        mode: one of :data:`GATE_MODES`.
        beta: the expert's share of chunks (``"dagger"``).
        threshold: disagreement above which the expert takes over (``"hg"``; env action units).
        stall_chunks: chunks of no progress before the expert takes over (``"hg"``; 0: never for stalling).
        stall_distance: the least state change ``||s_t - s_{t-n}||_2`` over a chunk that is progress.

    Raises:
        ValueError: (at a replan) no label where the learner replans, a label shorter than the ``n``
            steps the expert would execute, or labels of another action size.
    """

    def __init__(self, learner: ChunkPolicy, *, mode: str = "learner", beta: float = 0.0, threshold: float = 0.5,
                 stall_chunks: int = 0, stall_distance: float = 1e-3) -> None:
        super().__init__()
        if mode not in GATE_MODES:
            raise ValueError(f"ExpertGate: mode={mode!r}; expected one of {GATE_MODES}")
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"ExpertGate: beta={beta} must lie in [0, 1]")
        if threshold < 0 or stall_chunks < 0 or stall_distance < 0:
            raise ValueError(f"ExpertGate: threshold={threshold}, stall_chunks={stall_chunks} and "
                             f"stall_distance={stall_distance} must be >= 0")
        self.learner, self.mode, self.beta, self.threshold = learner, mode, beta, threshold
        self.stall_chunks, self.stall_distance = stall_chunks, stall_distance
        learner.chunk_gate = self._gate
        self.in_keys = list(dict.fromkeys([*learner.in_keys, EXPERT_CHUNK_KEY, EXPERT_CHUNK_VALID_KEY]))
        self.out_keys = [*learner.out_keys, EXPERT_ACTED_KEY, LEARNER_ACTION_KEY, DISAGREEMENT_KEY]
        self.reset()

    def reset(self) -> None:
        """Forget every env's chunks (with the learner's plans)."""
        self.learner.reset()
        self._learner_chunk = self._expert_chunk = self._expert_valid = self._acted = self._idle = None
        self._last_state = self._stalled = None

    def _fresh(self, batch: int, horizon: int, action_dim: int) -> None:
        self._learner_chunk = torch.zeros(batch, horizon, action_dim)
        self._expert_chunk = torch.zeros(batch, horizon, action_dim)
        self._expert_valid = torch.zeros(batch, horizon, dtype=torch.bool)
        self._acted = torch.zeros(batch, dtype=torch.bool)
        self._idle = torch.zeros(batch, dtype=torch.bool)
        self._last_state = None
        self._stalled = torch.zeros(batch, dtype=torch.long)

    def _gate(self, td: TensorDictBase, rows: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """``learner.chunk_gate``: the chunk each replanning env ``rows`` executes (normalised ``[n, H, d_f]``,
        on the learner's device; the gate itself works on the CPU, where the env's labels are)."""
        device, plan = plan.device, plan.cpu()
        batch, (horizon, action_dim) = max(td.batch_size.numel(), 1), plan.shape[1:]
        n = self.learner.execute_steps
        if self._acted is None or self._acted.shape[0] != batch:
            self._fresh(batch, horizon, action_dim)
        label, valid = td.get(EXPERT_CHUNK_KEY, None), td.get(EXPERT_CHUNK_VALID_KEY, None)
        if label is None or valid is None:
            raise ValueError(f"ExpertGate: no {EXPERT_CHUNK_KEY!r} / {EXPERT_CHUNK_VALID_KEY!r} in the env's "
                             "observation: wrap each env in an ExpertLabeller")
        label, valid = label.reshape(batch, *label.shape[-2:])[rows].float(), valid.reshape(batch, -1)[rows]
        if label.shape[-1] != action_dim:
            raise ValueError(f"ExpertGate: expert labels have {label.shape[-1]} action dims, the learner "
                             f"{action_dim}")
        # an episode start without a label is a BatchedEnv slot gone idle (its queue ran out): nothing to gate
        # until its next start
        start = td.get("is_init", torch.zeros(batch, dtype=torch.bool)).reshape(batch)[rows]
        unlabelled = ~valid[:, 0]
        self._idle[rows] = torch.where(start, unlabelled, self._idle[rows])
        if (wrong := unlabelled & ~self._idle[rows]).any():
            raise ValueError(f"ExpertGate: env(s) {rows[wrong].tolist()} have no expert label where the learner "
                             f"replans: label every {n} steps (ExpertLabeller(every={n}))")
        if label.shape[1] < min(n, horizon) and self.mode != "learner":
            raise ValueError(f"ExpertGate: expert labels of {label.shape[1]} steps cannot cover the {n} "
                             "steps the expert would execute")
        expert = torch.zeros(len(rows), horizon, action_dim)
        expert_valid = torch.zeros(len(rows), horizon, dtype=torch.bool)
        m = min(horizon, label.shape[1])
        expert[:, :m], expert_valid[:, :m] = label[:, :m], valid[:, :m]
        learner = self.learner.env_actions(plan)
        distance = torch.linalg.vector_norm(learner - expert, dim=-1)  # [n, H]
        covered = expert_valid[:, :n]
        disagreement = (distance[:, :n] * covered).sum(-1) / covered.sum(-1).clamp_min(1)

        takeover = torch.zeros(len(rows), dtype=torch.bool)
        if self.mode == "dagger" and self.beta > 0:
            takeover = torch.rand(len(rows)) < self.beta
        elif self.mode == "hg":
            takeover = (disagreement > self.threshold) | self._stall(td, rows, batch)
        self._learner_chunk[rows], self._expert_chunk[rows], self._expert_valid[rows] = learner, expert, expert_valid
        takeover &= ~unlabelled
        self._acted[rows] = takeover
        if not takeover.any():
            return plan.to(device)
        # the expert's chunk, its last action repeated past the end of its episode
        last = (expert_valid.sum(-1) - 1).clamp_min(0)
        filled = torch.where(expert_valid[..., None], expert, expert[torch.arange(len(rows)), last][:, None])
        return torch.where(takeover[:, None, None], self.learner.normalised_actions(filled), plan).to(device)

    def _stall(self, td: TensorDictBase, rows: torch.Tensor, batch: int) -> torch.Tensor:
        """``bool [n]``: the replanning envs whose state moved less than ``stall_distance`` over each of the
        last ``stall_chunks`` chunks (an env's first chunk starts the count)."""
        state = td.get(STATE_KEY).reshape(batch, -1).float()
        if self._last_state is None:
            self._last_state = state.clone()
        moved = torch.linalg.vector_norm(state[rows] - self._last_state[rows], dim=-1)
        start = td.get("is_init", torch.zeros(batch, dtype=torch.bool)).reshape(batch)[rows]
        still = (moved < self.stall_distance) & ~start
        self._stalled[rows] = torch.where(still, self._stalled[rows] + 1, 0)
        self._last_state[rows] = state[rows]
        return (self._stalled[rows] >= self.stall_chunks) if self.stall_chunks else torch.zeros_like(still)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.learner(tensordict)
        batch = max(tensordict.batch_size.numel(), 1)
        shape = tensordict.batch_size
        if self._acted is None or self._acted.shape[0] != batch:
            raise ValueError("ExpertGate: the learner did not replan through the gate (was learner.chunk_gate "
                             "replaced?)")
        cursor = tensordict.get(PLAN_STEP_KEY).reshape(batch)
        index = torch.arange(batch)
        learner = self._learner_chunk[index, cursor]
        expert_valid = self._expert_valid[index, cursor]
        distance = torch.linalg.vector_norm(learner - self._expert_chunk[index, cursor], dim=-1)
        tensordict.set(EXPERT_ACTED_KEY, self._acted.clone().reshape(shape))
        tensordict.set(LEARNER_ACTION_KEY, learner.reshape(*shape, -1))
        tensordict.set(DISAGREEMENT_KEY, torch.where(expert_valid, distance, torch.nan).reshape(shape))
        return tensordict
