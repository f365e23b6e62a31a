"""Fine-tuning from reward alone (``method="critic"``): a chunk critic judges the flow policy's chunks, the
rollouts act on the best of ``N``, and the policy is distilled on what they executed (PA-RL, Sobol Mark et
al. 2024), so that it runs at ``N = 1``; in rounds, resumable. No expert is called.

:func:`critic_rounds` reads top to bottom. Round 0 (``round-0``) evaluates the starting checkpoint
(``eval``, ``N = 1``), trains the critic on the demonstrations alone (``critic/critic.pt``; or takes
``critic.checkpoint``), and evaluates the same weights acting on the best of ``N`` (``eval-best-of-n``).
Round ``r``:

1. **gather** (``round-r/data``): round ``r-1``'s policy and critic roll out, the critic choosing among
   ``N`` chunks per replan (a softmax at ``critic.temperature``); every episode, solved or not, is kept
   with its rewards;
2. **critic** (``round-r/critic``): from round ``r-1``'s critic, ``critic.steps`` steps on chunk transitions
   (:class:`~aed_rl.data.ChunkTransitionSampler`), ``critic.online_fraction`` of each batch from all the
   rollouts so far, the rest from the demonstrations (TorchRL's ``ReplayBufferEnsemble``);
3. **distill** (``round-r/train``, every ``critic.distill_every`` rounds): the policy's own losses on the
   rollouts' windows (their targets: the chunks the critic chose, as executed) mixed with the demonstrations
   (``train.demo_fraction``), from round ``r-1``'s weights; otherwise the weights carry over;
4. **evaluate**: the fixed episodes at ``N = 1`` (``eval``: the deployed policy) and at best of ``N``
   (``eval-best-of-n``), paired with every other round's.

Every round's best-of-``N`` choice is then inspected on its critic's data (``"selection"`` in ``round.json``:
:func:`~aed_rl.modules.selection_statistics`, what the critic expects to gain against how much its members
disagree). With ``noise_actor.evaluate``, every round also trains the DSRL ablation on its critic, a SAC actor over the
frozen policy's initial noise (``noise-actor``, :mod:`~aed_rl.finetuning.noise_space`), and evaluates it on
the same episodes (``eval-noise-actor``). The run's table (``rounds.md``, ``rounds.json``) and plot
(``rounds.png``: success against env steps) are rewritten after every round.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
from collections import defaultdict
from pathlib import Path

import torch
from torchrl.data import ReplayBuffer
from tqdm.auto import tqdm

from aed_rl.analysis.significance import format_percent
from aed_rl.collectors.labelled_rollouts import labelled_rollouts
from aed_rl.data import ChunkTransitionSampler, DemonstrationDataset, transition_buffer
from aed_rl.devices import resolve_device
from aed_rl.files import exclusive_directory, write_text_atomic
from aed_rl.finetuning.config import FinetuneConfig
from aed_rl.finetuning.critic_training import (
    CRITIC_NAME,
    CriticMismatch,
    acting_critic,
    critic_layout,
    critic_loss,
    load_critic,
    train_critic,
)
from aed_rl.finetuning.extra_data import frozen_stages, mixed_buffer
from aed_rl.finetuning.noise_space import NOISE_ACTOR_NAME, noise_sac_loss, noise_table, train_noise_actor
from aed_rl.finetuning.round_steps import (
    GATHER_NAME,
    FinetuneRefused,
    check_settings,
    critic_demos,
    evaluate_round,
    finished,
    gather_into,
    rollout_writer,
    round_windows,
    sha256,
    train_round,
    write_round,
)
from aed_rl.keys import REWARD_KEY
from aed_rl.modules import BestOfNPlanner, ChunkCritic, NoisePlanner, selection_statistics
from aed_rl.trainers import (
    CHECKPOINT_NAME,
    CheckpointError,
    PreparedStages,
    TrainConfig,
    load_policy,
    prepare_stages,
    state_normalizer,
)

__all__ = ["critic_rounds"]


@dataclasses.dataclass
class _Run:
    """What every round reads: the settings, the run's stages and the critic's layout."""

    cfg: FinetuneConfig
    train_cfg: TrainConfig
    demos: DemonstrationDataset
    tasks: list[str]
    out: Path
    prepared: PreparedStages
    layout: dict[str, int]
    demo_transitions: ChunkTransitionSampler
    frozen: dict[Path, PreparedStages] = dataclasses.field(default_factory=dict)

    def critic(self, r: int) -> Path:
        return self.out / f"round-{r}" / "critic" / CRITIC_NAME

    def policy(self, r: int) -> Path:
        """Round ``r``'s weights: the last distilled by then, or the starting checkpoint."""
        every = self.cfg.critic.distill_every
        last = r - r % every if every else 0
        return self.out / f"round-{last}" / "train" / CHECKPOINT_NAME if last else Path(self.cfg.checkpoint)

    def frozen_stages(self, path: Path) -> PreparedStages:
        """The run's frozen stages applied to the rollouts at ``path``, computed once: the critic and the
        distillation read them, every later round again."""
        if path not in self.frozen:
            self.frozen[path] = frozen_stages(DemonstrationDataset(path), self.demos, self.train_cfg, self.prepared)
        return self.frozen[path]

    def acting_critic(self, r: int) -> ChunkCritic:
        """Round ``r``'s critic, as it acts."""
        return acting_critic(self.critic(r), self.layout)


def _start(cfg: FinetuneConfig, train_cfg: TrainConfig, demos: DemonstrationDataset, tasks: list[str],
           out: Path) -> _Run:
    """The run's stages, critic layout and the transitions of the critic's demonstrations (``critic.demos``,
    through the run's frozen stages, or the checkpoint's); a given critic checked against them."""
    cc = cfg.critic
    run_cfg = dataclasses.replace(train_cfg, threads=cfg.threads, progress=cfg.progress, device=cfg.device)
    prepared = prepare_stages(demos, run_cfg, resolve_device(cfg.device))
    chunk_steps = train_cfg.model_config().execute_steps  # what the policy executes of each chunk
    layout = critic_layout(prepared, demos, chunk_steps, cc)
    if cc.checkpoint:
        try:
            load_critic(cc.checkpoint, layout)
        except (CheckpointError, CriticMismatch, FileNotFoundError) as err:
            raise FinetuneRefused(f"critic.checkpoint: {err}") from err
    learnt_from = critic_demos(cfg, demos)
    stages = prepared if learnt_from is demos else frozen_stages(learnt_from, demos, run_cfg, prepared)
    transitions = ChunkTransitionSampler(learnt_from, stages.latents, stages.instructions, state_normalizer(demos),
                                         chunk_steps=chunk_steps, gamma=cc.gamma, reward=cc.reward,
                                         reward_scale=cc.reward_scale, absorbing_success=cc.absorbing_success,
                                         normalizer=demos.normalizer)
    return _Run(cfg, run_cfg, demos, tasks, out, prepared, layout, transitions)


def critic_rounds(cfg: FinetuneConfig, train_cfg: TrainConfig, demos: DemonstrationDataset, tasks: list[str],
                  out: Path) -> dict:
    """Run (or resume) ``cfg``'s rounds (``cfg.method == "critic"``) into ``out``; returns ``{"rounds": [row, ...],
    "final_rollouts": None, "out_dir": ...}``.

    Raises:
        FinetuneRefused: ``critic.checkpoint`` is not a critic of this run's observation layout, or ``out``
            holds a run with other settings.
    """
    with exclusive_directory(out, "aed-rl finetune"):
        check_settings(out, cfg)
        run = _start(cfg, train_cfg, demos, tasks, out)
        rows = []
        for r in range(cfg.rounds + 1):
            rows.append(finished(out / f"round-{r}") or (_round(run, r) if r else _round_zero(run)))
            if cfg.critic.selection_observations and cfg.critic.n > 1 and "selection" not in rows[-1]:
                rows[-1] = write_round(out / f"round-{r}", {**rows[-1], "selection": _selection(run, r)})
            if cfg.noise_actor.evaluate:  # kept in round.json too, with the round's other results
                rows[-1] = write_round(out / f"round-{r}", {**rows[-1], "eval_noise_actor": _noise_actor(run, r)})
            _write_table(out, rows)
    return {"rounds": rows, "final_rollouts": None, "out_dir": str(out)}


def _round_zero(run: _Run) -> dict:
    cc = run.cfg.critic
    if cc.checkpoint:
        run.critic(0).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cc.checkpoint, run.critic(0))
        trained = {"from": cc.checkpoint}
    else:
        trained = _train_critic(run, 0, transition_buffer(run.demo_transitions, cc.batch_size))
    return write_round(run.out / "round-0", {"round": 0, "critic": trained, **_evaluations(run, 0)})


def _round(run: _Run, r: int) -> dict:
    cfg, directory = run.cfg, run.out / f"round-{r}"
    data = directory / "data"
    if not data.exists():
        gather_into(data, lambda work: _gather(run, r, work))
    gathered = json.loads((data / GATHER_NAME).read_text())
    datasets = [run.out / f"round-{i}" / "data" for i in range(1, r + 1)]
    critic = _train_critic(run, r, _critic_buffer(run, datasets))
    distilled = None
    if cfg.critic.distill_every and r % cfg.critic.distill_every == 0:
        distilled = train_round(cfg, run.train_cfg, run.demos, datasets, run.policy(r - 1), directory / "train",
                                solved_only=cfg.critic.distill_solved_only, frozen=run.frozen)
    return write_round(directory, {"round": r, "data": gathered, "critic": critic, "train": distilled,
                                   **_evaluations(run, r)})


def _critic_buffer(run: _Run, datasets: list[Path]) -> ReplayBuffer:
    """Batches of chunk transitions: ``critic.online_fraction`` from the rollouts ``datasets``, the rest
    demonstrations; the rollouts read through the run's frozen stages and normalisation."""
    cc, demos = run.cfg.critic, run.demos
    offline = transition_buffer(run.demo_transitions, cc.batch_size)
    if not cc.online_fraction:
        return offline
    states = state_normalizer(demos)
    online = []
    for path in datasets:
        stages = run.frozen_stages(path)
        sampler = ChunkTransitionSampler(DemonstrationDataset(path), stages.latents, stages.instructions, states,
                                         chunk_steps=run.layout["chunk_steps"], gamma=cc.gamma, reward=cc.reward,
                                         reward_scale=cc.reward_scale, absorbing_success=cc.absorbing_success,
                                         normalizer=demos.normalizer)
        online.append(transition_buffer(sampler, cc.batch_size))
    return mixed_buffer(offline, online, demo_fraction=1.0 - cc.online_fraction, batch_size=cc.batch_size,
                        slices=run.cfg.train.slices)


def _train_critic(run: _Run, r: int, buffer) -> dict:
    cc, path = run.cfg.critic, run.critic(r)
    path.parent.mkdir(parents=True, exist_ok=True)
    start, seed = time.perf_counter(), run.cfg.rollout.seed * 1000 + r
    metrics = train_critic(critic_loss(run.layout, cc.expectile, seed=seed), buffer, path, layout=run.layout, cfg=cc,
                           seed=seed, start=run.critic(r - 1) if r else None, progress=run.cfg.progress,
                           desc=f"round {r} critic")
    return {**metrics, "seconds": time.perf_counter() - start}


def _best_of_n(run: _Run, r: int, temperature: float):
    """A :class:`~aed_rl.modules.BestOfNPlanner` factory over a policy's own planner, round ``r``'s critic."""
    critic, cc = run.acting_critic(r), run.cfg.critic
    return lambda policy: BestOfNPlanner(policy.planner, critic, n=cc.n, temperature=temperature, margin=cc.margin,
                                         noise_scale=cc.noise_scale)


def _evaluations(run: _Run, r: int) -> dict:
    """Round ``r``'s weights on the fixed episodes, at ``N = 1`` and acting on the best of ``N`` by its critic
    (``critic.n = 1``: the same evaluation, run once)."""
    directory, checkpoint = run.out / f"round-{r}", run.policy(r)
    if r and checkpoint == run.policy(r - 1) and not (directory / "eval").exists():
        # the same weights on the same episodes: round r-1's episodes, read back by the resumed evaluation
        shutil.copytree(run.out / f"round-{r - 1}" / "eval", directory / "eval")
    plain = evaluate_round(run.cfg, checkpoint, run.tasks, directory / "eval")
    cc = run.cfg.critic
    if cc.n == 1:
        return {"policy": str(checkpoint), "eval": plain, "eval_best_of_n": plain}
    settings = {"critic_sha256": sha256(run.critic(r)), "best_of_n": cc.n}
    if cc.margin:  # named only where set: the settings of earlier runs stay as they were
        settings["margin"] = cc.margin
    if cc.noise_scale != 1:
        settings["noise_scale"] = cc.noise_scale
    best = evaluate_round(run.cfg, checkpoint, run.tasks, directory / "eval-best-of-n", planner=_best_of_n(run, r, 0.0),
                          planner_settings=settings)
    return {"policy": str(checkpoint), "eval": plain, "eval_best_of_n": best}


def _noise_actor(run: _Run, r: int) -> dict:
    """The DSRL ablation over round ``r``: a noise actor trained on its critic and its policy's chunks
    (:mod:`~aed_rl.finetuning.noise_space`; the observations of the critic's data, without history dropout),
    then evaluated on the fixed episodes -> ``{"train": ..., "eval": ...}``."""
    cfg, nc = run.cfg, run.cfg.noise_actor
    directory, checkpoint = run.out / f"round-{r}" / "noise-actor", run.policy(r)
    critic, sampler = run.acting_critic(r), load_policy(checkpoint).planner

    windows = functools.cache(lambda: _windows(run, r))  # on the first table a pass needs: none when read back

    def table(actor):
        return noise_table(sampler, critic, windows(), observations=nc.observations, noises=nc.noises, bound=nc.bound,
                           actor=actor, progress=cfg.progress, desc=f"round {r} noise table")

    directory.mkdir(parents=True, exist_ok=True)
    seed = cfg.rollout.seed * 1000 + r
    loss = noise_sac_loss(critic.observation_dim, sampler.horizon * sampler.action_dim, nc, seed)
    trained = train_noise_actor(loss, table, directory / NOISE_ACTOR_NAME, cfg=nc, seed=seed, progress=cfg.progress,
                                desc=f"round {r} noise actor")
    actor = loss.actor_network
    evaluation = evaluate_round(cfg, checkpoint, run.tasks, run.out / f"round-{r}" / "eval-noise-actor",
                                planner=lambda policy: NoisePlanner(policy.planner, critic, actor),
                                planner_settings={"critic_sha256": sha256(run.critic(r)),
                                                  "noise_actor_sha256": sha256(directory / NOISE_ACTOR_NAME)})
    return {"train": trained, "eval": evaluation}


def _windows(run: _Run, r: int) -> ReplayBuffer:
    """Batches of the policy's windows from round ``r``'s critic data: the demonstrations and the rollouts of
    rounds ``1 … r``, mixed as the critic's batches are (without history dropout)."""
    cfg, datasets = run.cfg, [run.out / f"round-{i}" / "data" for i in range(1, r + 1)]
    frozen = {path: run.frozen_stages(path) for path in datasets}  # kept by the run for later rounds
    return round_windows(run.train_cfg, run.demos, datasets, run.prepared, 4 * cfg.train.slices,
                         slices=cfg.train.slices, demo_fraction=1.0 - cfg.critic.online_fraction, frozen=frozen)


def _selection(run: _Run, r: int) -> dict:
    """:func:`~aed_rl.modules.selection_statistics` of round ``r``'s weights and critic on
    ``critic.selection_observations`` observations of :func:`_windows` (seeded: the same figures on a rerun)."""
    planner = _best_of_n(run, r, 0.0)(load_policy(run.policy(r)))
    windows, wanted, values = _windows(run, r), run.cfg.critic.selection_observations, []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(run.cfg.rollout.seed * 1000 + r)
        while (seen := sum(len(v) for v in values)) < wanted:
            values.append(planner.candidates(windows.sample().reshape(-1)[: wanted - seen])[1])
    return selection_statistics(planner, torch.cat(values))


def _gather(run: _Run, r: int, path: Path) -> dict:
    """Round ``r``'s rollouts of round ``r-1``'s policy acting on its critic's best of ``N``, written to ``path``
    (a dataset with rewards) -> their statistics."""
    cfg, rc, manifest = run.cfg, run.cfg.rollout, run.demos.manifest
    start = time.perf_counter()
    policy = load_policy(run.policy(r - 1))
    policy.planner = _best_of_n(run, r - 1, cfg.critic.temperature)(policy)
    writer = rollout_writer(path, run.demos, run.tasks, cfg, rewards=True)
    tasks: dict[str, dict] = defaultdict(lambda: defaultdict(float))
    failed = []
    episodes = labelled_rollouts(policy, run.tasks, rc.episodes_per_task, seed=rc.seed * 1000 + r, horizon=0,
                                 max_steps=rc.max_steps, image_size=manifest.image_size,
                                 task_set_seed=rc.task_set_seed, labels=False, workers=rc.workers, envs=rc.envs,
                                 device=cfg.device)
    for episode in tqdm(episodes, total=len(run.tasks) * rc.episodes_per_task, desc=f"round {r} rollouts", unit="ep",
                        disable=not cfg.progress):
        if episode.rollout is None:
            failed.append({"task": episode.task, "episode": episode.episode, "error": episode.error})
            continue
        task = tasks[episode.task]
        task["episodes"] += 1
        task["successes"] += episode.success
        task["env_steps"] += episode.rollout.shape[0]
        task["return"] += float(episode.rollout.get(REWARD_KEY).sum())
        writer.add_episode(episode.rollout, manifest.tasks.index(episode.task))
    if not writer.manifest.episodes:
        raise RuntimeError(f"round {r}: every rollout failed ({failed[:3]}...)")
    writer.close()
    totals = {key: int(sum(t[key] for t in tasks.values())) for key in ("episodes", "successes", "env_steps")}
    return {**totals, "mean_return": sum(t["return"] for t in tasks.values()) / max(totals["episodes"], 1),
            "failed": failed, "seconds": time.perf_counter() - start,
            "tasks": {name: {k: (int(v) if k != "return" else v) for k, v in t.items()} for name, t in tasks.items()}}


def _write_table(out: Path, rows: list[dict]) -> None:
    """``rounds.md`` / ``rounds.json`` (one row per round) and ``rounds.png`` (success against env steps); the
    noise actor's success where the DSRL ablation ran, and the best of N's expected gain, the members' spread
    of it and their agreement where the choice was inspected (:func:`_selection`)."""
    ablation = any("eval_noise_actor" in row for row in rows)
    lines = ["| round | env steps (all rounds) | rollout success | success, N = 1 | success, best of N "
             + ("| success, noise actor " if ablation else "")
             + "| critic Q [min, max] | critic TD error | best of N: expected gain / its spread over members / agreement "
             + "| gather s | critic s | distill s | eval s (N = 1 / best of N) |",
             "|---" * (13 if ablation else 12) + "|"]
    steps = 0
    for row in rows:
        data, critic, trained = row.get("data") or {}, row.get("critic") or {}, row.get("train") or {}
        steps += data.get("env_steps", 0)
        rollout = f"{data['successes']}/{data['episodes']}" if data else ""
        q = f"[{critic['q_min']:.2f}, {critic['q_max']:.2f}]" if "q_min" in critic else "given"
        cells = [str(row["round"]), str(steps), rollout, format_percent(row["eval"]["success"]),
                 format_percent(row["eval_best_of_n"]["success"]),
                 *([format_percent(row["eval_noise_actor"]["eval"]["success"]) if "eval_noise_actor" in row else ""]
                   if ablation else []), q,
                 f"{critic['td_error']:.3f}" if "td_error" in critic else "", _selection_cell(row.get("selection")),
                 f"{data['seconds']:.0f}" if data else "", f"{critic.get('seconds', 0.0):.0f}",
                 f"{trained['seconds']:.0f}" if trained else "",
                 f"{row['eval']['seconds']:.0f} / {row['eval_best_of_n']['seconds']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
        row["env_steps"] = steps
    write_text_atomic(out / "rounds.md", "\n".join(lines) + "\n")
    write_text_atomic(out / "rounds.json", json.dumps({"rounds": rows, "final_rollouts": None}, indent=1))
    _plot(out / "rounds.png", rows)


def _selection_cell(selection: dict | None) -> str:
    if not selection:
        return ""
    return (f"{selection['gain']:.3f} / {selection['gain_spread']:.3f} / "
            f"{100 * selection['member_agreement']:.0f} % (chance {100 / selection['candidates']:.0f} %)")


def _plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axis = plt.subplots(figsize=(5, 3.2))
    steps = [row["env_steps"] for row in rows]
    axis.plot(steps, [100 * row["eval"]["success"] for row in rows], marker="o", label="N = 1")
    axis.plot(steps, [100 * row["eval_best_of_n"]["success"] for row in rows], marker="s", label="best of N")
    if any("eval_noise_actor" in row for row in rows):
        axis.plot([s for s, row in zip(steps, rows) if "eval_noise_actor" in row],
                  [100 * row["eval_noise_actor"]["eval"]["success"] for row in rows if "eval_noise_actor" in row],
                  marker="^", label="noise actor (DSRL)")
    axis.set(xlabel="online env steps", ylabel="evaluation success (%)", title="fine-tuning from reward")
    axis.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
