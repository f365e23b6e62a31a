"""How well does each video-VAE setting keep what moves? Trains the VAE stage of an experiment's dataset
with each setting (cached in the dataset's stage cache, so `aed-rl experiment` runs with the same
setting reuse it) and prints the reconstruction error on all, moving and static pixels
(`aed_rl.analysis.reconstruction`), with a figure of the reconstructions.

    python examples/experiments/vae_quality.py [--experiment history_dropout] [--out runs/experiments] \
        vae.steps=200 vae.steps=2000 vae.width=16,vae.steps=2000

Each argument is one setting: comma-separated `vae.*` overrides of the experiment's training config
(its first variant; seed 0). The last column is the VAE's training time (0 s when cached). The
experiment's dataset must exist (`aed-rl experiment NAME` collects it).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from aed_rl.analysis.reconstruction import episode_middles, plot_reconstructions, reconstruction_errors
from aed_rl.data import DemonstrationDataset
from aed_rl.keys import IMAGE_KEY, TASK_ID_KEY
from aed_rl.trainers import StageCache
from aed_rl.experiments import load_experiment, plan_runs
from aed_rl.trainers.overrides import apply_overrides
from aed_rl.trainers.stages import train_vae_stage


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiment", default="history_dropout")
    parser.add_argument("--out", default="runs/experiments", help="the experiment's --out")
    parser.add_argument("--samples", type=int, default=1024, help="frames whose reconstruction is scored")
    parser.add_argument("settings", nargs="+", help="vae.key=value[,vae.key=value...] per setting")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    run = plan_runs(load_experiment(args.experiment), args.out, progress=False)[0]
    dataset = DemonstrationDataset(run.cfg.dataset)
    frames, tasks = (dataset.steps.get(key).as_subclass(torch.Tensor) for key in (IMAGE_KEY, TASK_ID_KEY))
    cache = StageCache(Path(dataset.path) / "cache")
    print("| VAE setting | R | MSE, all pixels | moving pixels | static pixels | VAE training |")
    print("|---|---|---|---|---|---|")
    vaes = {}
    for setting in args.settings:
        changes = [item.removeprefix("vae.") for item in setting.split(",")]
        cfg = run.cfg.replace(vae=apply_overrides(run.cfg.vae, changes), progress=False)
        start = time.perf_counter()
        vaes[setting], _ = train_vae_stage(dataset, cfg, cache)
        seconds = time.perf_counter() - start
        e = reconstruction_errors(vaes[setting], frames, tasks, samples=args.samples)
        print(f"| {setting} | {e.latent_tokens} | {e.all:.4f} | {e.moving:.4f} | {e.static:.4f} | "
              f"{seconds:.0f} s |", flush=True)
    print(f"moving pixels: {100 * e.moving_fraction:.1f} % of {e.frames} frames")
    shown = episode_middles(dataset.manifest.episodes)
    figure = plot_reconstructions(vaes, frames[shown], Path(args.out) / "vae_quality.png")
    print(f"figure: {figure}")


if __name__ == "__main__":
    main()
