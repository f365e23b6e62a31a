"""Online fine-tuning in rounds: gather data with the current policy, train on it, evaluate; resumable.

:func:`finetune` reads top to bottom. Round 0 evaluates the starting checkpoint. Round ``r``:

1. **gather** (``round-r/data``): ``method="dagger"`` rolls round ``r-1``'s policy out through the
   :class:`~aed_rl.collectors.ExpertGate` (``gate``), the scripted expert labelling every replanning step
   (:func:`~aed_rl.collectors.labelled_rollouts.labelled_rollouts`), and writes every episode, solved or
   not, as a labelled dataset; ``method="demos"`` (the control) collects fresh expert demonstrations
   instead, as many expert env steps as the DAgger run ``budget_from`` spent in its round ``r``;
2. **train** (``round-r/train``): from round ``r-1``'s weights, a fresh optimiser, ``train.steps`` steps on
   the demonstrations mixed with all the extra data of rounds ``1..r``
   (:func:`~aed_rl.finetuning.extra_data.mixed_buffer`);
3. **evaluate** (``round-r/eval``): the fixed evaluation episodes, paired with every other round's.

Every product is written complete or not at all: a dataset becomes visible by renaming its finished
directory, a round's ``round.json`` is written last, training and evaluation resume from their own files.
A killed run rerun with the same command continues where it stopped; other settings are refused.
The run's table (``rounds.md``, ``rounds.json``) and plot (``rounds.png``) are rewritten after every round.
``method="critic"`` (from reward alone) runs its own rounds: :mod:`~aed_rl.finetuning.critic_rounds`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import defaultdict
from pathlib import Path

import torch
from tqdm.auto import tqdm

from aed_rl.analysis.significance import format_percent
from aed_rl.collectors import collect_demonstrations
from aed_rl.collectors.labelled_rollouts import LabelledEpisode, labelled_rollouts
from aed_rl.data import DemonstrationDataset
from aed_rl.files import exclusive_directory, write_text_atomic
from aed_rl.finetuning.config import FinetuneConfig
from aed_rl.finetuning.critic_rounds import critic_rounds
from aed_rl.finetuning.round_steps import (
    GATHER_NAME,
    ROUND_NAME,
    FinetuneRefused,
    check_settings,
    checked_start,
    evaluate_round,
    finished,
    gather_into,
    rollout_writer,
    train_round,
    write_round,
)
from aed_rl.keys import (
    DISAGREEMENT_KEY,
    EXPERT_ACTED_KEY,
    EXPERT_CHUNK_VALID_KEY,
    EXPERT_LABEL_SECONDS_KEY,
    EXPERT_LABEL_STEPS_KEY,
)
from aed_rl.trainers import CHECKPOINT_NAME, load_policy

__all__ = ["finetune", "FinetuneRefused", "ROUND_NAME"]

#: Episode segments the disagreement is reported over (thirds of each episode's steps).
PHASES = ("early", "middle", "late")


def _phase_means(values: torch.Tensor) -> dict[str, float]:
    """Mean of ``values [T]`` (NaN = undefined) over each third of the episode."""
    bounds = [0, *(round(len(values) * (i + 1) / len(PHASES)) for i in range(len(PHASES)))]
    return {phase: float(values[a:b].nanmean()) if b > a else math.nan
            for phase, a, b in zip(PHASES, bounds, bounds[1:])}


def _gather_dagger(cfg: FinetuneConfig, round_index: int, policy_path: Path, demos: DemonstrationDataset,
                   tasks: list[str], horizon: int, path: Path | None) -> dict:
    """Round ``round_index``'s labelled rollouts of the policy at ``policy_path``, written to ``path`` (a new
    labelled dataset; ``None``: measured only) -> their statistics."""
    start = time.perf_counter()
    policy = load_policy(policy_path)
    rc, manifest = cfg.rollout, demos.manifest
    writer = None if path is None else rollout_writer(path, demos, tasks, cfg, label_horizon=horizon)
    per_task: dict[str, dict] = defaultdict(lambda: defaultdict(int))
    phases: dict[str, list] = defaultdict(list)
    failed = []
    episodes = labelled_rollouts(policy, tasks, rc.episodes_per_task, seed=rc.seed * 1000 + round_index,
                                 horizon=horizon, max_steps=rc.max_steps, image_size=manifest.image_size,
                                 task_set_seed=rc.task_set_seed, gate=cfg.gate.settings(round_index),
                                 workers=rc.workers, envs=rc.envs, device=cfg.device)
    for episode in tqdm(episodes, total=len(tasks) * rc.episodes_per_task, desc=f"round {round_index} rollouts",
                        unit="ep", disable=not cfg.progress):
        if episode.rollout is None:
            failed.append({"task": episode.task, "episode": episode.episode, "error": episode.error})
            continue
        _count(per_task[episode.task], phases[episode.task], episode)
        if writer is not None:
            writer.add_episode(episode.rollout, manifest.tasks.index(episode.task))
    if writer is not None:
        if not writer.manifest.episodes:
            raise RuntimeError(f"round {round_index}: every rollout failed ({failed[:3]}...)")
        writer.close()
    return _stats(per_task, phases, failed, time.perf_counter() - start)


def _count(task: dict, phases: list, episode: LabelledEpisode) -> None:
    rollout = episode.rollout
    acted = rollout.get(EXPERT_ACTED_KEY)
    task["episodes"] += 1
    task["successes"] += episode.success
    task["learner_steps"] += int((~acted).sum())
    task["expert_steps"] += int(acted.sum())
    task["label_steps"] += int(rollout.get(EXPERT_LABEL_STEPS_KEY).sum())
    task["label_seconds"] += float(rollout.get(EXPERT_LABEL_SECONDS_KEY).sum())
    task["rollout_seconds"] += episode.seconds
    task["labels"] += int(rollout.get(EXPERT_CHUNK_VALID_KEY)[:, 0].sum())
    disagreement = rollout.get(DISAGREEMENT_KEY)
    task["disagreement_sum"] += float(disagreement.nansum())
    task["disagreement_steps"] += int((~disagreement.isnan()).sum())
    phases.append(_phase_means(disagreement))


def _stats(per_task: dict, phases: dict, failed: list, seconds: float) -> dict:
    """Per task and in all: episodes, successes, steps (learner, expert-executed, label physics), labels,
    disagreement (mean over executed steps, and per :data:`PHASES`), seconds (wall; ``rollout_seconds``: the
    workers' summed, of which ``label_seconds`` labelling: ``label_fraction``)."""
    tasks = {}
    for name, t in per_task.items():
        t = dict(t)
        t["disagreement"] = t.pop("disagreement_sum") / max(t.pop("disagreement_steps"), 1)
        t["disagreement_by_phase"] = {p: float(torch.tensor([e[p] for e in phases[name]]).nanmean())
                                      for p in PHASES}
        tasks[name] = t
    totals = {key: sum(t[key] for t in tasks.values())
              for key in ("episodes", "successes", "learner_steps", "expert_steps", "label_steps", "label_seconds",
                          "rollout_seconds", "labels")}
    steps = totals["learner_steps"] + totals["expert_steps"]
    return {**totals, "env_steps": steps, "expert_env_steps": totals["expert_steps"] + totals["label_steps"],
            "disagreement": sum(t["disagreement"] for t in tasks.values()) / max(len(tasks), 1),
            "failed": failed, "seconds": seconds,
            "label_fraction": totals["label_seconds"] / max(totals["rollout_seconds"], 1e-9), "tasks": tasks}


def _gather_demos(cfg: FinetuneConfig, round_index: int, demos: DemonstrationDataset, path: Path) -> dict:
    """Round ``round_index``'s fresh expert demonstrations, the DAgger run ``budget_from``'s expert env
    steps of its round spread evenly over the tasks -> their statistics."""
    budget_file = Path(cfg.budget_from) / f"round-{round_index}" / ROUND_NAME
    if not budget_file.is_file():
        raise FinetuneRefused(f"{budget_file} not found: run the DAgger fine-tuning {cfg.budget_from} first "
                              f"(its round {round_index} sets this round's expert budget)")
    budget = json.loads(budget_file.read_text())["data"]["expert_env_steps"]
    manifest = demos.manifest
    mean_length = demos.manifest.num_steps / max(len(manifest.episodes), 1)
    episodes = max(1, math.ceil(budget / (len(manifest.tasks) * mean_length)))
    start = time.perf_counter()
    report = collect_demonstrations(list(manifest.tasks), episodes, path, image_size=manifest.image_size,
                                    seed=10_000 + cfg.rollout.seed * 1000 + round_index,
                                    workers=cfg.rollout.workers, progress=cfg.progress)
    return {"episodes": sum(report.attempted.values()), "successes": sum(report.succeeded.values()),
            "learner_steps": 0, "expert_steps": report.env_steps, "expert_env_steps": report.env_steps,
            "budget": budget, "env_steps": report.env_steps, "seconds": time.perf_counter() - start, "failed": []}


def finetune(cfg: FinetuneConfig) -> dict:
    """Run (or resume) ``cfg``'s rounds; returns ``{"rounds": [row, ...], "out_dir": ...}``.

    Raises:
        FinetuneRefused: before any rollout, when the checkpoint lacks what the method needs (its config,
            deployment entries, a dataset that loads), a task has no scripted expert or (DAgger) an env that
            cannot save its state, or ``out_dir`` holds a run with other settings.
        DirectoryBusy: another fine-tuning run holds ``out_dir``.
    """
    train_cfg, demos, tasks = checked_start(cfg)
    torch.set_num_threads(cfg.threads)
    start = Path(cfg.checkpoint)
    out = Path(cfg.out_dir) if cfg.out_dir else start.parent / f"finetune-{cfg.method}"
    if cfg.method == "critic":
        return critic_rounds(cfg, train_cfg, demos, tasks, out)
    horizon = cfg.label_horizon or train_cfg.model_config().horizon
    with exclusive_directory(out, "aed-rl finetune"):
        check_settings(out, cfg)
        rows = [finished(out / "round-0") or write_round(out / "round-0", {
            "round": 0, "eval": evaluate_round(cfg, start, tasks, out / "round-0" / "eval")})]
        for r in range(1, cfg.rounds + 1):
            directory = out / f"round-{r}"
            if (row := finished(directory)) is None:
                before = start if r == 1 else out / f"round-{r - 1}" / "train" / CHECKPOINT_NAME
                data = directory / "data"
                if not data.exists():
                    gather_into(data, lambda work: (_gather_dagger(cfg, r, before, demos, tasks, horizon, work)
                                                    if cfg.method == "dagger" else _gather_demos(cfg, r, demos, work)))
                stats = json.loads((data / GATHER_NAME).read_text())
                trained = train_round(cfg, train_cfg, demos, [out / f"round-{i}" / "data" for i in range(1, r + 1)],
                                       before, directory / "train")
                row = write_round(directory, {"round": r, "data": stats, "train": trained,
                                               "eval": evaluate_round(cfg, directory / "train" / CHECKPOINT_NAME, tasks,
                                                                 directory / "eval")})
            rows.append(row)
            _write_table(out, rows)
        final = None
        if cfg.final_rollouts and cfg.method == "dagger":
            path = out / "final-rollouts.json"  # of the last round's policy: redone when the run grew
            if not path.exists() or json.loads(path.read_text()).get("after_round") != cfg.rounds:
                last = out / f"round-{cfg.rounds}" / "train" / CHECKPOINT_NAME
                stats = _gather_dagger(dataclasses.replace(cfg, gate=dataclasses.replace(cfg.gate, mode="learner")),
                                       cfg.rounds + 1, last, demos, tasks, horizon, None)
                write_text_atomic(path, json.dumps({**stats, "after_round": cfg.rounds}, indent=1))
            final = json.loads(path.read_text())
        _write_table(out, rows, final)
    return {"rounds": rows, "final_rollouts": final, "out_dir": str(out)}


def _write_table(out: Path, rows: list[dict], final: dict | None = None) -> None:
    """``rounds.md`` / ``rounds.json`` (one row per round) and ``rounds.png`` (success and disagreement)."""
    lines = ["| round | success | disagreement of the rolled-out policy | labels | env steps (learner / expert) "
             "| expert label physics steps | gather s (labelling share) | train s | eval s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        data, trained = row.get("data", {}), row.get("train", {})
        cells = [str(row["round"]), format_percent(row["eval"]["success"])]
        if data:
            cells += [f"{data['disagreement']:.3f}" if "disagreement" in data else "", str(data.get("labels", "")),
                      f"{data.get('learner_steps', 0)} / {data.get('expert_steps', data['expert_env_steps'])}",
                      str(data.get("label_steps", "")),
                      f"{data['seconds']:.0f}" + (f" ({100 * data['label_fraction']:.0f} %)"
                                                   if "label_fraction" in data else ""),
                      f"{trained.get('seconds', 0.0):.0f}", f"{row['eval']['seconds']:.0f}"]
        else:
            cells += ["", "", "", "", "", "", f"{row['eval']['seconds']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if final is not None:
        lines.append(f"\nFinal policy, rolled out once more (labelled, not trained on): disagreement "
                     f"{final['disagreement']:.3f}, success {final['successes']}/{final['episodes']}.")
    write_text_atomic(out / "rounds.md", "\n".join(lines) + "\n")
    write_text_atomic(out / "rounds.json", json.dumps({"rounds": rows, "final_rollouts": final}, indent=1))
    _plot(out / "rounds.png", rows, final)


def _plot(path: Path, rows: list[dict], final: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2))
    left.plot([r["round"] for r in rows], [100 * r["eval"]["success"] for r in rows], marker="o")
    for axis in (left, right):
        axis.set_xticks([r["round"] for r in rows])
    left.set(xlabel="round", ylabel="evaluation success (%)", title="success")
    measured = [(r["round"] - 1, r["data"]["disagreement"]) for r in rows if "disagreement" in r.get("data", {})]
    if final is not None:
        measured.append((len(rows) - 1, final["disagreement"]))
    if measured:
        right.plot(*zip(*measured), marker="o", color="tab:red")
    right.set(xlabel="policy after round", ylabel="mean ||a_learner - a_expert||", title="disagreement")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
