"""The JSON manifest of a demonstration dataset: what is stored, and how to read it.

The manifest is the last file a collection writes (write-then-rename, so it
appears atomically): a directory without one is an interrupted or foreign
collection and never loads.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

__all__ = ["DatasetManifest", "MANIFEST_NAME", "FORMAT_NAME", "FORMAT_VERSION"]

MANIFEST_NAME = "manifest.json"
FORMAT_NAME = "aed_rl.demonstrations"
FORMAT_VERSION = 1


@dataclass
class DatasetManifest:
    """Everything about a dataset that is not a per-step tensor.

    Attributes:
        tasks: task names; a step's ``task_id`` indexes this list.
        instructions: one natural-language instruction per task.
        cameras: camera names, left to right in each stored frame.
        image_size: side ``S`` of one camera view; frames are ``uint8 (3, S, n_cam*S)``.
        action_dim: ``d_f``.
        state_dim: ``d_s``.
        arm_mask: per action dimension, True where it is an arm dimension
            (summed over a history interval, paper Eq. 2) and False for a
            gripper (keeps the interval's last command).
        action_min: per-dimension minimum of the stored actions.
        action_max: per-dimension maximum of the stored actions.
        action_scale_floor: smallest ``max - min`` used when scaling.
        episodes: per episode ``{"task_id", "start", "length"}``; episodes
            are stored back to back, ``start`` is the first row.
        num_steps: rows in the step storage that belong to the dataset.
        expert_success: per task ``{"attempted", "succeeded"}`` of the collection.
        storage: sub-directory holding the memmapped step TensorDict (relative, inside the dataset).
        step_hashes: SHA-256 of each step file's first ``num_steps`` rows, by path under ``storage``
            (recorded at collection; empty in datasets written before aed_rl recorded them).
        label_horizon: ``H`` of the expert chunk labels each step stores (``EXPERT_CHUNK_KEY``
            ``(H, d_f)``, ``EXPERT_CHUNK_VALID_KEY`` ``(H,)``, ``EXPERT_ACTED_KEY`` ``()``): a learner's
            rollouts labelled by the scripted expert (interactive imitation); 0: demonstrations, no labels.
        rewards: each step stores its action's outcome: the env's reward (``REWARD_KEY`` ``float32 ()``) and
            whether it solved the task (``NEXT_SUCCESS_KEY`` ``bool ()``); False in datasets written before
            aed_rl recorded them.
        format: always :data:`FORMAT_NAME`.
        format_version: :data:`FORMAT_VERSION`.
    """

    tasks: list[str]
    instructions: list[str]
    cameras: list[str]
    image_size: int
    action_dim: int
    state_dim: int
    arm_mask: list[bool]
    action_min: list[float]
    action_max: list[float]
    action_scale_floor: float
    episodes: list[dict[str, int]]
    num_steps: int
    expert_success: dict[str, dict[str, int]] = field(default_factory=dict)
    storage: str = "steps"
    step_hashes: dict[str, str] = field(default_factory=dict)
    label_horizon: int = 0
    rewards: bool = False
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """``(3, S, n_cam * S)``."""
        return (3, self.image_size, len(self.cameras) * self.image_size)

    def validate(self, where: str = "manifest") -> None:
        """Raises ``ValueError`` naming ``where`` and the first field of the wrong type or inconsistent."""

        def fail(message: str) -> None:
            raise ValueError(f"{where}: {message}")

        for name, hint in typing.get_type_hints(type(self)).items():
            value = getattr(self, name)
            if not _conforms(value, hint):
                fail(f"{name} is {_preview(value)}, expected {_describe(hint)}")
        storage = PurePosixPath(self.storage)
        if storage.is_absolute() or not storage.parts or ".." in storage.parts or "\\" in self.storage:
            fail(f"storage is {self.storage!r}, expected a sub-directory of the dataset directory (like 'steps')")
        if self.format != FORMAT_NAME:
            fail(f"format is {self.format!r}, expected {FORMAT_NAME!r} (not an aed_rl dataset)")
        if self.format_version != FORMAT_VERSION:
            fail(f"format_version is {self.format_version}, this aed_rl reads version {FORMAT_VERSION}")
        for name in ("image_size", "action_dim", "state_dim"):
            if getattr(self, name) < 1:
                fail(f"{name} is {getattr(self, name)}, expected >= 1")
        if self.label_horizon < 0:
            fail(f"label_horizon is {self.label_horizon}, expected >= 0 (0: no expert labels)")
        if len(self.instructions) != len(self.tasks):
            fail(f"{len(self.instructions)} instructions for {len(self.tasks)} tasks")
        for name in ("arm_mask", "action_min", "action_max"):
            if len(getattr(self, name)) != self.action_dim:
                fail(f"{name} has {len(getattr(self, name))} entries, expected action_dim={self.action_dim}")
        if below := [i for i, (lo, hi) in enumerate(zip(self.action_min, self.action_max)) if hi < lo]:
            fail(f"action_max is below action_min in dimensions {below}")
        cursor = 0
        for i, ep in enumerate(self.episodes):
            if set(ep) != {"task_id", "start", "length"}:
                fail(f"episodes[{i}] has keys {sorted(ep)}, expected ['length', 'start', 'task_id']")
            if ep["start"] != cursor or ep["length"] < 1 or not 0 <= ep["task_id"] < len(self.tasks):
                fail(f"episodes[{i}] = {ep} does not follow the previous episode (expected start={cursor}, "
                     f"length >= 1, task_id < {len(self.tasks)})")
            cursor += ep["length"]
        if cursor != self.num_steps:
            fail(f"episodes cover {cursor} steps but num_steps={self.num_steps}")

    def write(self, directory: str | Path) -> Path:
        """Writes ``directory/manifest.json`` atomically (temporary file, fsync, rename)."""
        self.validate()
        path = Path(directory) / MANIFEST_NAME
        tmp = path.with_suffix(".json.tmp")
        with open(tmp, "w") as f:
            json.dump(dataclasses.asdict(self), f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return path

    @classmethod
    def read(cls, directory: str | Path) -> "DatasetManifest":
        """Reads and validates ``directory/manifest.json``.

        Raises:
            ValueError: the file is missing (an interrupted collection, or not
                a dataset), is not JSON, or its fields are inconsistent.
        """
        path = Path(directory) / MANIFEST_NAME
        if not path.is_file():
            raise ValueError(
                f"{path}: missing. {directory} is not a complete aed_rl dataset (an interrupted "
                "collection writes its manifest last, or the directory holds something else)"
            )
        try:
            raw = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
            found = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
            raise ValueError(f"{path}: format is {found!r}, expected {FORMAT_NAME!r} (not an aed_rl dataset)")
        names = {f.name for f in dataclasses.fields(cls)}
        required = {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
        if missing := sorted(required - set(raw)):
            raise ValueError(f"{path}: missing fields {missing}")
        if unknown := sorted(set(raw) - names):
            raise ValueError(f"{path}: unknown fields {unknown} (written by a newer aed_rl?)")
        manifest = cls(**raw)
        manifest.validate(str(path))
        return manifest


def _conforms(value: object, hint: object) -> bool:
    """Whether JSON-read ``value`` is of type ``hint`` (``list[...]``, ``dict[...]``, a finite float, ...)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        return isinstance(value, list) and all(_conforms(v, args[0]) for v in value)
    if origin is dict:
        return isinstance(value, dict) and all(_conforms(k, args[0]) and _conforms(v, args[1])
                                               for k, v in value.items())
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _describe(hint: object) -> str:
    text = str(hint) if typing.get_origin(hint) else hint.__name__
    return text + " (finite numbers)" if "float" in text else text


def _preview(value: object) -> str:
    text = json.dumps(value, default=repr)
    return text if len(text) <= 60 else text[:57] + "..."
