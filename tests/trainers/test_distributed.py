"""DDP on 2 gloo processes: averaged gradients and the ZeRO-1 step equal single-process training on both halves."""
import dataclasses
import os
import socket

import pytest
import torch
import torch.distributed as dist
from tensordict import TensorDict

from aed_rl import keys
from aed_rl.objectives import make_aed_loss, total_loss
from aed_rl.trainers import make_window_sampler, prepare_stages
from aed_rl.trainers.deployment import build_world_model, model_dims
from aed_rl.trainers.distributed import init_distributed, make_distributed_optimizer, wrap_ddp
from aed_rl.trainers.schedule import make_optimizer
from aed_rl.trainers.training_buffer import state_normalizer

WORLD = 2


def _loss_module(spec):
    torch.manual_seed(0)
    model = build_world_model(spec["model_config"], spec["switches"], spec["dims"])
    return make_aed_loss(model, spec["loss"])


def _half_loss(module, batch, rank):
    torch.manual_seed(100 + rank)  # the same flow times, noise and MT intervals in both settings
    return total_loss(module(batch.clone()))


def _worker(rank, port, batches, spec, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD))
    torch.set_num_threads(1)
    info = init_distributed()
    loss = _loss_module(spec)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_distributed_optimizer(params, info, zero=True, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.01)
    ddp = wrap_ddp(loss, info)  # keep a reference: DDP's backward hooks need the wrapper alive
    _half_loss(ddp, batches[rank], rank).backward()
    grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in params]
    optimizer.step()
    if rank == 0:
        torch.save({"grads": grads, "params": [p.detach().clone() for p in params]}, f"{out_dir}/ddp.pt")
    dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.timeout(240)  # a lost peer would otherwise hang the suite
def test_ddp_gradients_and_zero_step_equal_single_process_training(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config()
    prepared = prepare_stages(tiny_dataset, cfg)
    sampler = make_window_sampler(tiny_dataset, cfg, prepared, state_normalizer(tiny_dataset))
    # unpadded windows only, so each half's masked mean weighs its samples like the combined batch's
    rows = torch.tensor([0, 3, 6, 9, 55, 60, 70, 80])
    batch = sampler(rows)
    assert not batch[keys.ACTION_IS_PAD_KEY].any() and not batch[keys.FUTURE_IS_PAD_KEY].any()
    batches = [batch[:4].contiguous(), batch[4:].contiguous()]
    spec = {"model_config": dataclasses.asdict(cfg.model_config()), "switches": cfg.model_switches(),
            "dims": model_dims(tiny_dataset, prepared.latents, prepared.targets, prepared.instructions,
                               prepared.tokenizer.vocab_size, True),
            "loss": cfg.loss_config()}
    torch.multiprocessing.spawn(_worker, args=(_free_port(), batches, spec, str(tmp_path)), nprocs=WORLD)
    ddp = torch.load(tmp_path / "ddp.pt")

    loss = _loss_module(spec)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.01)
    (sum(_half_loss(loss, b, r) for r, b in enumerate(batches)) / WORLD).backward()
    for p, g in zip(params, ddp["grads"]):
        expected = p.grad if p.grad is not None else torch.zeros_like(p)
        torch.testing.assert_close(g, expected, rtol=1e-4, atol=1e-6)
    optimizer.step()
    for p, q in zip(params, ddp["params"]):
        torch.testing.assert_close(q, p.detach(), rtol=1e-4, atol=1e-6)
