"""Running an experiment: every planned run through the pipeline, seed by seed (or through a launcher,
:mod:`~aed_rl.experiments.launchers`), then the comparison."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from aed_rl.analysis.comparison import RunOutcome, compare_pairs, compare_variants, write_comparison
from aed_rl.analysis.significance import compare_evaluations, format_p, load_episode_records
from aed_rl.collectors.episode_log import EPISODE_LOG_NAME
from aed_rl.devices import resolve_device
from aed_rl.experiments.launchers import LocalLauncher, SubmititLauncher
from aed_rl.experiments.pipeline import (
    checkpoint_step,
    collect_dataset,
    evaluate_checkpoint,
    finetune_checkpoint,
    train_to_budget,
)
from aed_rl.experiments.planning import PlannedRun, plan_runs
from aed_rl.experiments.spec import ExperimentError, ExperimentSpec
from aed_rl.files import exclusive_directory, write_text_atomic
from aed_rl.logs import LOGGER_NAME, configure_logging
from aed_rl.trainers.overrides import config_to_dict
from aed_rl.trainers.stage_cache import fingerprint

__all__ = ["run_experiment", "report_dir"]

log = logging.getLogger(__name__)


def _write_run_info(run: PlannedRun) -> None:
    """``run.json`` beside the checkpoint: the run's config and dataset, for whoever browses ``runs/``."""
    info = Path(run.cfg.run_dir) / "run.json"
    if not info.exists():
        info.parent.mkdir(parents=True, exist_ok=True)
        info.write_text(json.dumps({"config": config_to_dict(run.cfg), "data": dataclasses.asdict(run.data),
                                    "first_variant": run.variant}, indent=1))


def _execute(run: PlannedRun, out: Path, progress: bool, finetune: Sequence[str]) -> None:
    """Collect (cached), train (skipped / resumed), evaluate (cached), fine-tune (resumed) one run."""
    if (run.eval_dir / "results.json").exists():
        log.info("%s exists: evaluated, reused", run.eval_dir)
    else:
        collect_dataset(run.data, out, progress=progress)
        _write_run_info(run)
        checkpoint = train_to_budget(run.cfg)
        log.info("evaluating (resumable; finished episodes: %s)", run.eval_dir / EPISODE_LOG_NAME)
        summary = evaluate_checkpoint(checkpoint, run.eval, run.eval_dir, progress=progress, device=run.cfg.device)
        log.info("mean success %.1f %% over %d episodes (%.0f s)", 100 * summary["mean_success_rate"],
                 summary["episodes"], summary["seconds"])
    dagger = None  # a more-demonstrations control spends the budget of the DAgger run before it
    for name in finetune:
        directory = run.finetune_dir(name)
        log.info("fine-tuning: %s -> %s (resumable)", name, directory)
        result = finetune_checkpoint(run.checkpoint, name, directory, run.finetune_overrides, budget_from=dagger,
                                     progress=progress)
        if json.loads((directory / "finetune.json").read_text())["method"] == "dagger":
            dagger = directory
        last = result["rounds"][-1]
        log.info("%s: round %d, mean success %.1f %%", name, last["round"], 100 * last["eval"]["success"])


def _exit_behind(err: BaseException) -> SystemExit | None:
    """The ``SystemExit`` that ``err`` was raised while unwinding, if any: submitit exits a preempted job from
    its signal handler, wherever the job is, and cleanup code on the way out may fail in turn. The exit (and
    the requeue it carries) must win over that error."""
    while (err := err.__context__) is not None:
        if isinstance(err, SystemExit):
            return err
    return None


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {' '.join(str(err).split())}"


@dataclass(frozen=True)
class _RunGroup:
    """The runs that share one run directory (they differ in their evaluation or fine-tuning only), one
    :class:`~aed_rl.experiments.launchers.Task` of a launcher: run one after another in its process, each
    run's error returned (its traceback printed to the task's log), its progress notes logged there at
    ``log_level`` (the launching process's)."""

    runs: tuple[PlannedRun, ...]
    out: Path
    finetune: tuple[str, ...]
    log_level: int = logging.INFO

    @property
    def label(self) -> str:
        return f"{'; '.join(f'{r.variant}, seed {r.seed}' for r in self.runs)} -> {self.runs[0].cfg.run_dir}"

    @property
    def name(self) -> str:
        return Path(self.runs[0].cfg.run_dir).name  # the run key

    @property
    def size(self) -> int:
        return len(self.runs)

    def __call__(self, threads: int) -> list[str | None]:
        import torch

        torch.set_num_threads(threads)
        configure_logging(self.log_level)  # a process of its own: the command line's set-up is not there
        errors = []
        for run in self.runs:
            # threads and progress are runtime settings: the run's key and directories stay its own
            run = dataclasses.replace(run, cfg=run.cfg.replace(threads=threads, progress=False),
                                      finetune_overrides=(*run.finetune_overrides, f"threads={threads}"))
            try:
                _execute(run, self.out, False, self.finetune)
                errors.append(None)
            except Exception as err:  # noqa: BLE001 — reported by the parent; the group's other runs go on
                if (exiting := _exit_behind(err)) is not None:
                    raise exiting from None
                traceback.print_exc()
                errors.append(_one_line(err))
        return errors

    def checkpoint(self, threads: int):
        """submitit's hook on a job that is preempted or reaches its time limit: the same task, requeued
        (up to submitit's ``max_num_timeout`` times for time limits). It resumes each run from its own files:
        training from its last checkpoint (at most ``checkpoint_every`` steps are trained again), the
        evaluation from its episode log, fine-tuning from its last round step."""
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, threads)


def _launch(runs: Sequence[PlannedRun], out: Path, spec: ExperimentSpec, launcher: LocalLauncher | SubmititLauncher,
            progress: bool) -> dict[tuple[str, int], str]:
    """Run ``runs`` through ``launcher``: the evaluated ones (without fine-tuning to do) skipped, their
    datasets collected here first, each run directory's runs one task; ``(variant, seed)`` -> the error of
    each run that failed."""
    waiting = []
    for run in runs:
        if not spec.finetune and (run.eval_dir / "results.json").exists():
            log.info("%s exists: evaluated, reused", run.eval_dir)
        else:
            waiting.append(run)
    broken = {}
    for key, data in {run.data.key(): run.data for run in waiting}.items():
        try:
            collect_dataset(data, out, progress=progress)
        except Exception as err:  # noqa: BLE001 — its runs fail, the others go on
            broken[key] = f"collecting its dataset failed: {_one_line(err)}"
    failures, groups = {}, {}
    for run in waiting:
        if run.data.key() in broken:
            failures[(run.variant, run.seed)] = broken[run.data.key()]
        else:
            groups.setdefault(run.cfg.run_dir, []).append(run)
    level = logging.getLogger(LOGGER_NAME).getEffectiveLevel()
    tasks = [_RunGroup(tuple(group), out, tuple(spec.finetune), level) for group in groups.values()]
    for task, errors in zip(tasks, launcher.launch(tasks)):
        failures.update({(r.variant, r.seed): error for r, error in zip(task.runs, errors) if error})
    return failures


def _outcome(run: PlannedRun, error: str | None = None) -> RunOutcome:
    if run.cfg is None:
        return RunOutcome(run.variant, run.seed, "invalid", error=run.error)
    step, seconds = checkpoint_step(run.checkpoint)
    target = run.cfg.optim.steps
    results = run.eval_dir / "results.json"
    evaluation = json.loads(results.read_text()) if results.exists() else None
    status = "failed" if error else "evaluated" if evaluation else "trained" if step >= target \
        else "partial" if step else "not started"
    return RunOutcome(run.variant, run.seed, status, run_dir=run.cfg.run_dir, steps=step, target_steps=target,
                      train_seconds=seconds, evaluation=evaluation, error=error)


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it lies below it."""
    relative = os.path.relpath(path)
    return path if relative.startswith("..") else relative


def _per_variant(runs: Sequence[PlannedRun], describe) -> str:
    """``describe(run)`` of the planned runs: once where every variant has the same, else each with its variants."""
    variants: dict[str, list[str]] = {}
    for run in runs:
        names = variants.setdefault(describe(run), [])
        if run.variant not in names:
            names.append(run.variant)
    if len(variants) == 1:
        return next(iter(variants))
    return "; ".join(f"{text} ({' / '.join(names)})" for text, names in variants.items())


def _settings(spec: ExperimentSpec, runs: Sequence[PlannedRun], overrides: Sequence[str]) -> dict:
    """The experiment's settings as short lines for the report, as the runs have them (variants may set
    their own ``data.`` and ``eval.`` keys)."""
    planned = [r for r in runs if r.cfg is not None]
    steps = sorted({r.cfg.optim.steps for r in planned})
    batches = sorted({r.cfg.optim.batch_size for r in planned})
    return {
        "data": _per_variant(planned, lambda r: (
            f"{', '.join(r.data.tasks)}: {r.data.episodes_per_task} scripted demonstrations attempted per task "
            f"(successful ones kept), {r.data.image_size} px views, collection seed {r.data.seed}")),
        "training": f"`{_shown(spec.config)}`, then {list(spec.overrides)}, the variant's overrides and "
                    f"{list(overrides)}",
        "budget": f"{'/'.join(map(str, steps))} optimiser steps per run at batch {'/'.join(map(str, batches))}"
                  " (wall time per run below)",
        "evaluation": _per_variant(planned, lambda r: (
            f"{r.eval.episodes_per_task} episodes per task on {', '.join(r.eval.tasks)} (unseen variations), "
            f"at most {r.eval.max_steps or 'the env default'} steps, evaluation seed {r.eval.seed}")),
        "seeds": ", ".join(map(str, spec.seeds)),
        "variants": "; ".join(f"{name}: {' '.join(o) or '(base)'}" for name, o in spec.variants.items()),
    }


def report_dir(spec: ExperimentSpec, out: str | Path, overrides: Sequence[str] = ()) -> Path:
    """``OUT/NAME``, or ``OUT/NAME--key=value--...`` with command-line overrides, so that a report at
    another budget (``--steps 4000``) does not overwrite the one at the file's settings."""
    if not overrides:
        return Path(out) / spec.name
    suffix = "--".join(re.sub(r"[^\w.,=+-]", "_", o.strip()) for o in overrides)
    if len(suffix) > 100:  # a file name has at most 255 bytes
        suffix = fingerprint(list(overrides))
    return Path(out) / f"{spec.name}--{suffix}"


def run_experiment(spec: ExperimentSpec, out: str | Path = "runs/experiments", *, only: Sequence[str] = (),
                   seeds: Sequence[int] = (), overrides: Sequence[str] = (), report_only: bool = False,
                   progress: bool = True, launcher: LocalLauncher | SubmititLauncher | None = None,
                   device: str | None = None) -> dict:
    """Train, evaluate and compare every run of ``spec`` that is not done yet; returns the results dict.

    Args:
        spec: the experiment (:func:`load_experiment`).
        out: the root of datasets (``data-*``), runs (``runs/*``) and reports (:func:`report_dir`).

    Keyword Args:
        only: train and evaluate only these variants (the report still covers all of them).
        seeds: train and evaluate only these of ``spec.seeds`` (the report still covers all of them).
        overrides: ``key=value`` overrides of every run, applied last (``optim.steps=500``,
            ``data.episodes_per_task=2``, ``eval.episodes_per_task=2``) but for ``profile=NAME``, applied
            before the variants' own (:func:`~aed_rl.experiments.planning.plan_runs`).
        report_only: run nothing; aggregate what has finished.
        progress: progress bars.
        launcher: ``None`` runs the runs one after another in this process, and the first error stops the
            experiment. A launcher (:mod:`~aed_rl.experiments.launchers`) gets the runs after this process
            has collected their datasets, one task per run directory; a run that fails is reported with
            status ``"failed"`` and its error (``results["variants"][name]["runs"]``, ``results.md``,
            printed), and the other runs go on. The report is assembled here either way, once every run
            has ended, from what the runs left on disk.
        device: where every run trains, evaluates and fine-tunes (``None``: its config's ``device``, ``auto``
            by default); a runtime setting, so the run keys and the report's directory do not change.

    Raises:
        ExperimentError: an unknown variant in ``only``, or a variant to run whose config is invalid.
    """
    out = Path(out)
    unknown = [v for v in only if v not in spec.variants]
    if unknown:
        raise ExperimentError(f"experiment {spec.name!r}: unknown variant(s) {unknown}; "
                              f"variants: {list(spec.variants)}")
    if not set(seeds) <= set(spec.seeds):
        raise ExperimentError(f"experiment {spec.name!r}: seeds {sorted(set(seeds) - set(spec.seeds))} are not "
                              f"among its seeds {list(spec.seeds)}")
    runs = plan_runs(spec, out, overrides=overrides, progress=progress)
    if device is not None:
        runs = [r if r.cfg is None else dataclasses.replace(
            r, cfg=r.cfg.replace(device=device), finetune_overrides=(*r.finetune_overrides, f"device={device}"))
            for r in runs]
    todo = [r for r in runs if (not only or r.variant in only) and (not seeds or r.seed in seeds)]
    failures = {}
    if not report_only:
        invalid = [f"{r.variant} (seed {r.seed}): {r.error}" for r in todo if r.error]
        if invalid:
            raise ExperimentError(f"experiment {spec.name!r}: invalid variant config(s): " + "; ".join(invalid))
        for name in sorted({r.cfg.device for r in todo}):
            resolve_device(name)  # a missing GPU is refused before any dataset is collected
        if launcher is not None:
            failures = _launch(todo, out, spec, launcher, progress)
        else:
            start = time.perf_counter()
            for i, run in enumerate(todo, 1):
                log.info("== [%d/%d] %s: %s, seed %d -> %s (%.0f s so far)", i, len(todo), spec.name, run.variant,
                         run.seed, run.cfg.run_dir, time.perf_counter() - start)
                _execute(run, out, progress, spec.finetune)
    directory = report_dir(spec, out, overrides)
    # another process of this experiment (other variants, beside this one) may finish now too: one at a time,
    # each reads every run's results and writes the report's files, so they are all of one view
    with exclusive_directory(directory, "experiment report", wait=True):
        outcomes = [_outcome(r, failures.get((r.variant, r.seed))) for r in runs]
        variants = compare_variants(outcomes, list(spec.variants))
        for name, v in variants.items():
            v["overrides"] = spec.variants[name]
        results = {"experiment": spec.name, "description": spec.description,
                   "settings": _settings(spec, runs, overrides), "variants": variants}
        if spec.pairs:
            results["pairs"] = compare_pairs(outcomes, spec.pairs)
        if spec.finetune:
            results["finetune"] = _finetune_rows(spec, runs)
        paths = write_comparison(results, directory)
        if spec.finetune:
            paths += (write_text_atomic(directory / "finetune.md", _finetune_markdown(results["finetune"])),)
    for (variant, seed), error in failures.items():
        log.warning("failed: %s, seed %d: %s", variant, seed, error)
    log.info("results: %s", ", ".join(map(str, paths)))
    return results


def _finetune_rows(spec: ExperimentSpec, runs: Sequence[PlannedRun]) -> list[dict]:
    """Per run and fine-tuning: success per round and its last round against round 0 and, for a later
    fine-tuning of the run, against the first one's last round (paired: the rounds share their episodes)."""
    rows = []
    for run in runs:
        if run.cfg is None:
            continue
        finals = {}
        for name in spec.finetune:
            table = run.finetune_dir(name) / "rounds.json"
            if not table.exists():
                continue
            rounds = json.loads(table.read_text())["rounds"]
            evals = [run.finetune_dir(name) / f"round-{r['round']}" / "eval" for r in rounds]
            row = {"variant": run.variant, "seed": run.seed, "finetune": name,
                   "success": [r["eval"]["success"] for r in rounds],
                   "vs_start": dataclasses.asdict(compare_evaluations(load_episode_records(evals[0]),
                                                                      load_episode_records(evals[-1])))}
            if finals:
                first, last = next(iter(finals.items()))
                row["vs"] = {"finetune": first, **dataclasses.asdict(compare_evaluations(
                    load_episode_records(last), load_episode_records(evals[-1])))}
            finals[name] = evals[-1]
            rows.append(row)
    return rows


def _finetune_markdown(rows: Sequence[dict]) -> str:
    def unpaired(c: dict) -> str:  # the two evaluations ran other episodes (their own episodes_per_task)
        return f"not paired (other episodes): {c['successes'][1]}/{c['episodes'][1]} against " \
               f"{c['successes'][0]}/{c['episodes'][0]}, z-test p = {format_p(c['p_unpaired'])}"

    lines = ["# Fine-tuning", "", "| variant | seed | fine-tuning | success by round | last vs round 0 "
             "(paired) | against |", "|---|---|---|---|---|---|"]
    for row in rows:
        start = row["vs_start"]
        against = ""
        if "vs" in row:
            vs = row["vs"]
            against = (f"{row['finetune']} solves {vs['only_b']} episodes {vs['finetune']} does not, "
                       f"{vs['only_a']} the other way; McNemar p = {format_p(vs['p_paired'])}") if vs["paired"] \
                else unpaired(vs)
        from_start = (f"+{start['only_b']} / −{start['only_a']} episodes, p = {format_p(start['p_paired'])}"
                      if start["paired"] else unpaired(start))
        lines.append(f"| {row['variant']} | {row['seed']} | {row['finetune']} | "
                     f"{' → '.join(f'{100 * s:.1f}' for s in row['success'])} % | {from_start} | {against} |")
    return "\n".join(lines) + "\n"
