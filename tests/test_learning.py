"""Each policy kind learns: on one fixed batch of training windows with fixed noise, its loss falls to under
half its first value within 30 AdamW steps at the tiny size (the loop of ``train``: ``train_step``)."""
import pytest
import torch

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import POLICY_KINDS, make_optimizer, train_step
from tests.tiny_runs import make_tiny_config, training_parts

#: dataset rows whose windows form the batch (episode starts, middles and ends)
WINDOWS = [0, 7, 28, 29, 30, 54, 70, 94, 95, 114]
STEPS, LR = 30, 3e-3


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20))
    return root


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_the_loss_falls_on_a_fixed_batch(root, kind):
    cfg = make_tiny_config(root, f"policy={kind}", "baseline.diffusion_steps=10")
    batch, _, loss = training_parts(cfg, WINDOWS)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=LR, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    loss.train()
    losses = []
    for _ in range(STEPS):
        torch.manual_seed(1)  # the same flow times, noise, intervals (and dropout) every step
        losses.append(train_step(loss, batch.clone(), optimizer, params, grad_clip=cfg.optim.grad_clip)["loss"])
    assert losses[-1] < 0.5 * losses[0], f"{kind}: {losses[0]:.4g} -> {losses[-1]:.4g}"
