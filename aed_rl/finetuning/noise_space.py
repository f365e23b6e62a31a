"""The DSRL ablation of fine-tuning from reward: a SAC actor chooses the flow's initial noise, the flow
policy's weights frozen (Wagenmaker et al. 2025, their noise-aliased variant, DSRL-NA).

The noise-space critic learns what the round's chunk critic says of the chunk the frozen policy integrates
from each noise: ``Q_W(o, w) ~ min_e Q_e(o, pi(o, w))``. That regression is SAC's TD loss on one-step
terminal transitions (reward ``min_e Q_e(o, pi(o, w))``, done), so TorchRL's ``SACLoss`` trains the
``Q_W`` ensemble, the actor and the entropy temperature unchanged. No env step is spent: the transitions
are the observations of the critic's data, each with ``noises`` noises. The first pass draws them from
``N(0, I)`` clamped to the actor's bound, every later pass from the actor trained so far, where it acts, and
adds them to the earlier passes' (an actor left alone with a noise-space critic finds where that critic
extrapolates too high; the next pass adds the true values where the actor acts).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss, SoftUpdate
from tqdm.auto import tqdm

from aed_rl.finetuning.config import NoiseActorConfig
from aed_rl.modules import ChunkCritic, FlowMatchingSampler
from aed_rl.modules.noise_actor import NOISE_KEY, NOISE_OBSERVATION_KEY, noise_actor, noise_qvalue
from aed_rl.trainers import get_rng_state, load_checkpoint, save_checkpoint, set_rng_state

__all__ = ["NOISE_ACTOR_NAME", "noise_sac_loss", "noise_table", "train_noise_actor", "transitions"]

#: A round's noise actor checkpoint (its ``model``: the SAC loss module's state, actor, critics, temperature).
NOISE_ACTOR_NAME = "noise_actor.pt"
#: Steps the reported training metrics average over (the last ones of a pass).
METRIC_WINDOW = 100


def noise_sac_loss(observation_dim: int, noise_dim: int, cfg: NoiseActorConfig, seed: int) -> SACLoss:
    """A fresh noise actor and critic ensemble (initialised from ``seed``, the caller's RNG untouched) in
    TorchRL's ``SACLoss`` (squared TD error, the entropy target ``-noise_dim``)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        actor = noise_actor(observation_dim, noise_dim, hidden=cfg.hidden, bound=cfg.bound)
        qvalue = noise_qvalue(observation_dim, noise_dim, hidden=cfg.hidden)
        loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=cfg.alpha_init,
                       action_spec=Bounded(-cfg.bound, cfg.bound, shape=(noise_dim,)))
    loss.make_value_estimator(gamma=0.0)  # one-step terminal transitions: the target is the reward
    return loss


@torch.inference_mode()
def noise_table(sampler: FlowMatchingSampler, critic: ChunkCritic, windows: ReplayBuffer, *, observations: int,
                noises: int, bound: float, actor=None, desc: str = "noise table", progress: bool = False) -> TensorDict:
    """``observations`` observations, ``noises`` noises each -> a ``TensorDict [M]``: the normalised
    ``"observation"`` ``[M, D]``, the flattened ``"noise"`` ``[M, noises, H d_f]`` (from ``N(0, I)``, or
    ``actor``'s samples, clamped to ``[-bound, bound]``), and the critic's ``"value"`` ``[M, noises]`` of the
    chunk the sampler integrates from each (the ensemble's minimum, of the chunk clamped as executed).

    Args:
        windows: batches of the policy's windows (their observations are the table's).
    """
    rows, shape, seen = [], (sampler.horizon, sampler.action_dim), 0
    bar = tqdm(total=observations, desc=desc, unit="obs", disable=not progress, leave=False)
    while seen < observations:
        td = windows.sample().reshape(-1)[: observations - seen]
        observation = critic.read_observation(td)  # [b, D]
        if actor is None:
            noise = torch.randn(len(td), noises, *shape)
        else:
            with set_exploration_type(ExplorationType.RANDOM):
                dist = actor.get_dist(TensorDict({NOISE_OBSERVATION_KEY: observation}, batch_size=[len(td)]))
                noise = dist.sample((noises,)).transpose(0, 1).unflatten(-1, shape)
        noise = noise.clamp(-bound, bound).to(sampler.model.param_dtype)
        chunks = sampler.sample_many(td, noises, noise=noise).clamp(-1.0, 1.0)  # [b, noises, H, d_f]
        value = critic.value(observation[:, None], chunks).amin(-1).float()  # [b, noises]
        rows.append(TensorDict({"observation": observation.float(), "noise": noise.flatten(-2).float(),
                                "value": value}, batch_size=[len(td)]))
        seen += len(td)
        bar.update(len(td))
    bar.close()
    return torch.cat(rows)


def transitions(table: TensorDict) -> TensorDict:
    """:func:`noise_table`'s rows as ``SACLoss``'s one-step terminal transitions ``[M noises]``:
    ``NOISE_OBSERVATION_KEY``, ``NOISE_KEY``, and under ``"next"`` the reward (the value), done."""
    noises = table["noise"].shape[1]
    out = TensorDict({NOISE_OBSERVATION_KEY: table["observation"][:, None].expand(-1, noises, -1),
                      NOISE_KEY: table["noise"], ("next", "reward"): table["value"][..., None]},
                     batch_size=[len(table), noises]).reshape(-1)
    out["next", NOISE_OBSERVATION_KEY] = out[NOISE_OBSERVATION_KEY]
    out["next", "done"] = out["next", "terminated"] = torch.ones(len(out), 1, dtype=torch.bool)
    return out


def train_noise_actor(loss: SACLoss, make_table, path: Path, *, cfg: NoiseActorConfig, seed: int,
                      progress: bool = False, desc: str = "noise actor") -> dict:
    """``cfg.passes`` passes of ``cfg.steps`` AdamW steps of ``loss`` on the transitions of every pass so far
    (each pass's ``make_table(actor)``: :func:`noise_table` from ``N(0, I)`` for ``actor=None``, then from the
    actor), the target critics soft-updated after each step; checkpointed to ``path`` at the end of each pass. A checkpoint
    at ``path`` resumes after its last pass (weights, optimiser, RNG: the same next table and losses); one of
    other settings is refused. The caller's torch RNG is left as it was.

    Returns:
        per pass, the means over its last :data:`METRIC_WINDOW` steps of ``loss_actor``, ``loss_qvalue``,
        ``alpha``, ``entropy``, its table's ``value_mean`` / ``value_max``, and its ``seconds`` (table and
        steps; kept by the checkpoint, so a finished training read back reports them too).
    """
    settings = dataclasses.asdict(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        optimizer = torch.optim.AdamW(loss.parameters(), lr=cfg.lr)
        updater = SoftUpdate(loss, tau=cfg.tau)  # before a resume: it copies the critics into their targets
        done, tables = [], []
        if path.exists():
            state = load_checkpoint(path)
            if state.get("settings") != settings:
                raise ValueError(f"{path}: a noise actor trained under other settings ({state.get('settings')}, "
                                 f"now {settings}): remove its directory to train it again")
            loss.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            set_rng_state(state["rng"])
            done = [dict(p) for p in state["passes"]]
            tables = [TensorDict(t, batch_size=[len(t["value"])]) for t in state["tables"]]
        buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.passes * cfg.observations * cfg.noises),
                              batch_size=cfg.batch_size)
        for table in tables:
            buffer.extend(transitions(table))
        for p in range(len(done), cfg.passes):
            start = time.perf_counter()
            table = make_table(loss.actor_network if p else None)
            tables.append(table)
            buffer.extend(transitions(table))
            history = []
            for _ in tqdm(range(cfg.steps), desc=f"{desc}, pass {p + 1}", unit="step", disable=not progress,
                          leave=False):
                out = loss(buffer.sample())
                optimizer.zero_grad()
                (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
                optimizer.step()
                updater.step()
                history = [*history, {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "alpha", "entropy")}
                           ][-METRIC_WINDOW:]
            value = table["value"]
            done.append({**{k: sum(h[k] for h in history) / len(history) for k in history[0]},
                         "value_mean": float(value.mean()), "value_max": float(value.max()), "steps": cfg.steps,
                         "seconds": time.perf_counter() - start})
            save_checkpoint(path, step=(p + 1) * cfg.steps, model=loss.state_dict(), optimizer=optimizer.state_dict(),
                            rng=get_rng_state(), passes=done, settings=settings,
                            tables=[t.to_dict() for t in tables])
    return {"passes": done}
