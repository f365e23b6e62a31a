"""What the cases start from: one tiny synthetic dataset with its stage caches and tiny trained checkpoints,
built once (:class:`Shared`) and copied into each case's own directory (:class:`Workspace`); and the ways a
user's files get damaged (truncated, overwritten with random bytes, a NaN written into a row)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from tests.tiny_runs import TINY_OVERRIDES

__all__ = ["Shared", "Workspace", "TINY", "truncate", "random_bytes", "write_value", "edit_manifest",
           "loss_csv_steps", "tensors_finite"]

#: ``aed-rl train`` overrides of a tiny run (seconds on one core): the catalogue's checkpoints use them, so a
#: case's run over a copied dataset finds the stage caches already built.
TINY = (*TINY_OVERRIDES, "logger=none", "seed=0", "vae.steps=2", "optim.steps=3")
#: Episode lengths of the synthetic dataset (115 steps, two tasks 'task-0' / 'task-1', Meta-World-shaped:
#: 4-D actions, 7-D state, 16 px frames from two cameras).
LENGTHS = (30, 25, 40, 20)


class Shared:
    """The catalogue's starting material under ``root``, each piece built on first use."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._built: dict[str, Path] = {}

    def dataset(self) -> Path:
        """The synthetic dataset, with the stage caches of a :data:`TINY` run under ``cache/``."""
        self.checkpoint("aed")  # fills the caches
        return self._written_dataset()

    def _written_dataset(self) -> Path:
        path = self.root / "dataset"
        if not path.exists():
            from aed_rl.data import write_synthetic_dataset

            write_synthetic_dataset(path, lengths=LENGTHS)
        return path

    def checkpoint(self, policy: str = "aed") -> Path:
        """A :data:`TINY` checkpoint of ``policy`` trained on :meth:`dataset`."""
        key = f"checkpoint-{policy}"
        if key not in self._built:
            from aed_rl.trainers import TrainConfig, train
            from aed_rl.trainers.overrides import load_config

            cfg = load_config(TrainConfig, None, [*TINY, f"dataset={self._written_dataset()}",
                                                  f"run_dir={self.root / policy}", f"policy={policy}"])
            self._built[key] = train(cfg).checkpoint
        return self._built[key]


class Workspace:
    """One case's own directory, with copies of the shared material."""

    def __init__(self, root: str | Path, shared: Shared) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.shared = shared

    def path(self, name: str) -> Path:
        return self.root / name

    def dataset(self, name: str = "ds", *, cache: bool = True) -> Path:
        """A copy of the shared dataset (with its stage caches unless ``cache=False``)."""
        target = self.root / name
        shutil.copytree(self.shared.dataset(), target, ignore=None if cache else shutil.ignore_patterns("cache"))
        return target

    def checkpoint(self, policy: str = "aed", run: str = "run") -> Path:
        """A copy of the shared trained checkpoint of ``policy`` as ``<run>/checkpoint.pt``."""
        target = self.root / run / "checkpoint.pt"
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(self.shared.checkpoint(policy), target)
        return target

    def train_args(self, dataset: Path | None = None, run: str = "run", *overrides: str) -> list[str]:
        """``aed-rl train`` argv of a :data:`TINY` run over ``dataset`` (default: a fresh copy) into ``run``."""
        dataset = dataset if dataset is not None else self.dataset()
        return ["train", *TINY, f"dataset={dataset}", f"run_dir={self.root / run}", *overrides]


def truncate(path: Path, keep: float = 0.5) -> int:
    """Cut ``path`` to ``keep`` of its size (a fraction) and return the new size."""
    size = int(path.stat().st_size * keep)
    with open(path, "r+b") as f:
        f.truncate(size)
    return size


def random_bytes(path: Path, seed: int = 0) -> None:
    """Overwrite ``path`` with as many random bytes."""
    path.write_bytes(np.random.default_rng(seed).bytes(path.stat().st_size))


def write_value(path: Path, index: int, value: float, dtype: str = "float32") -> None:
    """Set element ``index`` (flat) of the raw array in ``path`` to ``value``, in place."""
    array = np.memmap(path, dtype=dtype, mode="r+")
    array[index] = value
    array.flush()
    del array


def edit_manifest(dataset: Path, **fields) -> None:
    """Rewrite fields of ``dataset/manifest.json``."""
    path = dataset / "manifest.json"
    values = json.loads(path.read_text())
    values.update(fields)
    path.write_text(json.dumps(values))


def loss_csv_steps(run_dir: Path) -> list[int]:
    """The steps of ``<run_dir>/train/scalars/loss.csv`` (the CSV logger's), in file order."""
    path = run_dir / "train" / "scalars" / "loss.csv"
    if not path.is_file():
        return []
    return [int(float(line.split(",")[0])) for line in path.read_text().splitlines() if line.count(",") == 1]


def tensors_finite(checkpoint: Path) -> bool:
    """Whether every floating tensor of the checkpoint's ``model`` entry is finite (``True`` when absent)."""
    import torch

    if not checkpoint.is_file():
        return True
    state = torch.load(checkpoint, weights_only=True)
    return all(bool(torch.isfinite(v).all()) for v in state["model"].values() if v.is_floating_point())
