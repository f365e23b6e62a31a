"""Write the interrupted legacy run of ``tests/trainers/test_legacy_checkpoints.py``: a checkpoint to resume.

Runs at commit 10b3efe (before the prefix parameters moved into ``model.prefix`` and
``ModelConfig.action_dim`` became ``model_dim``), never at a later one::

    git worktree add --detach /tmp/legacy10b 10b3efe
    cd /tmp && OMP_NUM_THREADS=1 PYTHONPATH=/tmp/legacy10b python \
        /path/to/repo/tests/trainers/legacy/make_legacy_run.py /path/to/repo/tests/trainers/legacy

It trains the ``aed`` case of ``make_legacy_checkpoints.py`` for :data:`INTERRUPTED_AT` steps and keeps
that checkpoint (optimiser state included) as ``aed_run.pt``; then it resumes the run to :data:`STEPS`
steps (the cosine schedule stretched, as a longer resumed run does) and writes ``aed_run_end.pt``: the
``float64 [sum, sum of squares]`` of each weight at the end.
"""
import dataclasses
import shutil
import sys
import tempfile
from pathlib import Path

import torch

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import load_checkpoint, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_legacy_checkpoints import tiny_config  # noqa: E402

STEPS, INTERRUPTED_AT = 6, 3


def weight_summary(model: dict) -> dict[str, torch.Tensor]:
    """name -> ``float64 [sum, sum of squares]`` of each weight."""
    return {name: torch.stack([w.double().sum(), w.double().square().sum()]) for name, w in model.items()}


def main(out: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20))
        cfg = tiny_config(root)
        first = train(cfg.replace(optim=dataclasses.replace(cfg.optim, steps=INTERRUPTED_AT)))
        shutil.copy(first.checkpoint, out / "aed_run.pt")
        end = train(cfg.replace(optim=dataclasses.replace(cfg.optim, steps=STEPS)), resume=True)
        torch.save(weight_summary(load_checkpoint(end.checkpoint)["model"]), out / "aed_run_end.pt")
    print("wrote", out / "aed_run.pt", out / "aed_run_end.pt")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
