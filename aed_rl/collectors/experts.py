"""Scripted experts as TorchRL policies (``TensorDictModule``s).

All experts read ``SIMULATOR_STATE_KEY`` and write ``ACTION_KEY``; they are
deterministic functions of the simulator state, so any batch shape works
(rows are handled one by one: these are NumPy controllers, not networks).
"""
from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from aed_rl.keys import ACTION_KEY, SIMULATOR_STATE_KEY

__all__ = ["MetaWorldExpert", "ReacherExpert", "PointMassExpert"]


class _RowwiseController(nn.Module):
    """Applies a NumPy controller ``f(state) -> action`` to every row of ``(..., d_sim)``."""

    def __init__(self, controller, action_dim: int) -> None:
        super().__init__()
        self.controller = controller
        self.action_dim = action_dim

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        rows = state.detach().reshape(-1, state.shape[-1]).to(torch.float64).numpy()
        actions = np.stack([self.controller(row) for row in rows]) if len(rows) else np.zeros((0, self.action_dim))
        return torch.as_tensor(actions, dtype=torch.float32).reshape(*state.shape[:-1], self.action_dim)


class MetaWorldExpert(TensorDictModule):
    """Meta-World's shipped scripted policy for ``task`` (``metaworld.policies``).

    Args:
        task: a Meta-World v3 task name, e.g. ``"reach-v3"``.

    Keyword Args:
        in_key: the 39-D Meta-World observation ``(..., 39)`` (default ``SIMULATOR_STATE_KEY``).
        out_key: the action ``(..., 4)`` in [-1, 1] (default ``ACTION_KEY``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> expert = MetaWorldExpert("reach-v3")
        >>> td = TensorDict({("observation", "simulator_state"): torch.zeros(39)}, [])
        >>> expert(td)["action"].shape
        torch.Size([4])
    """

    def __init__(self, task: str, *, in_key=SIMULATOR_STATE_KEY, out_key=ACTION_KEY) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"MetaWorldExpert: no scripted policy for {task!r}; available: {sorted(ENV_POLICY_MAP)}")
        policy = ENV_POLICY_MAP[task]()

        def act(obs: np.ndarray) -> np.ndarray:
            with warnings.catch_warnings():  # the policies warn on every saturated action
                warnings.simplefilter("ignore", UserWarning)
                return np.clip(policy.get_action(obs), -1.0, 1.0)

        super().__init__(_RowwiseController(act, 4), in_keys=[in_key], out_keys=[out_key])


def _pd(error: np.ndarray, velocity: np.ndarray, kp: float, kd: float) -> np.ndarray:
    return np.clip(kp * error - kd * velocity, -1.0, 1.0)


class PointMassExpert(TensorDictModule):
    """PD controller for dm_control ``point_mass-easy``: drive the mass to the target.

    Reads the simulator state ``(..., 6)`` = ``[position (2), velocity (2),
    target (2)]`` written by :class:`~aed_rl.collectors.dm_control_env.DMControlTaskEnv`
    and writes the 2-D force ``(..., 2)`` in [-1, 1].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("observation", "simulator_state"): torch.tensor([0.1, 0.0, 0, 0, 0, 0])}, [])
        >>> PointMassExpert()(td)["action"][0] < 0
        tensor(True)
    """

    def __init__(self, *, in_key=SIMULATOR_STATE_KEY, out_key=ACTION_KEY, kp: float = 20.0, kd: float = 2.0) -> None:
        def act(s: np.ndarray) -> np.ndarray:
            return _pd(s[4:6] - s[0:2], s[2:4], kp, kd)

        super().__init__(_RowwiseController(act, 2), in_keys=[in_key], out_keys=[out_key])


class ReacherExpert(TensorDictModule):
    """Controller for dm_control ``reacher``: inverse kinematics to the target, then joint PD.

    Reads the simulator state ``(..., 7)`` = ``[joint angles (2), joint
    velocities (2), target xy (2), link length (1)]`` (both links of the
    reacher have the same length) and writes joint torques ``(..., 2)`` in [-1, 1].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("observation", "simulator_state"): torch.tensor([0, 0, 0, 0, 0.1, 0.1, 0.12])}, [])
        >>> ReacherExpert()(td)["action"].shape
        torch.Size([2])
    """

    def __init__(self, *, in_key=SIMULATOR_STATE_KEY, out_key=ACTION_KEY, kp: float = 4.0, kd: float = 0.4) -> None:
        def act(s: np.ndarray) -> np.ndarray:
            q, dq, target, link = s[0:2], s[2:4], s[4:6], s[6]
            # Two-link IK with equal links: elbow angle from the law of cosines.
            distance = min(float(np.linalg.norm(target)), 2 * link - 1e-6)
            elbow = np.arccos(np.clip(distance**2 / (2 * link**2) - 1, -1.0, 1.0))
            # Pick the elbow solution closer to the current one (no flips mid-reach).
            if abs(_wrap(-elbow - q[1])) < abs(_wrap(elbow - q[1])):
                elbow = -elbow
            shoulder = np.arctan2(target[1], target[0]) - elbow / 2
            error = np.array([_wrap(shoulder - q[0]), _wrap(elbow - q[1])])
            return _pd(error, dq, kp, kd)

        super().__init__(_RowwiseController(act, 2), in_keys=[in_key], out_keys=[out_key])


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi
