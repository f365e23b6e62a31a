"""The scripted expert's action chunk at a state the learner visited (the label of interactive imitation).

At a learner's state the env's simulator is saved (:meth:`MetaWorldEnv.save_state`), the expert acts for
``horizon`` steps on the physics alone (no frame rendered: ``FRAME_REQUEST_KEY`` False), and the simulator
is put back, so the learner's episode goes on exactly as if nothing had happened.

:class:`ExpertLabeller` does it inside an env, every ``n`` steps of an episode: where a policy that executes
``n`` actions of each chunk replans, so every chunk the learner plans has the expert's beside it.
"""
from __future__ import annotations

import time

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform, TransformedEnv

from aed_rl.keys import (
    ACTION_KEY,
    EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_VALID_KEY,
    EXPERT_LABEL_SECONDS_KEY,
    EXPERT_LABEL_STEPS_KEY,
    FRAME_REQUEST_KEY,
    SIMULATOR_STATE_KEY,
)

__all__ = ["expert_chunk", "ExpertLabeller"]


@torch.no_grad()
def expert_chunk(env, expert: TensorDictModule, observation: TensorDictBase, horizon: int) -> torch.Tensor:
    """The expert's next ``horizon`` actions from ``env``'s current state; ``env`` is left as it was.

    Args:
        env: an unbatched env with ``save_state`` / ``load_state`` (e.g. :class:`MetaWorldEnv`) whose
            current state ``observation`` was observed in.
        expert: reads ``SIMULATOR_STATE_KEY``, writes ``ACTION_KEY`` (:func:`~aed_rl.collectors.make_expert`).
        observation: the env's latest observation (it holds ``SIMULATOR_STATE_KEY``).
        horizon: ``H``, the chunk length.

    Returns:
        ``float32 [T, d_a]``: the expert's actions, ``T = H`` unless the expert's episode ends (success or
        the step limit) after ``T < H`` steps.

    Raises:
        ValueError: ``horizon`` < 1, an env that cannot save its state, or no ``SIMULATOR_STATE_KEY``.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"expert_chunk: horizon must be a positive int, got {horizon!r}")
    if not (hasattr(env, "save_state") and hasattr(env, "load_state")):
        raise ValueError(f"expert_chunk: {type(env).__name__} cannot save and restore its simulator state "
                         "(save_state/load_state); the expert's chunk needs it")
    if SIMULATOR_STATE_KEY not in observation.keys(True):
        raise ValueError(f"expert_chunk: the observation has no {SIMULATOR_STATE_KEY!r} for the expert to read")
    saved = env.save_state()
    td = TensorDict({SIMULATOR_STATE_KEY: observation.get(SIMULATOR_STATE_KEY)})
    actions = []
    try:
        for _ in range(horizon):
            action = expert(td).get(ACTION_KEY).clone()
            actions.append(action)
            out = env.step(TensorDict({ACTION_KEY: action, FRAME_REQUEST_KEY: torch.tensor(False)})).get("next")
            if out.get("done").any():
                break
            td = TensorDict({SIMULATOR_STATE_KEY: out.get(SIMULATOR_STATE_KEY)})
    finally:
        env.load_state(saved)
    return torch.stack(actions)


class ExpertLabeller(Transform):
    """Labels an unbatched env's observations with the scripted expert's next ``horizon`` actions.

    At episode steps ``t = 0, every, 2 every, ...`` (the reset is ``t = 0``) that do not end the episode it
    writes :func:`expert_chunk` from the env's state: ``EXPERT_CHUNK_KEY`` ``float [H, d_f]`` (zeros past
    the expert's episode end), ``EXPERT_CHUNK_VALID_KEY`` ``bool [H]``, ``EXPERT_LABEL_STEPS_KEY`` (the
    physics steps it took) and ``EXPERT_LABEL_SECONDS_KEY`` (their wall time). Other steps get zeros and
    no valid step. The env's own episode is untouched (its simulator is restored after each label).

    Args:
        expert: reads ``SIMULATOR_STATE_KEY``, writes ``ACTION_KEY`` (:func:`~aed_rl.collectors.make_expert`).
        horizon: ``H``.
        every: ``n``, the label spacing: the policy's executed steps per chunk.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from aed_rl.collectors import make_env, make_expert
        >>> env = TransformedEnv(make_env("reach-v3", image_size=8), ExpertLabeller(make_expert("reach-v3"), 4, 2))
        >>> td = env.reset()
        >>> td["expert", "chunk"].shape, td["expert", "chunk_valid"].tolist()
        (torch.Size([4, 4]), [True, True, True, True])
        >>> env.rand_step(td)["next", "expert", "chunk_valid"].tolist()  # step 1: unlabelled
        [False, False, False, False]
        >>> env.close()
    """

    def __init__(self, expert: TensorDictModule, horizon: int, every: int) -> None:
        for name, value in (("horizon", horizon), ("every", every)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ExpertLabeller: {name} must be a positive int, got {value!r}")
        super().__init__()
        self.expert, self.horizon, self.every = expert, horizon, every
        self._t = 0

    def _base_env(self):
        parent = self.parent
        env = parent.base_env if isinstance(parent, TransformedEnv) else parent
        if env is None or env.batch_size != torch.Size([]):
            raise ValueError("ExpertLabeller: put it on an unbatched env (one per BatchedEnv slot)")
        return env

    def _label(self, observation: TensorDictBase) -> TensorDictBase:
        H, d_f = self.horizon, self._base_env().action_spec.shape[-1]
        chunk, valid = torch.zeros(H, d_f), torch.zeros(H, dtype=torch.bool)
        steps, seconds = 0, 0.0
        done = observation.get("done", None)
        if self._t % self.every == 0 and not (done is not None and bool(done.any())):
            start = time.perf_counter()
            actions = expert_chunk(self._base_env(), self.expert, observation, H)
            seconds = time.perf_counter() - start
            steps = actions.shape[0]
            chunk[:steps], valid[:steps] = actions, True
        observation.set(EXPERT_CHUNK_KEY, chunk)
        observation.set(EXPERT_CHUNK_VALID_KEY, valid)
        observation.set(EXPERT_LABEL_STEPS_KEY, torch.tensor(steps))
        observation.set(EXPERT_LABEL_SECONDS_KEY, torch.tensor(seconds))
        return observation

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._t = 0
        return self._label(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        return self._label(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        d_f = self._base_env().action_spec.shape[-1]
        observation_spec[EXPERT_CHUNK_KEY] = Unbounded((self.horizon, d_f), dtype=torch.float32)
        observation_spec[EXPERT_CHUNK_VALID_KEY] = Binary(n=self.horizon, shape=(self.horizon,), dtype=torch.bool)
        observation_spec[EXPERT_LABEL_STEPS_KEY] = Unbounded((), dtype=torch.int64)
        observation_spec[EXPERT_LABEL_SECONDS_KEY] = Unbounded((), dtype=torch.float32)
        return observation_spec
