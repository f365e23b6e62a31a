"""Write the legacy checkpoints of ``tests/trainers/test_legacy_checkpoints.py`` and the actions they act.

Runs at commit 10b3efe (before ``ModelConfig.action_dim`` was renamed ``model_dim``), never at a later one::

    git worktree add --detach /tmp/legacy10b 10b3efe
    cd /tmp && OMP_NUM_THREADS=1 PYTHONPATH=/tmp/legacy10b python \
        /path/to/repo/tests/trainers/legacy/make_legacy_checkpoints.py /path/to/repo/tests/trainers/legacy

For each case of :data:`CASES` it trains a tiny run on a synthetic dataset and writes ``<case>.pt`` (the
checkpoint, without the optimiser state that deployment does not read) and, for all cases,
``actions.pt``: the actions each loaded policy (``load_policy``) gives on the test's fixed observation
sequence (``test_legacy_checkpoints.observations``), deterministic and seeded-stochastic.
"""
import sys
import tempfile
from pathlib import Path

import torch

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import (
    BaselineConfig,
    FeatureConfig,
    OptimConfig,
    TrainConfig,
    VAEConfig,
    load_checkpoint,
    load_policy,
    save_checkpoint,
    train,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the test module: its observations and act()
from test_legacy_checkpoints import act, observations  # noqa: E402

#: the tiny preset narrowed (``action_dim`` is the expert width d_a, the old name of ``model_dim``) and one
#: layer deep, so that the checkpoints stay small
SIZES = {"action_dim": 16, "video_dim": 16, "head_dim": 8, "layers": 1}
#: case name -> TrainConfig changes
CASES = {
    "aed": {},
    "aed_mlp": {"model": {**SIZES, "action_encoding": "mlp"}},
    "flow_matching": {"policy": "flow_matching"},
    "act": {"policy": "act"},
    "diffusion": {"policy": "diffusion", "baseline": BaselineConfig(diffusion_steps=10)},
}


def tiny_config(root: Path, **changes) -> TrainConfig:
    """A tiny run (``SIZES``, a narrow VAE) on the synthetic dataset under ``root``."""
    return TrainConfig(
        dataset=str(root / "ds"), run_dir=str(root / "run"), preset="tiny", model=SIZES,
        vae=VAEConfig(latent_channels=8, width=8, stages=2, steps=4, batch_size=8),
        features=FeatureConfig(target_dim=8, target_stages=2, text_dim=16),
        optim=OptimConfig(steps=6, batch_size=4, lr=1e-3), log_every=2, progress=False, threads=1,
    ).replace(**changes)


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    steps = observations()
    expected = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20))
        for name, changes in CASES.items():
            cfg = tiny_config(root, **changes).replace(run_dir=str(root / name))
            state = load_checkpoint(train(cfg).checkpoint)
            del state["optimizer"]  # deployment reads the weights and the deployment entries only
            path = save_checkpoint(out / f"{name}.pt", **state)
            policy = load_policy(path)
            expected[name] = {"deterministic": act(policy, steps, True), "random": act(policy, steps, False)}
            print(name, policy.kind, path.stat().st_size, "bytes")
    torch.save(expected, out / "actions.pt")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
