"""The scripted expert's action chunk at a state the learner visited (the label of interactive imitation).

At a learner's state the env's simulator is saved (:meth:`MetaWorldEnv.save_state`), the expert acts for
``horizon`` steps on the physics alone (no frame rendered: ``FRAME_REQUEST_KEY`` False), and the simulator
is put back, so the learner's episode goes on exactly as if nothing had happened.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from aed_rl.keys import ACTION_KEY, FRAME_REQUEST_KEY, SIMULATOR_STATE_KEY

__all__ = ["expert_chunk"]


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
