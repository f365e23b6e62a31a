"""Evaluation throughput: env steps per second of ``evaluate``, rendering included.

Two policies — the scripted experts and an untrained :class:`AEDPolicy` at a
preset (default ``cpu``, built with ``AEDWorldActionModel.from_config``, K=10
Euler steps, replanning every 10 steps). ``--mode batched`` (default): all in
this process with one torch thread, the expert sequentially (``envs=1``: the
rate of collecting its demonstrations), the AED policy rendering and encoding
every frame sequentially (the evaluation loop before frames on request and
batching), and the AED policy with frames on request, sequentially and with
``envs`` = 2, 4, 8, 16 envs in lockstep (one policy call per step), each run's
rate as a ratio to the expert's. ``--mode workers``: the earlier table,
in-process with 1 and 2 torch threads and in 2 worker processes. Wall time
includes building the envs (and, for workers, spawning them). Prints a
Markdown table:

    PYTHONPATH=. python benchmarks/bench_eval.py [--tasks reach-v3] [--episodes 16] [--max-steps 40]
        [--policies expert,aed] [--envs 1,2,4,8,16] [--mode batched|workers|serial] [--split]

``--mode serial`` times the env alone: N envs of the first task stepped with zero
actions, the project's ``BatchedEnv`` against TorchRL's ``SerialEnv``, twice in
alternation (``--envs``' largest N, 50 batched steps each).

``--split`` profiles each run (cProfile) and prints its cost per env step:
rendering, Meta-World physics (and resets), the policy, the rest (TorchRL
and the batching), env construction left out (profiling slows every part a
little).
"""
from __future__ import annotations

import argparse
import cProfile
import pstats

import time

import aed_rl  # noqa: F401  (chooses the MuJoCo GL backend before mujoco is imported)
import torch
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv

from aed_rl.collectors import make_env, make_expert, resolve_tasks
from aed_rl.collectors.batched_env import BatchedEnv
from aed_rl.collectors.evaluation import evaluate
from aed_rl.collectors.metaworld_env import STATE_DIM
from aed_rl.config import get_preset
from aed_rl.trainers.configuration import VAEConfig
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)


def untrained_policy(preset: str, request_frames: bool = True) -> AEDPolicy:
    """An ``AEDPolicy`` with random weights at ``preset`` for a Meta-World env (4-D actions, 7-D state), its VAE
    that of a training config's defaults (``VAEConfig``: 4 stages, ``R = 32`` latent tokens per 64x128 frame, as
    ``mt10_cpu`` trains it); ``request_frames=False``: every frame rendered and encoded, as before frames on
    request."""
    torch.manual_seed(0)
    cfg, vae_cfg = get_preset(preset), VAEConfig()
    vae = ConvVideoVAE(cfg.image_size, latent_channels=vae_cfg.latent_channels, width=vae_cfg.width,
                       stages=vae_cfg.stages).freeze()
    tok = FASTActionTokenizer.fit(torch.rand(4000, 4) * 2 - 1, vocab_size=cfg.dictionary_size,
                                  max_tokens=cfg.max_tokens)
    model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=STATE_DIM, latent_channels=16,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=64)
    aggregator = HistoryActionAggregator([True] * 3 + [False], cfg.intervals)
    return AEDPolicy(model, vae=vae, tokenizer=tok, aggregator=aggregator,
                     instruction_encoder=HashingInstructionEncoder(embed_dim=64), history=cfg.history,
                     execute_steps=cfg.execute_steps, steps=cfg.euler_steps, action_low=-torch.ones(4),
                     action_high=torch.ones(4), request_frames=request_frames)


def cost_split(stats: pstats.Stats, seconds: float, steps: int) -> str:
    """``rendering / physics / policy / rest`` ms per env step of a profiled run, env construction left out."""
    def cumulative(name: str, file: str) -> float:
        return sum(v[3] for k, v in stats.stats.items() if k[2] == name and file in k[0])

    build = cumulative("__init__", "metaworld_env.py")
    rendering = cumulative("render", "cameras.py")
    parts = {"rendering": rendering,
             "physics + resets": cumulative("_step", "metaworld_env.py") + cumulative("_reset", "metaworld_env.py")
             - rendering,
             "policy": cumulative("forward", "chunk_policy.py")}
    parts["rest"] = seconds - build - sum(parts.values())
    split = ", ".join(f"{name} {1e3 * value / steps:.1f}" for name, value in parts.items())
    return f"{split} ms/step; {steps / (seconds - build):.1f} env steps/s without the {build:.1f} s of env builds"


def serial_vs_batched(task: str, n: int, image_size: int, steps: int = 50) -> None:
    """Env steps/s of ``n`` envs of ``task`` under ``BatchedEnv`` and ``SerialEnv`` (construction left out)."""
    def make():
        return make_env(task, image_size=image_size)

    torch.set_num_threads(1)
    for name, build in [("BatchedEnv", lambda: BatchedEnv(make, n)), ("SerialEnv", lambda: SerialEnv(n, make))] * 2:
        env = TransformedEnv(build(), InitTracker())
        td = env.reset()
        start = time.perf_counter()
        for _ in range(steps):
            td.set("action", torch.zeros(*env.action_spec.shape))
            _, td = env.step_and_maybe_reset(td)
        print(f"| {name} | {n} | {n * steps / (time.perf_counter() - start):.1f} |", flush=True)
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="reach-v3")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per task")
    parser.add_argument("--max-steps", type=int, default=40, help="step limit (the untrained policy never succeeds)")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--policies", default="expert,aed", help="which policies: expert, aed or both")
    parser.add_argument("--envs", default="1,2,4,8,16", help="batch sizes of the AED policy (--mode batched)")
    parser.add_argument("--mode", choices=("batched", "workers", "serial"), default="batched")
    parser.add_argument("--split", action="store_true", help="print each run's cost per env step (profiled)")
    args = parser.parse_args()
    tasks = resolve_tasks(args.tasks)
    cfg = get_preset(args.preset)
    if args.mode == "serial":
        print("| env | N | env steps/s |\n|---|---|---|")
        serial_vs_batched(tasks[0], max(map(int, args.envs.split(","))), cfg.image_size)
        return
    chosen = args.policies.split(",")
    aed = f"untrained AEDPolicy ({args.preset})"
    policies = {}
    if "expert" in chosen:
        policies["scripted expert"] = make_expert
    before = f"{aed}, every frame"
    if "aed" in chosen:
        if args.mode == "batched":
            policies[before] = untrained_policy(args.preset, request_frames=False)
        policies[aed] = untrained_policy(args.preset)
    if args.mode == "batched":  # (label, workers, threads, envs)
        runs = {name: [(f"in-process, envs={n}", 1, 1, n) for n in map(int, args.envs.split(","))]
                for name in policies}
        for name in ("scripted expert", before):  # the expert's collection rate; the loop before issue 20
            runs.get(name, [])[:] = [("in-process, envs=1", 1, 1, 1)]
    else:
        runs = {name: [("in-process, 1 thread", 1, 1, 1), ("in-process, 2 threads", 1, 2, 1),
                       ("2 workers x 1 thread", 2, 1, 1)] for name in policies}
    print(f"tasks={','.join(tasks)} episodes/task={args.episodes} max_steps={args.max_steps} "
          f"image=2x{cfg.image_size}^2")
    print("| policy | run | env steps | seconds | env steps/s | / expert | success |")
    print("|---|---|---|---|---|---|---|")
    expert_rate = None
    for name, policy in policies.items():
        for label, workers, threads, envs in runs[name]:
            torch.set_num_threads(threads)
            profile = cProfile.Profile() if args.split else None
            if profile:
                profile.enable()
            out = evaluate(policy, tasks, args.episodes, max_steps=args.max_steps, workers=workers, envs=envs,
                           progress=False, env_kwargs={"image_size": cfg.image_size})
            if profile:
                profile.disable()
                print(f"{name}, {label}: {cost_split(pstats.Stats(profile), out['seconds'], out['env_steps'])}")
            rate = out["env_steps_per_second"]
            if name == "scripted expert" and expert_rate is None:
                expert_rate = rate
            ratio = f"{rate / expert_rate:.2f}" if expert_rate else "–"
            print(f"| {name} | {label} | {out['env_steps']} | {out['seconds']:.1f} | {rate:.1f} | {ratio} | "
                  f"{100 * out['mean_success_rate']:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
