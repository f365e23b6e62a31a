"""One rank of the FSDP test, launched by ``torchrun --standalone --nproc-per-node 2``: ``train`` of the tiny
run into ``<root>/<run>``, then ``overrides`` (``fsdp=true``, ``optim.steps=8``, ``--resume``)."""
import sys
from pathlib import Path


def main(root: str, run: str, *overrides: str) -> None:
    import torch
    import torch.distributed as dist
    from torch.distributed.fsdp import FSDPModule

    from aed_rl.trainers import train, trainer
    from tests.tiny_runs import make_tiny_config

    torch.set_num_threads(1)
    shard = trainer.shard_fsdp

    def shard_and_record(model, networks, average):  # the trainer's own sharding, then what each rank holds
        shard(model, networks, average)
        units = sorted(type(m).__name__ for m in [*model.modules(), *(average.modules() if average else ())]
                       if isinstance(m, FSDPModule))
        params = list(model.parameters())
        torch.save({"units": units, "local": sum(p.to_local().numel() for p in params),
                    "whole": sum(p.numel() for p in params)}, Path(root) / run / f"shards_{dist.get_rank()}.pt")

    trainer.shard_fsdp = shard_and_record
    resume = "--resume" in overrides
    cfg = make_tiny_config(Path(root), f"run_dir={Path(root) / run}", "progress=false", "logger=none",
                           *(o for o in overrides if o != "--resume"))
    train(cfg, resume=resume)
    dist.destroy_process_group()  # a group left to the interpreter's exit can abort a rank ("terminate called")


if __name__ == "__main__":
    main(*sys.argv[1:])
