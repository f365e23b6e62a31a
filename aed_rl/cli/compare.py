"""Compare two evaluations' success rates: exact McNemar on paired episodes, a two-proportion z-test, the
difference with an interval that resamples the evaluations (training seeds) as well as the episodes, and with
several seeds a side, the t interval of the per-seed differences (evaluation i of a against evaluation i of b)."""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", help="an evaluation directory (with results.json) or its results.json; "
                                  "comma-separated ones are pooled (e.g. one per training seed)")
    parser.add_argument("b", help="the evaluation(s) to compare with, one per seed in a's order")
    parser.add_argument("--common", action="store_true",
                        help="compare on the episodes both sides ran (same task, index and seed), e.g. a shorter "
                             "evaluation against the first episodes of a longer one of the same seed")
    parser.add_argument("--by-task", action="store_true", help="also a table of each task's successes")


def run(args: argparse.Namespace) -> int:
    from aed_rl.analysis.bootstrap import seed_bootstrap
    from aed_rl.analysis.seed_pairs import seed_pairs
    from aed_rl.analysis.significance import common_episodes, compare_runs, load_episode_records

    try:
        runs_a, runs_b = ([load_episode_records(path) for path in side.split(",")] for side in (args.a, args.b))
        if args.common:
            if len(runs_a) != len(runs_b):
                raise ValueError(f"--common pairs evaluation i of a with evaluation i of b: {len(runs_a)} against "
                                 f"{len(runs_b)}")
            runs_a, runs_b = map(list, zip(*(common_episodes(a, b) for a, b in zip(runs_a, runs_b))))
        comparison = compare_runs(runs_a, runs_b)
    except (FileNotFoundError, ValueError) as err:
        print(f"aed-rl compare: {err}", file=sys.stderr)
        return 2
    print(comparison.markdown((args.a, args.b)), end="")
    if differing := _differing_settings([*args.a.split(","), *args.b.split(",")]):
        print(f"note: the evaluations ran under other settings ({differing}): episodes that pair share their "
              "index and seed, not their set-up, so the paired tests compare like with unlike")
    if args.by_task:
        print(_by_task(runs_a, runs_b), end="")
    try:
        print(f"difference a - b: {seed_bootstrap(runs_a, runs_b).line()}")
    except ValueError as err:  # runs on other episodes: the rates and the z-test above still hold
        print(f"no bootstrap over seeds and episodes: {err}")
    if len(runs_a) == len(runs_b) >= 2:
        try:
            print(f"paired by seed (evaluation i of a with evaluation i of b): {seed_pairs(runs_a, runs_b).line()}")
        except ValueError as err:
            print(f"not paired by seed: {err}")
    return 0


#: The evaluation settings that make an episode what it is, besides its task, index and seed.
_EPISODE_SETTINGS = ("seed", "task_set_seed", "max_steps", "env_kwargs", "envs")


def _differing_settings(paths: list[str]) -> str:
    """``"task_set_seed: 0, 1"`` for each of :data:`_EPISODE_SETTINGS` the evaluations at ``paths`` do not share
    (``""`` when they share all, or where a results.json holds no settings)."""
    import json
    from pathlib import Path

    values: dict[str, list] = {key: [] for key in _EPISODE_SETTINGS}
    for path in paths:
        results = Path(path) / "results.json" if Path(path).is_dir() else Path(path)
        settings = json.loads(results.read_text()).get("settings")
        if not settings:
            continue
        for key in _EPISODE_SETTINGS:
            value = settings.get(key, 1 if key == "envs" else None)  # sequential before envs was recorded
            if value not in values[key]:
                values[key].append(value)
    return "; ".join(f"{key}: {', '.join(map(str, seen))}" for key, seen in values.items() if len(seen) > 1)


def _by_task(runs_a: list[list[dict]], runs_b: list[list[dict]]) -> str:
    """Markdown: each task's successes on both sides (pooled over the runs), and where the episodes pair, how
    many each solved alone."""
    from aed_rl.analysis.significance import compare_runs

    tasks = list(dict.fromkeys(r["task"] for records in runs_a + runs_b for r in records))
    lines = ["\n| task | a | b | a alone / b alone |", "|---|---|---|---|"]
    for task in tasks:
        mine = [[[r for r in records if r["task"] == task] for records in runs] for runs in (runs_a, runs_b)]
        if not all(any(side) for side in mine):
            continue  # a task one side did not run
        c = compare_runs(*mine)
        lines.append(f"| {task} | {c.successes[0]}/{c.episodes[0]} | {c.successes[1]}/{c.episodes[1]} | "
                     + (f"{c.only_a} / {c.only_b} |" if c.paired else "not paired |"))
    return "\n".join(lines) + "\n"
