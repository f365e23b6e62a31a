"""Collection throughput: env steps per second with rendering, one process, one thread.

Runs the scripted expert through ``MetaWorldEnv`` (two camera views) for a few
episodes per task and splits a step's cost into simulation + expert and
rendering.

    python benchmarks/bench_collection.py [--tasks reach-v3,pick-place-v3] [--episodes 2] [--image-size 64]
"""
from __future__ import annotations

import argparse
import time

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch

from aed_rl.collectors import make_env, make_expert, resolve_tasks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="reach-v3,pick-place-v3,drawer-open-v3")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{'task':24s} {'steps':>6s} {'steps/s':>8s} {'render ms/step':>15s} {'sim+expert ms/step':>19s}")
    total_steps = total_time = 0.0
    for task in resolve_tasks(args.tasks):
        env = make_env(task, image_size=args.image_size, post_success_steps=5, seed=0)
        expert = make_expert(task)
        steps, start = 0, time.perf_counter()
        for _ in range(args.episodes):
            with torch.no_grad():
                steps += env.rollout(env.max_steps, expert, break_when_any_done=True).shape[0]
        seconds = time.perf_counter() - start
        sim = env._sim.data if hasattr(env, "_sim") else env._env.physics.data.ptr
        t = time.perf_counter()
        for _ in range(50):
            env._rig.render(sim)
        render_ms = (time.perf_counter() - t) / 50 * 1000
        env.close()
        ms = seconds / steps * 1000
        print(f"{task:24s} {steps:6d} {steps / seconds:8.1f} {render_ms:15.2f} {ms - render_ms:19.2f}")
        total_steps, total_time = total_steps + steps, total_time + seconds
    print(f"{'all':24s} {int(total_steps):6d} {total_steps / total_time:8.1f}   "
          f"(two {args.image_size}^2 views per step, 1 process, 1 thread)")


if __name__ == "__main__":
    main()
