"""The JSON manifest of a demonstration dataset: what is stored, and how to read it.

The manifest is the last file a collection writes (write-then-rename, so it
appears atomically): a directory without one is an interrupted or foreign
collection and never loads.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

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
            (summed over a history interval, paper Eq. 1) and False for a
            gripper (keeps the interval's last command).
        action_min: per-dimension minimum of the stored actions.
        action_max: per-dimension maximum of the stored actions.
        action_scale_floor: smallest ``max - min`` used when scaling.
        episodes: per episode ``{"task_id", "start", "length"}``; episodes
            are stored back to back, ``start`` is the first row.
        num_steps: rows in the step storage that belong to the dataset.
        expert_success: per task ``{"attempted", "succeeded"}`` of the collection.
        storage: sub-directory holding the memmapped step TensorDict.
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
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """``(3, S, n_cam * S)``."""
        return (3, self.image_size, len(self.cameras) * self.image_size)

    def validate(self, where: str = "manifest") -> None:
        """Raises ``ValueError`` naming ``where`` and the first inconsistent field."""

        def fail(message: str) -> None:
            raise ValueError(f"{where}: {message}")

        if self.format != FORMAT_NAME:
            fail(f"format is {self.format!r}, expected {FORMAT_NAME!r} (not an aed_rl dataset)")
        if self.format_version != FORMAT_VERSION:
            fail(f"format_version is {self.format_version}, this aed_rl reads version {FORMAT_VERSION}")
        if len(self.instructions) != len(self.tasks):
            fail(f"{len(self.instructions)} instructions for {len(self.tasks)} tasks")
        for name in ("arm_mask", "action_min", "action_max"):
            if len(getattr(self, name)) != self.action_dim:
                fail(f"{name} has {len(getattr(self, name))} entries, expected action_dim={self.action_dim}")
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
