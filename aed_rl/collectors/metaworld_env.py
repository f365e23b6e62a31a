"""Meta-World v3 tasks as TorchRL envs with two rendered camera views."""
from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from aed_rl.collectors.frame_requests import frame_observation_spec, frame_outputs, frame_requested, frame_state_spec
from aed_rl.collectors.instructions import METAWORLD_INSTRUCTIONS
from aed_rl.collectors.rendering import select_mujoco_gl
from aed_rl.keys import ACTION_KEY, IMAGE_KEY, INSTRUCTION_KEY, SIMULATOR_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["MetaWorldEnv", "SimulatorState", "MT10_TASKS", "METAWORLD_TASKS", "METAWORLD_CAMERAS"]

#: The MT10 benchmark's tasks, in the benchmark's order.
MT10_TASKS: tuple[str, ...] = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
)
#: Every Meta-World v3 task name.
METAWORLD_TASKS: tuple[str, ...] = tuple(sorted(METAWORLD_INSTRUCTIONS))
#: Default views: a third-person camera and the camera riding on the gripper.
METAWORLD_CAMERAS: tuple[str, ...] = ("corner", "gripperPOV")
#: Cameras the Meta-World model renders upside down.
_UPSIDE_DOWN = ("corner",)
#: Proprio picked from the 39-D observation: hand xyz, gripper opening, goal xyz.
_STATE_SLICES = (slice(0, 4), slice(36, 39))
STATE_DIM = 7
#: The simulator attributes a :class:`SimulatorState` copies: plain data (the episode's counters, goal,
#: initial positions, previous observation, task vector); MuJoCo's objects, spaces and renderer are left,
#: and so is the step limit, which is the loading env's own (``max_steps``).
_PLAIN = (np.ndarray, np.generic, int, float, bool, str, type(None), tuple, list, dict)
_OWN_ATTRIBUTES = ("max_path_length",)
#: The model fields Meta-World's resets move (where a drawer, door or goal marker stands this episode).
_MOVED_MODEL_FIELDS = ("body_pos", "site_pos", "eq_data")


@dataclass(frozen=True)
class SimulatorState:
    """Everything a :class:`MetaWorldEnv` episode continues from (:meth:`MetaWorldEnv.save_state`).

    Meta-World's own ``get_env_state`` keeps only ``qpos``/``qvel``; the hand is driven by a mocap body,
    a reset moves bodies and sites of the model itself, and the env keeps its previous observation, path
    length and task in Python attributes.

    Attributes:
        physics: ``float64 [n]``, MuJoCo's integration state (``mj_getState`` with ``mjSTATE_INTEGRATION``:
            time, positions, velocities, activations, warm start, controls, applied forces, mocap poses).
        model: copies of the model fields a reset moves (``body_pos``, ``site_pos``, ``eq_data``).
        attributes: copies of the Meta-World simulator's plain-data attributes.
        task: the env's task.
        steps, since_success: the env's episode counters.
        rng: the env's generator state (the variation the next reset draws).
    """

    physics: np.ndarray
    model: dict
    attributes: dict
    task: str
    steps: int
    since_success: int | None
    rng: torch.Tensor


class MetaWorldEnv(EnvBase):
    """A Meta-World v3 task with pixels, proprio and an instruction.

    Each reset draws one of the benchmark's 50 task variations (object and
    goal positions of ``metaworld.MT1(task, seed=task_set_seed)``) with the
    env's seeded generator: Meta-World itself ignores ``reset(seed=...)``.

    Args:
        task: a Meta-World v3 task name (:data:`METAWORLD_TASKS`, e.g. ``"reach-v3"``).

    Keyword Args:
        image_size: side ``S`` of each square camera view (default 64).
        cameras: camera names, concatenated left to right (default
            :data:`METAWORLD_CAMERAS`).
        max_steps: step limit; the episode is truncated there (default 500,
            Meta-World's own limit).
        post_success_steps: steps still taken after the first success before
            ``terminated`` (0 = stop at success; demonstrations use a few so
            they show the final approach).
        task_set_seed: seed of the benchmark's variation set (use another one
            to evaluate on unseen variations).
        seed: seed of the per-reset variation choice.

    Observation keys: ``IMAGE_KEY`` ``uint8 (3, S, n_cam*S)``; ``STATE_KEY``
    ``float32 (7,)`` (hand xyz, gripper opening, goal xyz);
    ``SIMULATOR_STATE_KEY`` ``float32 (39,)`` (for the scripted experts);
    ``INSTRUCTION_KEY`` (str); ``SUCCESS_KEY`` ``bool ()``; ``FRAME_RENDERED_KEY`` ``bool ()``.
    Action: ``float32 (4,)`` in [-1, 1] (xyz hand target delta, gripper effort).

    Frames on request (:mod:`aed_rl.collectors.frame_requests`): a step renders the camera views only
    where the input's ``FRAME_REQUEST_KEY`` (``bool ()``, written by the policy next to the action) is
    True or absent; otherwise ``IMAGE_KEY`` is all zeros and ``FRAME_RENDERED_KEY`` False. A reset
    always renders. Every reset and step outputs ``FRAME_REQUEST_KEY`` True (the default for the next
    step; the state spec declares it as an input, so ``SerialEnv``/``ParallelEnv`` forward it).

    Examples:
        >>> env = MetaWorldEnv("reach-v3", image_size=16, max_steps=5, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "image"].shape
        torch.Size([3, 3, 16, 32])
        >>> td[0]["language_instruction"]
        'Reach the goal position with the gripper.'

        A policy that asks for every other frame, inside TorchRL's rollout:

        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from aed_rl.keys import FRAME_REQUEST_KEY
        >>> def every_other(td):  # asks for the frames of the odd steps
        ...     td["action"] = torch.zeros(4)
        ...     td[FRAME_REQUEST_KEY] = td["step_count"].squeeze(-1) % 2 == 0
        ...     return td
        >>> td = TransformedEnv(env, StepCounter()).rollout(4, every_other)
        >>> td["next", "observation", "frame_rendered"].tolist()  # steps 1, 2, 3, 4
        [True, False, True, False]
        >>> td["next", "observation", "image"].flatten(1).amax(-1).gt(0).tolist()
        [True, False, True, False]
        >>> env.close()
    """

    def __init__(
        self,
        task: str,
        *,
        image_size: int = 64,
        cameras: tuple[str, ...] = METAWORLD_CAMERAS,
        max_steps: int = 500,
        post_success_steps: int = 0,
        task_set_seed: int = 0,
        seed: int | None = None,
    ) -> None:
        if task not in METAWORLD_INSTRUCTIONS:
            raise ValueError(f"MetaWorldEnv: unknown task {task!r}; valid Meta-World v3 tasks: {list(METAWORLD_TASKS)}")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"MetaWorldEnv: max_steps must be a positive int, got {max_steps!r}")
        if not isinstance(post_success_steps, int) or post_success_steps < 0:
            raise ValueError(f"MetaWorldEnv: post_success_steps must be an int >= 0, got {post_success_steps!r}")
        super().__init__(batch_size=torch.Size([]))
        select_mujoco_gl()  # before the first `import mujoco`
        from aed_rl.collectors.cameras import CameraRig

        self.task = task
        self.instruction = METAWORLD_INSTRUCTIONS[task]
        self.max_steps = max_steps
        self.post_success_steps = post_success_steps
        simulator, self._variations = task_variations(task, task_set_seed)
        self._sim = simulator()
        self._sim.set_task(self._variations[0])
        self._sim.max_path_length = max_steps + 1  # truncation is ours; never let Meta-World raise
        self._rig = CameraRig(self._sim.model, cameras, image_size, flip=_UPSIDE_DOWN)
        self._rng = torch.Generator()
        self._set_seed(seed)
        self._steps = 0
        self._since_success: int | None = None
        self._make_specs(image_size, len(cameras))

    def _make_specs(self, size: int, n_cameras: int) -> None:
        self.observation_spec = Composite(
            observation=Composite(
                image=Bounded(0, 255, shape=(3, size, n_cameras * size), dtype=torch.uint8),
                state=Unbounded(shape=(STATE_DIM,), dtype=torch.float32),
                simulator_state=Unbounded(shape=(39,), dtype=torch.float32),
            ),
            **{INSTRUCTION_KEY: NonTensor(shape=(), example_data=self.instruction)},
            **{SUCCESS_KEY: Categorical(2, shape=(), dtype=torch.bool)},
        )
        self.observation_spec.update(frame_observation_spec())
        self.state_spec = frame_state_spec()
        self._blank = torch.zeros(self.observation_spec[IMAGE_KEY].shape, dtype=torch.uint8)
        self.action_spec = Bounded(-1.0, 1.0, shape=(4,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())

    def _observation(self, obs, success: bool, render: bool) -> TensorDictBase:
        obs = torch.as_tensor(obs, dtype=torch.float32)
        return TensorDict(
            {
                IMAGE_KEY: self._rig.render(self._sim.data) if render else self._blank.clone(),
                **frame_outputs(render),
                STATE_KEY: torch.cat([obs[s] for s in _STATE_SLICES]),
                SIMULATOR_STATE_KEY: obs,
                INSTRUCTION_KEY: NonTensorData(self.instruction),
                SUCCESS_KEY: torch.tensor(success),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        choice = int(torch.randint(len(self._variations), (1,), generator=self._rng))
        self._sim.set_task(self._variations[choice])
        obs, _ = self._sim.reset()
        self._steps = 0
        self._since_success = None
        out = self._observation(obs, False, render=True)
        false = torch.zeros(1, dtype=torch.bool)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(ACTION_KEY).detach().to(torch.float32).clamp(-1, 1).numpy()
        obs, reward, _, _, info = self._sim.step(action)
        self._steps += 1
        success = bool(info["success"])
        if success and self._since_success is None:
            self._since_success = 0
        elif self._since_success is not None:
            self._since_success += 1
        terminated = self._since_success is not None and self._since_success >= self.post_success_steps
        truncated = self._steps >= self.max_steps
        out = self._observation(obs, success, render=frame_requested(tensordict))
        out.update(
            {
                "reward": torch.tensor([reward], dtype=torch.float32),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
                "done": torch.tensor([terminated or truncated]),
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._rng.seed()  # non-deterministic, and leaves torch's global RNG alone
        else:
            self._rng.manual_seed(seed)

    def save_state(self) -> SimulatorState:
        """The simulator's whole state now; :meth:`load_state` continues from it bit for bit."""
        import mujoco

        model, data = self._sim.model, self._sim.data
        physics = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(model, data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        moved = {name: getattr(model, name).copy() for name in _MOVED_MODEL_FIELDS}
        attributes = {k: copy.deepcopy(v) for k, v in vars(self._sim).items()
                      if isinstance(v, _PLAIN) and k not in _OWN_ATTRIBUTES}
        return SimulatorState(physics, moved, attributes, self.task, self._steps, self._since_success,
                              self._rng.get_state())

    def load_state(self, state: SimulatorState) -> None:
        """Put the simulator in ``state`` (from :meth:`save_state` of this env or another of its task): the
        same actions then give bit-identical observations, rewards and success.

        Raises:
            ValueError: ``state`` is of another task.
        """
        import mujoco

        model, data = self._sim.model, self._sim.data
        if state.task != self.task:
            raise ValueError(f"MetaWorldEnv({self.task!r}).load_state: a state of {state.task!r}; "
                             "expected one saved by an env of this task")
        for name, value in state.model.items():
            getattr(model, name)[:] = value
        mujoco.mj_setState(model, data, state.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)  # positions derived from the state, for a frame rendered now
        # mj_forward also rewrites the solver's warm start, part of the state: put it back, or the next
        # steps' contacts come out a last bit apart from an uninterrupted episode's
        mujoco.mj_setState(model, data, state.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        for name, value in state.attributes.items():
            setattr(self._sim, name, copy.deepcopy(value))
        self._steps, self._since_success = state.steps, state.since_success
        self._rng.set_state(state.rng)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, left to right in ``IMAGE_KEY``."""
        return self._rig.cameras

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._rig.close()
        self._sim.close()
        super().close(raise_if_closed=raise_if_closed)


@functools.lru_cache(maxsize=None)
def task_variations(task: str, task_set_seed: int) -> tuple[type, tuple]:
    """The simulator class of ``task`` and the 50 goal variations of ``metaworld.MT1(task, seed=task_set_seed)``.

    Drawn once per process and task: Meta-World builds a simulator and resets it 50 times to draw them
    (~1.5 s, more than half of building an env), and a batched evaluation builds several envs of a task.
    """
    select_mujoco_gl()  # before the first `import mujoco`
    import metaworld

    benchmark = metaworld.MT1(task, seed=task_set_seed)
    return benchmark.train_classes[task], tuple(benchmark.train_tasks)
