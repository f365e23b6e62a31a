"""The device plumbing end to end at the tiny preset: train on ``--device``, resume there, deploy there, and check
the result against the CPU. ``gpu_check.sh`` runs it on the GPU before its table; here it runs on the CPU:

    PYTHONPATH=. python benchmarks/device_smoke.py [--device cuda]

On a synthetic dataset (4 episodes, 16 px frames): 3 training steps, a resume to 5 (``device`` is a runtime
setting: the resume must be accepted), the checkpoint loaded on the CPU, the policy deployed on the device and on
the CPU, and both driven with the same CPU inputs (an env's) for 12 steps under TorchRL's deterministic
exploration. Prints one line per check and exits 1 at the first that fails: the actions come back on the
inputs' device, finite, and equal to the CPU policy's within ``--atol`` (fp32 kernels of two devices differ in
their last bits, and the 10 Euler steps compound it).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from aed_rl import keys as K
from aed_rl.data import write_synthetic_dataset
from aed_rl.devices import resolve_device
from aed_rl.trainers import load_checkpoint, load_policy, train
from tests.tiny_runs import make_tiny_config


def _check(name: str, ok: bool, detail: str = "") -> None:
    print(f"{'ok    ' if ok else 'FAILED'} {name}{f': {detail}' if detail else ''}", flush=True)
    if not ok:
        sys.exit(1)


def _inputs(step: int, policy, batch: int = 2) -> TensorDict:
    generator = torch.Generator().manual_seed(step)
    size = policy.image_size
    return TensorDict({
        K.IMAGE_KEY: torch.randint(0, 256, (batch, 3, size, 2 * size), dtype=torch.uint8, generator=generator),
        K.STATE_KEY: torch.rand(batch, policy.state_dim, generator=generator),
        K.INSTRUCTION_KEY: list(policy.tasks[:1]) * batch,
        "is_init": torch.full((batch, 1), step == 0),
    }, batch_size=[batch], device="cpu")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--atol", type=float, default=1e-3, help="on the actions in [-1, 1] units")
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    start = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="device_smoke_"))
    write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20))
    first = train(make_tiny_config(root, "optim.steps=3", device=str(device)))
    _check(f"trained 3 steps on {device}", first.steps == 3 and all(map(torch.isfinite, map(torch.tensor, first.losses))))
    resumed = train(make_tiny_config(root, "optim.steps=5", device=str(device)), resume=True)
    _check("resumed to 5 steps on the same device setting", resumed.steps == 5)
    state = load_checkpoint(resumed.checkpoint)
    devices = {t.device.type for t in state["model"].values()}
    _check(f"the checkpoint written on {device} loads on the CPU", devices == {"cpu"}, f"tensor devices {sorted(devices)}")
    on_device, on_cpu = load_policy(resumed.checkpoint, device=device), load_policy(resumed.checkpoint, device="cpu")
    _check(f"the policy's parameters are on {device}", {p.device for p in on_device.parameters()} == {device})
    actions = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for step in range(12):
            actions.append((on_device(_inputs(step, on_device))[K.ACTION_KEY], on_cpu(_inputs(step, on_cpu))[K.ACTION_KEY]))
    found = {a.device.type for a, _ in actions}
    _check("actions on the inputs' device (the CPU), finite",
           found == {"cpu"} and all(torch.isfinite(a).all() for a, _ in actions), f"devices {sorted(found)}")
    worst = max(float((a - b).abs().max()) for a, b in actions)
    _check("actions equal the CPU policy's", worst <= args.atol, f"largest difference {worst:.2e} over 12 steps")
    print(f"device smoke on {device}: {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
