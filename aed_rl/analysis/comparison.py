"""Variants of an experiment side by side: success pooled over seeds, a Markdown report and a bar chart.

An experiment trains each variant with a few seeds and evaluates every run on
the same episodes. Per variant, the mean success is the mean over seeds of
each seed's mean over tasks, and its 95 % Wilson interval pools every
episode of every seed (``successes / episodes`` in all). The pooled interval
counts episodes, not seeds: it says how well the episodes pin the rate down
and leaves out the spread between training seeds, which the per-seed means
show beside it. Every variant is also tested against the first one that has
been evaluated, on the seeds both have evaluated (:mod:`aed_rl.analysis.significance`): the
z-test, and the exact McNemar test where the two ran the same episodes; and there, the difference of
the means with an interval that resamples the seeds as well as the episodes
(:mod:`aed_rl.analysis.bootstrap`), which the other two leave out; with two seeds or more, the t interval of
the per-seed differences, seed s against seed s (:mod:`aed_rl.analysis.seed_pairs`). The same tests run on
any other pairs of variants an experiment names (:func:`compare_pairs`).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from aed_rl.analysis.bootstrap import seed_bootstrap
from aed_rl.analysis.seed_pairs import seed_pairs
from aed_rl.analysis.significance import compare_runs, format_p, format_percent, format_points
from aed_rl.collectors.success import TaskResult, summarize

__all__ = ["RunOutcome", "pool_evaluations", "compare_variants", "compare_pairs", "write_comparison"]

#: How far a run got: trained and evaluated, trained only, checkpointed part-way, untouched, unbuildable, or
#: failed in this sitting (an experiment's launcher reports the error; the others go on).
STATUSES = ("evaluated", "trained", "partial", "not started", "invalid", "failed")


@dataclass
class RunOutcome:
    """One ``(variant, seed)`` run of an experiment, as far as it got.

    Attributes:
        variant / seed: which run.
        status: one of :data:`STATUSES`.
        run_dir: its directory.
        steps / target_steps: optimiser steps in its checkpoint, and its budget.
        train_seconds: seconds of the training loop over every sitting (``None``: unknown).
        evaluation: :func:`~aed_rl.collectors.evaluate`'s summary, once evaluated.
        error: why the run's configuration is invalid, or why it failed.
    """

    variant: str
    seed: int
    status: str
    run_dir: str = ""
    steps: int = 0
    target_steps: int = 0
    train_seconds: float | None = None
    evaluation: Mapping | None = None
    error: str | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"RunOutcome: status={self.status!r}; expected one of {STATUSES}")

    def row(self) -> dict:
        """A JSON-ready summary (the evaluation reduced to its totals)."""
        ev = self.evaluation
        return dict(variant=self.variant, seed=self.seed, status=self.status, run_dir=self.run_dir, steps=self.steps,
                    target_steps=self.target_steps, train_seconds=self.train_seconds, error=self.error,
                    mean_success_rate=ev["mean_success_rate"] if ev else None,
                    episodes=ev["episodes"] if ev else None, eval_seconds=ev.get("seconds") if ev else None)


def pool_evaluations(summaries: Sequence[Mapping]) -> dict:
    """Evaluation summaries of one variant's seeds -> mean over seeds, pooled Wilson interval, per-task pooled.

    Args:
        summaries: one :func:`~aed_rl.analysis.summarize`-shaped dict per seed (``tasks`` with
            ``successes`` / ``episodes``, and ``mean_success_rate``).

    Returns:
        ``mean_success_rate`` (mean over seeds; ``None`` without summaries), ``per_seed``, ``ci95``
        (Wilson over all pooled episodes), ``successes``, ``episodes``, ``seeds`` and ``tasks``
        (per task, pooled over seeds: ``success_rate``, ``ci95``, ``successes``, ``episodes``).

    Examples:
        >>> a = summarize([TaskResult("reach", 3, 4), TaskResult("push", 1, 4)])
        >>> b = summarize([TaskResult("reach", 4, 4), TaskResult("push", 2, 4)])
        >>> pooled = pool_evaluations([a, b])
        >>> pooled["mean_success_rate"], pooled["successes"], pooled["episodes"], pooled["tasks"]["reach"]["successes"]
        (0.625, 10, 16, 7)
    """
    counts: dict[str, list[int]] = {}
    for summary in summaries:
        for task, row in summary["tasks"].items():
            count = counts.setdefault(task, [0, 0])
            count[0] += row["successes"]
            count[1] += row["episodes"]
    pooled = summarize([TaskResult(task, successes, episodes) for task, (successes, episodes) in counts.items()])
    per_seed = [float(s["mean_success_rate"]) for s in summaries]
    tasks = {task: {k: row[k] for k in ("success_rate", "ci95", "successes", "episodes")}
             for task, row in pooled["tasks"].items()}
    return {"mean_success_rate": sum(per_seed) / len(per_seed) if per_seed else None, "per_seed": per_seed,
            "ci95": pooled["pooled_ci95"] if per_seed else None, "successes": sum(c[0] for c in counts.values()),
            "episodes": pooled["episodes"], "seeds": len(per_seed), "tasks": tasks}


def _against(runs: Sequence[RunOutcome], reference: Sequence[RunOutcome], name: str) -> dict | None:
    """``runs`` against ``reference`` (variant ``name``) on the seeds both have evaluated, seed s pairing
    with seed s."""
    def by_seed(outcomes):
        return {o.seed: o.evaluation["records"] for o in outcomes if o.evaluation and o.evaluation.get("records")}

    own, ref = by_seed(runs), by_seed(reference)
    seeds = sorted(own.keys() & ref.keys())
    if not seeds:
        return None
    runs, reference_runs = [own[s] for s in seeds], [ref[s] for s in seeds]
    c = compare_runs(runs, reference_runs)
    bootstrap = None
    if c.paired:
        try:
            b = seed_bootstrap(runs, reference_runs)
            bootstrap = {"difference": b.difference, "ci95": list(b.ci95), "draws": b.draws}
        except ValueError:  # the seeds evaluated other episodes from one another: no joint episode draw
            pass
    pairs = None
    if len(seeds) >= 2:
        try:
            sp = seed_pairs(runs, reference_runs)
            pairs = {"differences": list(sp.differences), "difference": sp.difference, "ci95": list(sp.ci95),
                     "p": None if math.isnan(sp.p) else sp.p}  # None: every seed differs by the same
        except ValueError:  # a seed's two runs ran other tasks: their rates do not pair
            pass
    return {"reference": name, "seeds": seeds, "successes": list(c.successes), "episodes": list(c.episodes), "z": c.z,
            "p_unpaired": c.p_unpaired, "paired": c.paired, "only_variant": c.only_a, "only_reference": c.only_b,
            "p_paired": c.p_paired, "bootstrap": bootstrap,
            "seed_pairs": pairs}


def compare_variants(outcomes: Sequence[RunOutcome], variants: Sequence[str]) -> dict:
    """Per variant (in ``variants``' order): :func:`pool_evaluations` of its evaluated runs, every run's row
    and, after the reference (the first variant with an evaluated run), ``vs_reference``: the tests
    against it (``None`` without a seed that both have evaluated)."""
    out = {}
    first = next((i for i, v in enumerate(variants) if any(o.variant == v and o.evaluation for o in outcomes)), None)
    reference = variants[first] if first is not None else None
    reference_runs = [o for o in outcomes if o.variant == reference]
    for i, variant in enumerate(variants):
        runs = [o for o in outcomes if o.variant == variant]
        out[variant] = pool_evaluations([o.evaluation for o in runs if o.evaluation is not None])
        out[variant]["runs"] = [o.row() for o in runs]
        if first is not None and i > first:
            out[variant]["vs_reference"] = _against(runs, reference_runs, reference)
    return out


def compare_pairs(outcomes: Sequence[RunOutcome], pairs: Sequence[tuple[str, str]]) -> list[dict]:
    """Per ``(a, b)`` of ``pairs``: variant a's runs tested against b's, as ``vs_reference`` tests a variant
    against the first: ``{"variant": a, "reference": b, ...}``, the names alone where no seed of both is
    evaluated."""
    def runs(variant):
        return [o for o in outcomes if o.variant == variant]

    return [{"variant": a, **(_against(runs(a), runs(b), b) or {"reference": b})} for a, b in pairs]


def _percent(rate: float | None, digits: int = 1) -> str:
    return "-" if rate is None else format_percent(rate, digits)


def _interval(ci: Sequence[float] | None) -> str:
    return "-" if ci is None else f"{100 * ci[0]:.0f}–{100 * ci[1]:.0f} %"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _markdown(results: Mapping) -> str:
    variants = results["variants"]
    lines = [f"# Experiment `{results['experiment']}`", ""]
    if results.get("description"):
        lines += [results["description"], ""]
    if results.get("settings"):
        lines += [f"- {key}: {value}" for key, value in results["settings"].items()] + [""]
    lines += ["## Mean success", "",
              "| variant | mean success | 95 % CI (pooled episodes) | per seed | episodes | steps | train time / run |",
              "|---|---|---|---|---|---|---|"]
    for name, v in variants.items():
        runs = v["runs"]
        per_seed = ", ".join(_percent(r, 0) for r in v["per_seed"]) or "-"
        steps = sorted({r["steps"] for r in runs if r["status"] in ("evaluated", "trained")})
        times = [r["train_seconds"] for r in runs
                 if r["train_seconds"] is not None and r["status"] not in ("partial", "failed")]
        lines.append(f"| {name} | {_percent(v['mean_success_rate'])} | {_interval(v['ci95'])} | {per_seed} "
                     f"({v['seeds']}/{len(runs)} seeds) | {v['episodes']} | {', '.join(map(str, steps)) or '-'} | "
                     f"{_duration(sum(times) / len(times)) if times else '-'} |")
    tasks = list(dict.fromkeys(t for v in variants.values() for t in v["tasks"]))
    if tasks:
        lines += ["", "## Per task (pooled over seeds)", "", "| task | " + " | ".join(variants) + " |",
                  "|---|" + "---|" * len(variants)]
        for task in tasks:
            cells = [f"{_percent(row['success_rate'], 0)} ({row['successes']}/{row['episodes']})"
                     if (row := v["tasks"].get(task)) else "-" for v in variants.values()]
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
    tested = {name: t for name, v in variants.items() if (t := v.get("vs_reference"))}
    if tested:
        reference = next(iter(tested.values()))["reference"]
        lines += ["", f"## Against {reference} (same seeds; paired: the same episodes)", "",
                  f"| variant | seeds | success vs {reference} | z-test p | solved by it alone / by {reference} alone "
                  f"| {_TEST_COLUMNS}", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {name} | {_test_cells(t)} |" for name, t in tested.items()]
    if results.get("pairs"):
        lines += ["", "## Pairs (a against b, same seeds; paired: the same episodes)", "",
                  f"| a | b | seeds | success a vs b | z-test p | solved by a alone / by b alone | {_TEST_COLUMNS}",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {t['variant']} | {t['reference']} | "
                  + (_test_cells(t) if "seeds" in t else "no seed both have evaluated | | | | | |") + " |"
                  for t in results["pairs"]]
    lines += ["", "## Runs", "", "| variant | seed | status | steps | train time | eval time | success | run |",
              "|---|---|---|---|---|---|---|---|"]
    for v in variants.values():
        for r in v["runs"]:
            status = r["status"] + (f": {r['error']}" if r["error"] else "")
            steps = f"{r['steps']}/{r['target_steps']}" if r["target_steps"] else "-"
            lines.append(f"| {r['variant']} | {r['seed']} | {status} | {steps} | {_duration(r['train_seconds'])} | "
                         f"{_duration(r['eval_seconds'])} | {_percent(r['mean_success_rate'])} | "
                         f"{f'`{d}`' if (d := r['run_dir']) else '-'} |")
    return "\n".join(lines) + "\n"


_TEST_COLUMNS = ("exact McNemar p | difference, 95 % CI over seeds and episodes (points) "
                 "| paired by seed: t 95 % CI (points), p |")


def _test_cells(t: Mapping) -> str:
    """One test of :func:`_against` as the cells from its seeds to its paired-by-seed interval."""
    rates = [_percent(s / n) for s, n in zip(t["successes"], t["episodes"])]
    paired = (f"{t['only_variant']} / {t['only_reference']} | {format_p(t['p_paired'])}" if t["paired"]
              else "not paired | -")
    b = t.get("bootstrap")  # results.json written before the bootstrap have none
    spread = "-" if b is None else (f"{format_points(b['difference'])} [{format_points(b['ci95'][0])}, "
                                    f"{format_points(b['ci95'][1])}]")
    sp = t.get("seed_pairs")  # one seed, or results.json written before the pairing: none
    by_seed = "-" if sp is None else (f"{format_points(sp['ci95'][0])} to {format_points(sp['ci95'][1])}, "
                                      f"p = {'-' if sp['p'] is None else format_p(sp['p'])}")
    return (f"{', '.join(map(str, t['seeds']))} | {rates[0]} vs {rates[1]} | {format_p(t['p_unpaired'])} | "
            f"{paired} | {spread} | {by_seed}")


def _plot(results: Mapping, path: Path) -> None:
    """Bars of mean success with the pooled Wilson interval as error bars; dots are the seeds' means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["variants"])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(names) + 1.5), 3.5))
    for i, name in enumerate(names):
        v = results["variants"][name]
        if v["mean_success_rate"] is None:
            ax.text(i, 2, "not evaluated", ha="center", rotation=90, fontsize=8)
            continue
        mean, (low, high) = 100 * v["mean_success_rate"], v["ci95"]
        ax.bar(i, mean, color="C0", alpha=0.8)
        ax.errorbar(i, mean, yerr=[[max(mean - 100 * low, 0)], [max(100 * high - mean, 0)]], color="k", capsize=4)
        ax.scatter([i] * len(v["per_seed"]), [100 * r for r in v["per_seed"]], color="k", s=10, zorder=3)
    tilt = len(names) > 4 or max(map(len, names), default=0) > 12  # long names would overlap
    ax.set_xticks(range(len(names)), names, rotation=25 if tilt else 0, ha="right" if tilt else "center")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success (%)")
    ax.set_title(f"{results['experiment']}\nmean success, 95 % Wilson CI (pooled episodes); dots: seeds",
                 fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _write_atomic(target: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=target.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_comparison(results: Mapping, directory: str | os.PathLike) -> tuple[Path, Path, Path]:
    """Write ``results.json``, ``results.md`` and ``results.png`` (atomically) into ``directory``.

    Args:
        results: ``experiment`` (a name), ``description``, ``settings`` (shown as a list) and
            ``variants`` (:func:`compare_variants`' dict).

    Examples:
        >>> import tempfile
        >>> ev = summarize([TaskResult("reach", 3, 4)])
        >>> variants = compare_variants([RunOutcome("full", 0, "evaluated", evaluation=ev)], ["full"])
        >>> paths = write_comparison({"experiment": "x", "variants": variants}, tempfile.mkdtemp())
        >>> [p.name for p in paths]
        ['results.json', 'results.md', 'results.png']
        >>> print(paths[1].read_text().splitlines()[6])
        | full | 75.0 % | 30–95 % | 75 % (1/1 seeds) | 4 | 0 | - |
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = directory / "results.json", directory / "results.md", directory / "results.png"
    _write_atomic(paths[0], lambda p: p.write_text(json.dumps(results, indent=2)))
    _write_atomic(paths[1], lambda p: p.write_text(_markdown(results)))
    _write_atomic(paths[2], lambda p: _plot(results, p))
    return paths
