"""One rank of the DDP test, launched by ``torchrun --standalone --nproc-per-node 2`` (as users launch training).

Run as a script in a fresh process, so nothing of the pytest process (threads, env, imported state) leaks in.
"""
import os
import sys
from pathlib import Path


def main(root: str) -> None:
    import torch
    import torch.distributed as dist

    sys.path.insert(0, os.path.dirname(__file__))  # a fresh process: ddp_common is this folder's
    from ddp_common import WORLD, half_loss, loss_module, training_batches
    from aed_rl import keys
    from aed_rl.trainers import NonFiniteLoss, train_step
    from aed_rl.trainers.distributed import init_distributed, make_distributed_optimizer, wrap_ddp
    from tests.tiny_runs import make_tiny_config

    torch.set_num_threads(1)
    info = init_distributed()
    assert info.world_size == WORLD, info
    batches, spec = training_batches(make_tiny_config(Path(root)))
    loss = loss_module(spec)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_distributed_optimizer(params, info, zero=True, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.01)
    ddp = wrap_ddp(loss, info)  # keep a reference: DDP's backward hooks need the wrapper alive
    half_loss(ddp, batches[info.rank], info.rank).backward()
    grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in params]
    optimizer.step()
    if info.rank == 0:
        torch.save({"grads": grads, "params": [p.detach().clone() for p in params]}, f"{root}/ddp.pt")

    # a NaN in rank 1's batch only: both ranks stop at this step, before the update (neither waits for the other)
    poisoned = batches[info.rank].clone()
    if info.rank == 1:
        poisoned.set(keys.STATE_KEY, torch.full_like(poisoned.get(keys.STATE_KEY), float("nan")))
    before = [p.detach().clone() for p in params]
    try:
        train_step(ddp, poisoned, optimizer, params)
        stopped = ""
    except NonFiniteLoss as err:
        stopped = str(err)
    torch.save({"stopped": stopped, "unchanged": all(torch.equal(p, q) for p, q in zip(params, before))},
               f"{root}/nan_{info.rank}.pt")
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
