"""``aed-rl analyze CHECKPOINT``: the paper's AED analyses of a trained checkpoint, as JSON, Markdown and PNGs.

1. retrieval frequency of the dictionary entries per task (App. F.2);
2. cross-task cosine similarity of action embeddings, same vs different skill (App. F.1);
3. the exact window-sampling distributions of the MT interval samplers (App. H.3);
4. direct vs composed transition predictions and Theorem 1's bound (App. G.1);
5. open-loop reliance on the action history, and on the state, the instruction and the frames:
   chunk error with another window's (:mod:`aed_rl.analysis.history_reliance`; not in the paper);
6. what the frozen video VAE keeps: reconstruction error on moving vs static pixels
   (:mod:`aed_rl.analysis.reconstruction`; not in the paper).

An analysis that does not apply to the checkpoint (no dictionary, no
transition predictor, tasks without a skill family) is reported as skipped,
with the reason, and the others still run. Files in ``--out``
(default ``<checkpoint dir>/analysis``): ``analysis.json``, ``analysis.md``,
``retrieval_frequency.png``, ``skill_similarity.png``,
``window_sampling_V{V}.png``, ``composition.png``, ``reconstructions.png``.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from aed_rl.analysis.checkpoint_windows import CheckpointWindows, load_checkpoint_windows
from aed_rl.analysis.composition import composition_analysis, plot_composition, transition_status
from aed_rl.files import write_text_atomic
from aed_rl.analysis.history_reliance import history_reliance, input_reliance
from aed_rl.analysis.reconstruction import episode_middles, plot_reconstructions, reconstruction_errors
from aed_rl.analysis.retrieval import plot_retrieval_heatmap, retrieval_frequency
from aed_rl.analysis.similarity import SOURCES, cross_task_similarity, plot_skill_similarity
from aed_rl.analysis.window_sampling import DEFAULT_SAMPLERS, plot_window_sampling, start_span_marginal
from aed_rl.analysis.window_sampling import window_sampling_table
from aed_rl.keys import IMAGE_KEY
from aed_rl.modules import ActionExperienceDictionary
from aed_rl.objectives import interval_distribution

__all__ = ["run_analyses", "parse_families", "AnalyzeConfig"]

#: The paper's figure uses V = 8 (its four-action intervals).
PAPER_INTERVALS = 8


@dataclass(frozen=True)
class AnalyzeConfig:
    """What ``aed-rl analyze`` runs (:func:`run_analyses`): the keys of an ``aed-rl analyze --config`` file.

    Attributes:
        dataset: the demonstration dataset (empty: the training one).
        out: the results directory (empty: ``analysis/`` beside the checkpoint).
        windows_per_task: windows per task through the model (similarity, composition).
        top_ids: the most shared dictionary ids in the heat map.
        skill_families: ``TASK=FAMILY,...`` for tasks that are not Meta-World names (families: reach, pick,
            push, pull).
        seed: the window choice and the flow-matching noise.
        batch_size: windows per model forward.
        figures: draw the PNGs (false: JSON and Markdown only).
        threads: torch threads (0: torch's default).
    """

    dataset: str = ""
    out: str = ""
    windows_per_task: int = 32
    top_ids: int = 20
    skill_families: str = ""
    seed: int = 0
    batch_size: int = 64
    figures: bool = True
    threads: int = 0

    def __post_init__(self) -> None:
        if self.threads < 0:
            raise ValueError(f"AnalyzeConfig: threads must be >= 0 (0: torch's default), got {self.threads}")


def _draw(figures: Path | None, name: str, plot, *args, **kwargs) -> dict:
    """``plot(*args, figures / name, **kwargs)`` and ``{"figure": name}``; nothing without ``figures``."""
    if figures is None:
        return {}
    plot(*args, figures / name, **kwargs)
    return {"figure": name}


def _retrieval(windows: CheckpointWindows, rows: torch.Tensor, figures: Path | None, top: int) -> dict:
    if not isinstance(windows.model.action_encoder, ActionExperienceDictionary):
        return {"skipped": f"the model has no dictionary (prefix {windows.model.prefix_mode!r}, action_encoding "
                           f"{windows.model.action_encoding!r}): nothing is retrieved"}
    prepared = windows.prepared
    result = retrieval_frequency(prepared.token_ids[rows], prepared.token_mask[rows], windows.task_ids[rows],
                                 windows.tasks, windows.model.action_encoder.num_entries)
    return {**result.summary(top), **_draw(figures, "retrieval_frequency.png", plot_retrieval_heatmap, result, top=top)}


def _similarity(windows: CheckpointWindows, rows: torch.Tensor, figures: Path | None, families,
                batch_size: int) -> dict:
    try:
        results = cross_task_similarity(windows, rows, families=families, batch_size=batch_size)
    except ValueError as err:
        return {"skipped": str(err)}
    if not results:
        return {"skipped": f"the model has no AED prefix (prefix {windows.model.prefix_mode!r})"}
    return {"sources": {name: SOURCES[name] for name in {key.split("/")[0] for key in results}},
            "results": {name: result.summary() for name, result in results.items()},
            **_draw(figures, "skill_similarity.png", plot_skill_similarity, results)}


def _window_sampling(windows: CheckpointWindows, figures: Path | None) -> dict:
    mc = windows.config.model_config()
    report = {"trained_sampler": windows.config.loss_config().interval_sampler, "intervals": {}}
    for V in sorted({PAPER_INTERVALS, mc.intervals}):
        k = mc.interval if V == mc.intervals else 4  # the paper's four actions per interval
        closed_form = start_span_marginal(V) == interval_distribution(DEFAULT_SAMPLERS["start_span"], V)[1]
        report["intervals"][str(V)] = {
            "samplers": window_sampling_table(DEFAULT_SAMPLERS, V),
            "start_span_matches_eq_app_window_marginal": closed_form,
            **_draw(figures, f"window_sampling_V{V}.png", plot_window_sampling, DEFAULT_SAMPLERS, V,
                    actions_per_interval=k)}
    return report


def _composition(windows: CheckpointWindows, rows: torch.Tensor, figures: Path | None, seed: int,
                 batch_size: int) -> dict:
    reason = transition_status(windows)
    if reason is not None:
        return {"skipped": reason}
    errors = composition_analysis(windows, rows, seed=seed, batch_size=batch_size)
    return {**errors.summary(), "loss_type": windows.config.loss.transition_loss,
            **_draw(figures, "composition.png", plot_composition, errors)}


def _reconstruction(windows: CheckpointWindows, figures: Path | None, seed: int) -> dict:
    frames = windows.dataset.steps.get(IMAGE_KEY)
    errors = reconstruction_errors(windows.prepared.vae, frames, windows.task_ids, seed=seed)
    shown = episode_middles(windows.dataset.manifest.episodes)
    return {**errors.summary(), **_draw(figures, "reconstructions.png", plot_reconstructions,
                                        {"VAE": windows.prepared.vae}, frames[shown])}


def run_analyses(checkpoint: str | os.PathLike, *, dataset: str | os.PathLike | None = None,
                 out: str | os.PathLike | None = None, windows_per_task: int = 32, top_ids: int = 20,
                 families: dict[str, str] | None = None, seed: int = 0, batch_size: int = 64,
                 figures: bool = True) -> dict:
    """Run the six analyses on ``checkpoint`` and write ``analysis.json``, ``analysis.md`` and the PNGs to ``out``.

    Retrieval frequency counts every full-history window of the dataset; the model-based analyses
    (similarity, composition, history reliance) use ``windows_per_task`` of them per task, drawn with ``seed``.
    Returns the report (the JSON's content).

    Raises:
        ValueError: an argument out of range, ``out`` naming a file, or what
            :func:`~aed_rl.analysis.checkpoint_windows.load_checkpoint_windows` raises.
    """
    for name, value in (("windows_per_task", windows_per_task), ("top_ids", top_ids), ("batch_size", batch_size)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"run_analyses: {name} must be a positive int, got {value!r}")
    out = Path(out) if out is not None else Path(checkpoint).parent / "analysis"
    if out.exists() and not out.is_dir():
        raise ValueError(f"run_analyses: out {out} is a file; expected a directory")
    windows = load_checkpoint_windows(checkpoint, dataset)
    out.mkdir(parents=True, exist_ok=True)
    every = windows.full_history_rows()
    sample = windows.select_rows(windows_per_task, seed=seed)
    drawn = out if figures else None
    mc = windows.config.model_config()
    report = {
        "checkpoint": {"path": str(windows.path), "step": windows.step, "preset": windows.config.preset,
                       "ablation": windows.config.ablation, "prefix": windows.model.prefix_mode,
                       "action_encoding": windows.model.action_encoding, "intervals": mc.intervals,
                       "history": mc.history, "trained_with_mt": windows.trained_with_mt},
        "dataset": {"path": str(windows.dataset.path), "tasks": windows.tasks, "steps": len(windows.dataset),
                    "full_history_windows": len(every), "model_windows": len(sample), "seed": seed},
        "retrieval": _retrieval(windows, every, drawn, top_ids),
        "similarity": _similarity(windows, sample, drawn, families, batch_size),
        "window_sampling": _window_sampling(windows, drawn),
        "composition": _composition(windows, sample, drawn, seed, batch_size),
        "history_reliance": history_reliance(windows, sample, seed=seed, batch_size=batch_size),
        "input_reliance": input_reliance(windows, sample, seed=seed, batch_size=batch_size),
        "reconstruction": _reconstruction(windows, drawn, seed),
    }
    report["files"] = ["analysis.json", "analysis.md", *_figures(report)]
    report["out"] = str(out)
    report = _json_ready(report)
    write_text_atomic(out / "analysis.json", json.dumps(report, indent=2, allow_nan=False))
    write_text_atomic(out / "analysis.md", render_markdown(report))
    return report


def _figures(value) -> list[str]:
    """Every ``"figure"`` entry of the report's sections, in order."""
    if not isinstance(value, dict):
        return []
    own = [value["figure"]] if "figure" in value else []
    return own + [name for item in value.values() for name in _figures(item)]


def _json_ready(value):
    """``value`` with every NaN/inf float replaced by ``None`` (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {key: _json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _number(value, digits: int = 4) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _image(section: dict, alt: str) -> list[str]:
    return [f"![{alt}]({section['figure']})", ""] if "figure" in section else []


def _skipped(section: dict) -> list[str]:
    return [f"*Skipped:* {section['skipped']}", ""]


def _retrieval_md(section: dict) -> list[str]:
    if "skipped" in section:
        return _skipped(section)
    lines = [f"{section['statistic']}. Ids used: {section['ids_used']}, by every task: "
             f"{section['ids_used_by_every_task']}.", "", *_image(section, "retrieval frequency"),
             "| task | windows | retrievals | distinct ids | top ids (coverage %) |", "|---|---|---|---|---|"]
    for task, row in section["tasks"].items():
        top = ", ".join(f"{k}: {v:.0f}" for k, v in list(row["top_ids"].items())[:8])
        lines.append(f"| {task} | {row['windows']} | {row['retrievals']} | {row['distinct_ids']} | {top} |")
    return lines + [""]


def _similarity_md(section: dict) -> list[str]:
    if "skipped" in section:
        return _skipped(section)
    lines = ["Sources: " + "; ".join(f"`{k}` = {v}" for k, v in sorted(section["sources"].items())) + ".", "",
             *_image(section, "skill similarity"),
             "| source/unit | samples | same skill | different skills | gap |", "|---|---|---|---|---|"]
    for name, row in section["results"].items():
        lines.append(f"| {name} | {row['samples']} | {_number(row['same_skill_mean'])} | "
                     f"{_number(row['different_skill_mean'])} | {_number(row['gap'])} |")
    lines += ["", "Per skill (medians over cross-task pairs, the paper's violins):", "",
              "| source/unit | skill | same | different | gap | task pairs |", "|---|---|---|---|---|---|"]
    for name, row in section["results"].items():
        for skill, stats in row["per_skill"].items():
            lines.append(f"| {name} | {skill} | {_number(stats['same_median'])} | "
                         f"{_number(stats['different_median'])} | {_number(stats['gap'])} | {stats['task_pairs']} |")
    return lines + [""]


def _window_sampling_md(section: dict) -> list[str]:
    lines = [f"Exact distributions (the checkpoint trained with `{section['trained_sampler']}`).", ""]
    for V, block in section["intervals"].items():
        samplers = block["samplers"]
        lines += [f"V = {V} (Start->Span matches Eq. 13: "
                  f"{block['start_span_matches_eq_app_window_marginal']}):", "",
                  *_image(block, f"window sampling V={V}"),
                  "| Delta | " + " | ".join(samplers) + " |", "|---" * (len(samplers) + 1) + "|"]
        for d in range(1, int(V)):
            lines.append(f"| {d} | " + " | ".join(f"{100 * table['marginal'].get(str(d), 0):.2f} %"
                                                   for table in samplers.values()) + " |")
        lines.append("")
    return lines


def _composition_md(section: dict) -> list[str]:
    if "skipped" in section:
        return _skipped(section)
    mean, bound = section["mean"], section["theorem1"]
    lines = [f"{section['windows']} windows, {section['triples']} triples a<b<c; errors are "
             f"{section['normalisation']} (MT loss type `{section['loss_type']}`).", "",
             *_image(section, "composition"),
             "| span c-a | direct vs composed | direct vs truth | composed vs truth | no change |",
             "|---|---|---|---|---|",
             f"| all | {_number(mean['composition'])} | {_number(mean['direct'])} | {_number(mean['composed'])} | "
             f"{_number(mean['truth'])} |"]
    for span, row in section["by_span"].items():
        lines.append(f"| {span} | {_number(row['composition'])} | {_number(row['direct'])} | "
                     f"{_number(row['composed'])} | {_number(row['truth'])} |")
    lines += ["", f"Theorem 1 on {bound['windows']} full windows: max composition error / weighted MT loss = "
              f"{_number(bound['max_composition_over_weighted_loss_mean'], 2)} on average (bound "
              f"{bound['constant']}); largest pointwise ratio to kappa l_bar "
              f"{_number(bound['max_pointwise_ratio'], 3)} (<= 1: {bound['holds']}).", ""]
    return lines


def render_markdown(report: dict) -> str:
    """The report as Markdown (tables and the figures' links)."""
    ckpt, data = report["checkpoint"], report["dataset"]
    lines = [f"# AED analyses of `{ckpt['path']}` (step {ckpt['step']})", "",
             f"Preset `{ckpt['preset']}`, ablation `{ckpt['ablation']}`, prefix `{ckpt['prefix']}`, "
             f"V = {ckpt['intervals']}, H_h = {ckpt['history']}, MT trained: {ckpt['trained_with_mt']}. "
             f"Dataset `{data['path']}`: {len(data['tasks'])} tasks, {data['steps']} steps, "
             f"{data['full_history_windows']} full-history windows ({data['model_windows']} through the model, "
             f"seed {data['seed']}).", "",
             "## 1. Retrieval frequency of dictionary entries (App. F.2)", "", *_retrieval_md(report["retrieval"]),
             "## 2. Cross-task similarity of action embeddings (App. F.1)", "",
             *_similarity_md(report["similarity"]),
             "## 3. Window-sampling distributions (App. H.3)", "", *_window_sampling_md(report["window_sampling"]),
             "## 4. Direct vs composed transition predictions (App. G.1)", "",
             *_composition_md(report["composition"]),
             "## 5. Reliance on the action history and the other inputs (open loop)", "",
             *_history_reliance_md(report["history_reliance"]), *_input_reliance_md(report["input_reliance"]),
             "## 6. What the frozen VAE keeps", "", *_reconstruction_md(report["reconstruction"])]
    return "\n".join(lines)


def _history_reliance_md(section: dict) -> list[str]:
    lines = [f"Chunk MSE against the demonstration ({section['windows']} windows, K = {section['euler_steps']}, "
             "fixed noise) with each window's own action history and with another window's (a model without "
             "an action prefix gives the same error in every row).", "",
             "| history | MSE | / own |", "|---|---|---|"]
    for name, value in section["mse"].items():
        lines.append(f"| {name} | {_number(value)} | {_number(section['ratio'][name], 2)} |")
    return lines + [""]


def _input_reliance_md(section: dict) -> list[str]:
    lines = ["The same windows and noise with one other input taken from another window (chunk MSE / own; "
             "near 1: the model ignores that input).", "",
             "| input | another window of the same task | of another task |", "|---|---|---|"]
    for name, row in section["ratio"].items():
        lines.append(f"| {name} | {_number(row['same_task'], 2)} | {_number(row['other_task'], 2)} |")
    return lines + [""]


def _reconstruction_md(section: dict) -> list[str]:
    return [f"Reconstruction MSE ([-1, 1] pixels) of {section['frames']} training frames through the frozen VAE "
            f"(R = {section['latent_tokens']} tokens per frame): {_number(section['all'])} over all pixels, "
            f"{_number(section['moving'])} over the moving ones (far from their task's median frame: the arm "
            f"and the objects, {100 * section['moving_fraction']:.1f} % of the pixels), "
            f"{_number(section['static'])} over the static ones.", "", *_image(section, "reconstructions")]


def parse_families(text: str | None) -> dict[str, str] | None:
    """``"task-0=push,task-1=pick"`` -> ``{"task-0": "push", "task-1": "pick"}``.

    Examples:
        >>> parse_families("task-0=push, task-1=pick")
        {'task-0': 'push', 'task-1': 'pick'}
    """
    if not text:
        return None
    families = {}
    for item in text.split(","):
        task, sep, family = item.strip().partition("=")
        if not sep or not task or not family:
            raise ValueError(f"--skill-families: {item.strip()!r} must look like TASK=FAMILY")
        families[task] = family
    return families
