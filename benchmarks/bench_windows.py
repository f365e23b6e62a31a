"""Training windows per second at a size preset (default ``cpu``), frames included.

Builds a synthetic dataset of the preset's image size (or reads ``--dataset``),
then times ``WindowSampler.sample`` and a ``TensorDictReplayBuffer`` with
``WindowTransform`` on one thread.

    python benchmarks/bench_windows.py [--preset cpu] [--batch 64] [--seconds 5] [--dataset DIR]
"""
from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from aed_rl.config import get_preset
from aed_rl.data import DatasetWriter, DemonstrationDataset, WindowSampler, WindowTransform


def synthetic_dataset(path: str, image_size: int, episodes: int = 60, length: int = 120) -> DemonstrationDataset:
    writer = DatasetWriter(path, tasks=["a", "b"], instructions=["Task a.", "Task b."], cameras=["left", "right"],
                           image_size=image_size, action_dim=4, state_dim=7, arm_mask=[True, True, True, False],
                           capacity=episodes * length)
    g = torch.Generator().manual_seed(0)
    for e in range(episodes):
        writer.add_episode(TensorDict({
            ("observation", "image"): torch.randint(0, 256, (length, 3, image_size, 2 * image_size),
                                                    dtype=torch.uint8, generator=g),
            ("observation", "state"): torch.randn(length, 7, generator=g),
            "action": torch.rand(length, 4, generator=g) * 2 - 1,
            "success": torch.zeros(length, dtype=torch.bool),
        }, [length]), task_id=e % 2)
    writer.close()
    return DemonstrationDataset(path)


def rate(fn, batch: int, seconds: float) -> float:
    fn()  # warm the page cache
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        n += batch
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--dataset", default=None, help="a dataset directory (default: synthetic)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = get_preset(args.preset)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = DemonstrationDataset(args.dataset) if args.dataset else synthetic_dataset(tmp + "/ds", cfg.image_size)
        sizes = dict(history=cfg.history, intervals=cfg.intervals, horizon=cfg.horizon)
        print(f"preset {args.preset}: H_h={cfg.history} V={cfg.intervals} H={cfg.horizon} "
              f"frames {dataset.manifest.image_shape}, {len(dataset)} steps, batch {args.batch}, 1 thread")
        full = WindowSampler(dataset, **sizes)
        bare = WindowSampler(dataset, **sizes, with_instruction=False)
        rb = TensorDictReplayBuffer(storage=dataset.storage(), batch_size=args.batch, transform=WindowTransform(full))
        for name, fn in (("WindowSampler.sample, frames + instruction", lambda: full.sample(args.batch)),
                         ("WindowSampler.sample, frames only", lambda: bare.sample(args.batch)),
                         ("TensorDictReplayBuffer + WindowTransform", rb.sample)):
            print(f"{name:44s} {rate(fn, args.batch, args.seconds):8.0f} windows/s")


if __name__ == "__main__":
    main()
