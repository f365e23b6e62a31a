"""Frames on request: the env renders a step's camera views only when the policy asked for them.

A policy that reads the frame of only some steps (a chunk policy at its replans, ``AEDPolicy`` at the
steps its history samples) writes ``FRAME_REQUEST_KEY`` (``bool``) next to the action; the env's
``_step`` reads it and renders the new observation's views only where it is True or absent. A reset
always renders. An unrendered step's ``IMAGE_KEY`` is all zeros and its ``FRAME_RENDERED_KEY`` False,
so nothing can take it for a frame; the policies check the flag of every frame they read.

The request is declared in the env's state spec (an input of ``_step``: TorchRL's ``SerialEnv`` and
``ParallelEnv`` pass such keys to their workers) and in its observation spec, where every reset and
step outputs True: the default for the next step, which a policy overwrites (as TorchRL's
``TensorDictPrimer`` does for recurrent states). ``check_env_specs``, rollouts and collectors see an
ordinary stateful env. :class:`RenderEveryFrame` overrides every request (videos).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import Transform

from aed_rl.keys import FRAME_RENDERED_KEY, FRAME_REQUEST_KEY

__all__ = ["RenderEveryFrame", "frame_observation_spec", "frame_state_spec", "frame_requested", "frame_outputs"]


def _flag() -> Categorical:
    return Categorical(2, shape=(), dtype=torch.bool)


def frame_observation_spec() -> Composite:
    """The observation entries: ``FRAME_RENDERED_KEY`` and the default ``FRAME_REQUEST_KEY``, ``bool ()``."""
    return Composite({FRAME_RENDERED_KEY: _flag(), FRAME_REQUEST_KEY: _flag()})


def frame_state_spec() -> Composite:
    """The ``_step`` input: ``FRAME_REQUEST_KEY`` ``bool ()``."""
    return Composite({FRAME_REQUEST_KEY: _flag()})


def frame_requested(tensordict: TensorDictBase) -> bool:
    """Whether a ``_step`` input asks for the new observation's frames (True where the key is absent)."""
    request = tensordict.get(FRAME_REQUEST_KEY, None)
    return True if request is None else bool(request.any())


def frame_outputs(rendered: bool) -> dict:
    """The observation entries of a reset or step: whether it rendered, and the default request (True)."""
    return {FRAME_RENDERED_KEY: torch.tensor(rendered), FRAME_REQUEST_KEY: torch.tensor(True)}


class RenderEveryFrame(Transform):
    """Sets ``FRAME_REQUEST_KEY`` True on every step's input: the env renders every frame whatever the
    policy asks (e.g. an episode recorded as a video).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from aed_rl.collectors import MetaWorldEnv
        >>> env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=16, seed=0), RenderEveryFrame())
        >>> def lazy(td):
        ...     return td.set("action", torch.zeros(4)).set(FRAME_REQUEST_KEY, torch.tensor(False))
        >>> env.rollout(3, lazy)["next", "observation", "frame_rendered"].tolist()
        [True, True, True]
        >>> env.close()
    """

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(FRAME_REQUEST_KEY, torch.ones(tensordict.batch_size, dtype=torch.bool))
