"""dm_control suite tasks as TorchRL envs with the same keys as :class:`MetaWorldEnv`.

Built on TorchRL's ``DMControlWrapper`` around a loaded suite env
(``DMControlEnv(render_kwargs=...)`` leaks the kwargs into the task in
TorchRL 0.14.1). Frames come from a :class:`CameraRig` on the physics, not from
dm_control's own renderer, so shadows/reflections are off and every env draws
its own scene.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorData, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import DMControlWrapper

from aed_rl.collectors.cameras import CameraRig
from aed_rl.collectors.frame_requests import frame_observation_spec, frame_outputs, frame_requested, frame_state_spec
from aed_rl.collectors.instructions import DM_CONTROL_INSTRUCTIONS
from aed_rl.collectors.rendering import select_mujoco_gl
from aed_rl.keys import FRAME_RENDERED_KEY, FRAME_REQUEST_KEY, INSTRUCTION_KEY, SUCCESS_KEY

__all__ = ["DMControlTaskEnv", "DM_CONTROL_TASKS"]


@dataclass(frozen=True)
class _TaskInfo:
    cameras: tuple[str, ...]
    #: physics -> the vector the scripted expert reads.
    simulator_state: Callable[[object], np.ndarray]
    #: physics -> whether the task is solved now.
    success: Callable[[object], bool]


def _reacher_state(physics) -> np.ndarray:
    target = physics.named.data.geom_xpos["target", :2]
    return np.concatenate([physics.position(), physics.velocity(), target, [0.12]])


def _reacher_success(physics) -> bool:
    radii = physics.named.model.geom_size[["target", "finger"], 0].sum()
    return bool(physics.finger_to_target_dist() <= radii)


def _point_mass_state(physics) -> np.ndarray:
    return np.concatenate([physics.position(), physics.velocity(), physics.named.data.geom_xpos["target", :2]])


def _point_mass_success(physics) -> bool:
    return bool(physics.mass_to_target_dist() <= physics.named.model.geom_size["target", 0])


_TASKS: dict[str, _TaskInfo] = {
    "reacher-easy": _TaskInfo(("fixed", "hand"), _reacher_state, _reacher_success),
    "reacher-hard": _TaskInfo(("fixed", "hand"), _reacher_state, _reacher_success),
    "point_mass-easy": _TaskInfo(("fixed", "cam0"), _point_mass_state, _point_mass_success),
}
#: The supported ``domain-task`` names.
DM_CONTROL_TASKS: tuple[str, ...] = tuple(_TASKS)


class DMControlTaskEnv(DMControlWrapper):
    """A dm_control suite task with two camera views, proprio, instruction and success.

    Args:
        task: ``"domain-task"``, one of :data:`DM_CONTROL_TASKS` (e.g. ``"reacher-easy"``).

    Keyword Args:
        image_size: side ``S`` of each square view (default 64).
        max_steps: step limit (truncation), default 200.
        post_success_steps: steps taken after the first success before ``terminated``.
        seed: seed of the suite task's random state (initial state and target).

    Observation keys: ``IMAGE_KEY`` ``uint8 (3, S, 2S)``; ``STATE_KEY``
    ``float32 (d_s,)`` (the suite's observation entries, concatenated in the
    suite's order); ``SIMULATOR_STATE_KEY`` (what the scripted experts read);
    ``INSTRUCTION_KEY``; ``SUCCESS_KEY`` ``bool ()``; ``FRAME_RENDERED_KEY`` ``bool ()``. The suite's own
    entries (``position``, ``velocity``, ...) stay at the root.

    Frames on request, as :class:`~aed_rl.collectors.MetaWorldEnv` (:mod:`aed_rl.collectors.frame_requests`):
    a step renders only where the input's ``FRAME_REQUEST_KEY`` is True or absent (else ``IMAGE_KEY`` is
    zeros and ``FRAME_RENDERED_KEY`` False); a reset always renders.

    Examples:
        >>> env = DMControlTaskEnv("point_mass-easy", image_size=16, max_steps=4, seed=0)
        >>> td = env.rollout(4)
        >>> td["next", "observation", "image"].shape, td["next", "observation", "state"].shape
        (torch.Size([4, 3, 16, 32]), torch.Size([4, 4]))
        >>> td = env.reset().set("action", torch.zeros(2)).set(("aed", "frame_request"), torch.tensor(False))
        >>> env.step(td)["next", "observation", "frame_rendered"].item()
        False
        >>> env.close()
    """

    def __init__(
        self,
        task: str,
        *,
        image_size: int = 64,
        max_steps: int = 200,
        post_success_steps: int = 0,
        seed: int | None = None,
    ) -> None:
        if task not in _TASKS:
            raise ValueError(
                f"DMControlTaskEnv: unknown task {task!r}; valid dm_control tasks: {list(DM_CONTROL_TASKS)}"
            )
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"DMControlTaskEnv: max_steps must be a positive int, got {max_steps!r}")
        if not isinstance(post_success_steps, int) or post_success_steps < 0:
            raise ValueError(f"DMControlTaskEnv: post_success_steps must be an int >= 0, got {post_success_steps!r}")
        select_mujoco_gl()
        from dm_control import suite

        domain, task_name = task.split("-")
        self.task = task
        self.instruction = DM_CONTROL_INSTRUCTIONS[task]
        self.max_steps = max_steps
        self.post_success_steps = post_success_steps
        self._info = _TASKS[task]
        self._steps = 0
        self._since_success: int | None = None
        self._success = False
        env = suite.load(domain, task_name, task_kwargs={"random": seed})
        self._rig = CameraRig(env.physics.model.ptr, self._info.cameras, image_size)
        self._image_shape = (3, image_size, len(self._info.cameras) * image_size)
        self._render = True  # whether the observation being read renders its frames
        super().__init__(env)

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        physics = self._env.physics
        state_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        sim_dim = self._info.simulator_state(physics).size
        self.observation_spec.update(
            Composite(
                observation=Composite(
                    image=Bounded(0, 255, shape=self._image_shape, dtype=torch.uint8),
                    state=Unbounded(shape=(state_dim,), dtype=torch.float32),
                    simulator_state=Unbounded(shape=(sim_dim,), dtype=torch.float32),
                ),
                **{INSTRUCTION_KEY: NonTensor(shape=(), example_data=self.instruction)},
                **{SUCCESS_KEY: Categorical(2, shape=(), dtype=torch.bool)},
            )
        )
        self.observation_spec.update(frame_observation_spec())
        self.state_spec = frame_state_spec()
        # The suite's action bounds are float64; the policies emit float32.
        low, high = self.action_spec.space.low, self.action_spec.space.high
        self.action_spec = Bounded(low.float(), high.float(), shape=self.action_spec.shape, dtype=torch.float32)

    def read_obs(self, observations) -> dict:
        physics = self._env.physics
        out = super().read_obs(dict(observations))
        state = np.concatenate([np.ravel(v) for v in observations.values()]).astype(np.float32)
        frames = frame_outputs(self._render)
        out["observation"] = {
            "image": self._rig.render(physics.data.ptr) if self._render else torch.zeros(self._image_shape, dtype=torch.uint8),
            "state": torch.from_numpy(state),
            "simulator_state": torch.as_tensor(self._info.simulator_state(physics), dtype=torch.float32),
            FRAME_RENDERED_KEY[-1]: frames[FRAME_RENDERED_KEY],
        }
        out[FRAME_REQUEST_KEY[0]] = {FRAME_REQUEST_KEY[-1]: frames[FRAME_REQUEST_KEY]}
        out[INSTRUCTION_KEY] = NonTensorData(self.instruction)
        out[SUCCESS_KEY] = torch.tensor(self._success)
        return out

    def read_action(self, action):
        # dm_control checks actions against its float64 spec.
        return super().read_action(action).astype(np.float64)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._render = True  # a reset always renders
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._render = frame_requested(tensordict)
        return super()._step(tensordict)

    def _reset_output_transform(self, reset_data):
        out = super()._reset_output_transform(reset_data)  # runs _output_transform: reset the counters after
        self._steps = 0
        self._since_success = None
        self._success = False
        return out

    def _output_transform(self, timestep_tuple):
        obs, reward, terminated, truncated, done, info = super()._output_transform(timestep_tuple)
        self._steps += 1
        self._success = self._info.success(self._env.physics)
        if self._success and self._since_success is None:
            self._since_success = 0
        elif self._since_success is not None:
            self._since_success += 1
        terminated = self._since_success is not None and self._since_success >= self.post_success_steps
        truncated = truncated or self._steps >= self.max_steps
        return obs, reward, terminated, truncated, terminated or truncated, info

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, left to right in ``IMAGE_KEY``."""
        return self._rig.cameras

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._rig.close()
        super().close(raise_if_closed=raise_if_closed)
