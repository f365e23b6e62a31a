"""What the load-time integrity checks cost on a dataset of realistic size (default 20k rows of 64 px frames).

Times, on one thread: loading a :class:`~aed_rl.data.DemonstrationDataset` (every file's size checked
against its ``meta.json``, states and actions checked finite), hashing its step files (SHA-256, MB/s)
and the same with the sidecar memo, and opening a stage cache of latents and targets of that many rows
(every float checked finite).

    python benchmarks/bench_data_checks.py [--rows 20000] [--image-size 64]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch
from tensordict import TensorDict

from aed_rl.data import DemonstrationDataset, write_synthetic_dataset
from aed_rl.data.memmap import content_hashes, open_memmap


def seconds(fn, repeat: int = 3) -> float:
    """Best of ``repeat`` wall-clock times of ``fn()``."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=20_000)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        length = 200
        ds = write_synthetic_dataset(tmp + "/ds", lengths=[length] * (args.rows // length), image_size=args.image_size,
                                     state_dim=39)
        steps = ds.path / ds.manifest.storage
        mb = sum(f.stat().st_size for f in steps.rglob("*.memmap")) / 1e6
        print(f"dataset: {len(ds)} rows, {mb:.0f} MB of step files")
        loading = seconds(lambda: DemonstrationDataset(ds.path))
        print(f"load (sizes, schema, finite states/actions): {loading * 1e3:.1f} ms")
        hashing = seconds(lambda: content_hashes(steps, len(ds)))
        print(f"SHA-256 of the step files (page cache warm): {hashing:.2f} s = {mb / hashing:.0f} MB/s")
        memo = tmp + "/memo.json"
        settled = time.time_ns() - 3600 * 10**9
        for file in steps.rglob("*.memmap"):
            os.utime(file, ns=(settled, settled))
        content_hashes(steps, len(ds), memo)
        remembered = seconds(lambda: content_hashes(steps, len(ds), memo))
        print(f"the same, remembered in the sidecar: {remembered * 1e3:.1f} ms")
        R, c_z, B_z, d_z = 32, 16, 32, 64  # the default VAE (4 stages, 16 channels) and conv targets at 64 px
        TensorDict({"latents": torch.randn(len(ds), R, c_z), "targets": torch.randn(len(ds), B_z, d_z)},
                   [len(ds)]).memmap(tmp + "/features")
        cache_mb = len(ds) * (R * c_z + B_z * d_z) * 4 / 1e6
        print(f"open a {cache_mb:.0f} MB latents+targets cache (all finite-checked): "
              f"{seconds(lambda: open_memmap(tmp + '/features', rows=len(ds))) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
