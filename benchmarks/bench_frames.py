"""Frames on request: the per-step cost split of an ``AEDPolicy`` rollout, every frame vs frames on request.

One Meta-World task in this process (one torch thread), an untrained :class:`AEDPolicy` at a preset
(default ``cpu``: two 64² views, ``H_h = 32``, ``V = 8``, ``n = 10``, K = 10 Euler steps), the same
seeded episode (``env.rollout`` over ``TransformedEnv(env, InitTracker())``, no early stop) run as

- **every frame**: today's loop, every step rendered and VAE-encoded (``request_frames=False`` and
  every frame read);
- **on request**: the policy encodes and requests only the frames its replans read (every other one
  at ``n = 10, k = 4``); the env renders only those.

The runs alternate (``--repeats`` times each). Each step's wall time is split into physics
(``sim.step``), rendering (the camera rig), policy (its forward: VAE encodes + replans, VAE shown
apart) and the rest (TorchRL: transforms, spec checks, ``step_mdp``, tensordict copies). Prints a
Markdown table and whether both runs gave the same actions:

    PYTHONPATH=. python benchmarks/bench_frames.py [--task reach-v3] [--steps 200] [--repeats 2] [--preset cpu]
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch
from torchrl.envs import ExplorationType, InitTracker, TransformedEnv, set_exploration_type

from aed_rl.collectors import MetaWorldEnv
from aed_rl.config import get_preset
from aed_rl.modules import AEDPolicy
from bench_eval import untrained_policy  # this directory (python benchmarks/bench_frames.py)


def _timed(fn, totals: dict, name: str):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] += time.perf_counter() - start
    return wrapper


def run(policy: AEDPolicy, task: str, steps: int, size: int, every_frame: bool) -> tuple[dict, torch.Tensor, int]:
    """One seeded rollout; ``(seconds per part, actions [steps, 4], frames rendered)``."""
    totals: dict[str, float] = defaultdict(float)
    base = MetaWorldEnv(task, image_size=size, max_steps=500, seed=0)
    base._sim.step = _timed(base._sim.step, totals, "physics")
    renders = []
    render = base._rig.render
    base._rig.render = _timed(lambda data: (renders.append(1), render(data))[1], totals, "rendering")
    env = TransformedEnv(base, InitTracker())
    policy.reset()
    policy.request_frames = not every_frame
    reads_frame = type(policy).reads_frame
    policy.reads_frame = (lambda t: torch.ones(t.shape, dtype=torch.bool)) if every_frame else reads_frame.__get__(policy)
    encode = policy.vae.encode
    policy.vae.encode = _timed(encode, totals, "vae")
    forward = policy.forward
    policy.forward = _timed(forward, totals, "policy")
    env.set_seed(0)
    torch.manual_seed(0)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            start = time.perf_counter()
            rollout = env.rollout(steps, policy, break_when_any_done=False)
            totals["total"] = time.perf_counter() - start
    finally:
        policy.vae.encode, policy.forward = encode, forward
        del policy.reads_frame
        env.close()
    return totals, rollout["action"], len(renders)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reach-v3")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--preset", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = get_preset(args.preset)
    policy = untrained_policy(args.preset)
    runs = {"every frame": (True, []), "on request": (False, [])}
    actions, rendered = {}, {}
    run(policy, args.task, 20, cfg.image_size, False)  # warm-up
    for _ in range(args.repeats):
        for name, (every, results) in runs.items():
            totals, actions[name], rendered[name] = run(policy, args.task, args.steps, cfg.image_size, every)
            results.append(totals)
    print(f"task={args.task} steps={args.steps} repeats={args.repeats} preset={args.preset} "
          f"image=2x{cfg.image_size}^2 H_h={cfg.history} V={cfg.intervals} n={cfg.execute_steps}")
    print("| run | frames rendered | physics | rendering | policy (VAE) | TorchRL + rest | ms / step | env steps/s |")
    print("|---|---|---|---|---|---|---|---|")
    per_step = {}
    for name, (_, results) in runs.items():
        ms = {part: 1000 * sum(r[part] for r in results) / (len(results) * args.steps)
              for part in ("physics", "rendering", "policy", "vae", "total")}
        rest = ms["total"] - ms["physics"] - ms["rendering"] - ms["policy"]
        per_step[name] = ms
        print(f"| {name} | {rendered[name]} / {args.steps + 1} | {ms['physics']:.2f} | {ms['rendering']:.2f} | "
              f"{ms['policy']:.2f} ({ms['vae']:.2f}) | {rest:.2f} | {ms['total']:.2f} | {1000 / ms['total']:.1f} |")
    old, new = per_step["every frame"], per_step["on request"]
    print(f"\nspeed-up (env steps/s, on request / every frame): {old['total'] / new['total']:.2f}x; "
          f"rendering {old['rendering'] / max(new['rendering'], 1e-9):.2f}x less, "
          f"VAE {old['vae'] / max(new['vae'], 1e-9):.2f}x less")
    print(f"same actions: {torch.equal(actions['every frame'], actions['on request'])}")


if __name__ == "__main__":
    main()
