"""FSDP2 on 2 gloo processes launched by torchrun (``fsdp=true``): every parameter, gradient and AdamW moment
sharded, each depth of the mixture of transformers and the transition predictor units of their own; the run
takes the same steps as DDP, its checkpoint is the same single-process format, and a DDP checkpoint resumes
under FSDP to the same weights as under DDP."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import aed_rl
from aed_rl.trainers import RunRefused, load_checkpoint, prepare_stages, train

WORLD = 2


def _torchrun(root: Path, run: str, *overrides: str) -> dict:
    worker = Path(__file__).with_name("fsdp_worker.py")
    # the ranks import the aed_rl this test imports, whatever is installed
    path = os.pathsep.join([str(Path(aed_rl.__file__).parents[1]), os.environ.get("PYTHONPATH", "")])
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={WORLD}",
                    str(worker), str(root), run, *overrides], check=True, timeout=300,
                   env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path})
    return load_checkpoint(root / run / "checkpoint.pt")


def _assert_same_run(got: dict, want: dict) -> None:
    assert got["step"] == want["step"] and got["model"].keys() == want["model"].keys()
    for name, value in want["model"].items():
        torch.testing.assert_close(got["model"][name], value, rtol=1e-4, atol=1e-6, msg=lambda m: f"{name}: {m}")
    got_moments, want_moments = got["optimizer"]["state"], want["optimizer"]["state"]
    assert got_moments.keys() == want_moments.keys()
    for i, entry in want_moments.items():
        for key, value in entry.items():
            torch.testing.assert_close(got_moments[i][key], value, rtol=1e-4, atol=1e-6)
    assert got["parameter_names"] == want["parameter_names"]
    assert got["ema"].keys() == want["ema"].keys()  # the EMA of the weights, as the weights
    for name, value in want["ema"].items():
        torch.testing.assert_close(got["ema"][name], value, rtol=1e-4, atol=1e-6, msg=lambda m: f"ema {name}: {m}")


@pytest.mark.slow
def test_fsdp_trains_resumes_and_checkpoints_as_ddp_does(tmp_path, tiny_dataset, tiny_config):
    prepare_stages(tiny_dataset, tiny_config())  # cached once here, read by every rank
    ddp = _torchrun(tmp_path, "ddp", "optim.ema_decay=0.9")
    fsdp = _torchrun(tmp_path, "fsdp", "fsdp=true", "optim.ema_decay=0.9")
    _assert_same_run(fsdp, ddp)  # 6 steps of 2 x 4 windows, the same batches per rank
    shards = [torch.load(tmp_path / "fsdp" / f"shards_{rank}.pt") for rank in range(WORLD)]
    depths = {name.split(".")[2] for name in fsdp["model"] if name.startswith("mot.layers.")}
    assert shards[0]["units"] == shards[1]["units"] == sorted(  # the EMA's copy: one unit
        ["FSDPAEDWorldActionModel"] * 2 + ["FSDPTransitionPredictor"] + ["FSDPJointLayer"] * len(depths))
    assert sum(s["local"] for s in shards) == shards[0]["whole"]  # each rank holds its half, no more
    assert not (tmp_path / "ddp" / "shards_0.pt").exists()
    assert not any(isinstance(v, torch.distributed.tensor.DTensor) for v in [*fsdp["model"].values(),
                                                                            *fsdp["ema"].values()])
    for run in ("ddp_more", "fsdp_more"):  # DDP's checkpoint, 2 steps more under DDP and under FSDP
        shutil.copytree(tmp_path / "ddp", tmp_path / run)
    more = ["optim.steps=8", "optim.ema_decay=0.9", "--resume"]
    _assert_same_run(_torchrun(tmp_path, "fsdp_more", "fsdp=true", *more), _torchrun(tmp_path, "ddp_more", *more))


def test_what_fsdp_does_not_combine_with_is_refused_before_any_stage(tmp_path, tiny_dataset, tiny_config):
    with pytest.raises(RunRefused, match="drop optim.zero"):
        train(tiny_config("fsdp=true", "optim.zero=true"))
    assert not (tmp_path / "ds" / "cache").exists()
