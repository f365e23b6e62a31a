"""DDP on 2 gloo processes launched by torchrun: averaged gradients and the ZeRO-1 step equal
single-process training on both halves of the batch; a NaN loss on one rank stops both."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from ddp_common import WORLD, half_loss, loss_module, training_batches

import aed_rl
from aed_rl.trainers import prepare_stages
from aed_rl.trainers.schedule import make_optimizer


@pytest.mark.slow
def test_ddp_gradients_and_zero_step_equal_single_process_training(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config()
    prepare_stages(tiny_dataset, cfg)  # cached once here, read by both ranks
    worker = Path(__file__).with_name("ddp_worker.py")
    # the ranks import the aed_rl this test imports, whatever is installed
    path = os.pathsep.join([str(Path(aed_rl.__file__).parents[1]), os.environ.get("PYTHONPATH", "")])
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={WORLD}",
                    str(worker), str(tmp_path)], check=True, timeout=240,
                   env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path})
    ddp = torch.load(tmp_path / "ddp.pt")

    batches, spec = training_batches(cfg)
    loss = loss_module(spec)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.01)
    (sum(half_loss(loss, b, r) for r, b in enumerate(batches)) / WORLD).backward()
    for p, g in zip(params, ddp["grads"]):
        expected = p.grad if p.grad is not None else torch.zeros_like(p)
        torch.testing.assert_close(g, expected, rtol=1e-4, atol=1e-6)
    optimizer.step()
    for p, q in zip(params, ddp["params"]):
        torch.testing.assert_close(q, p.detach(), rtol=1e-4, atol=1e-6)
    # rank 1's NaN loss: rank 0 sees it through the averaged gradients, both stop without updating
    nan = [torch.load(tmp_path / f"nan_{rank}.pt") for rank in range(WORLD)]
    assert all(r["unchanged"] for r in nan) and "loss=nan" in nan[1]["stopped"] and "grad_norm=nan" in nan[0]["stopped"]
