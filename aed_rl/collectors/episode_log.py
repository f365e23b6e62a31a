"""An append-only log of finished evaluation episodes, so that an interrupted evaluation resumes.

``evaluate(..., out_dir=D)`` appends one JSON line per finished episode to
``D/episodes.jsonl`` (after a first line with the evaluation's settings), and
``evaluate(..., resume=True)`` skips the episodes it already holds (without it,
a log that holds episodes is refused, never overwritten). Every
episode is seeded on its own (``evaluation_seed``), so a resumed evaluation
gives the results an uninterrupted one would. A line cut short by a kill
does not parse and is dropped: its episode simply runs again. The file also
shows a long evaluation's progress: ``wc -l D/episodes.jsonl``.

For the same reason a sequential evaluation (``envs=1``) of fewer episodes,
or fewer tasks, than one already logged for the same policy runs nothing new:
its episodes are the first ones of the longer log (:meth:`EpisodeLog.covered_by`).
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from aed_rl.files import write_text_atomic

__all__ = ["EPISODE_LOG_NAME", "EpisodeLog"]

#: The log's file name inside ``evaluate``'s ``out_dir``.
EPISODE_LOG_NAME = "episodes.jsonl"


#: The settings in which one evaluation may differ from another that covers it (:meth:`EpisodeLog.covered_by`).
_MAY_DIFFER = ("tasks", "episodes_per_task", "video_episodes")


def _fixed(settings: Mapping) -> dict:
    return {k: v for k, v in settings.items() if k not in _MAY_DIFFER}


class EpisodeLog:
    """The episodes of one evaluation, as JSON lines under ``path``.

    Args:
        path: the log file.
        settings: what the evaluation runs (tasks, episodes, seeds, step
            limit, env arguments); a log written under other settings is
            not resumed from. JSON-serialisable.
    """

    def __init__(self, path: str | Path, settings: Mapping) -> None:
        self.path = Path(path)
        self.settings = json.loads(json.dumps(dict(settings)))  # as it reads back

    def load(self) -> tuple[list[dict], float]:
        """``(records, seconds)``: the logged episode records and the wall time they took; nothing
        when there is no log.

        Raises:
            ValueError: the log was written under other settings.
        """
        logged, records, seconds = self._read()
        if logged is not None and logged != self.settings:
            changed = sorted(k for k in set(logged) | set(self.settings) if logged.get(k) != self.settings.get(k))
            raise ValueError(f"{self.path}: logged under other settings ({', '.join(changed)} differ); "
                             "evaluate into another out dir, or delete it to start over")
        return records, seconds

    def held(self) -> int:
        """How many finished episodes the log holds, under whatever settings (0 when there is no log)."""
        return len(self._read()[1])

    def covered_by(self, sources: Sequence[str | Path]) -> tuple[list[dict], float, Path | None]:
        """``(records, seconds, source)``: this evaluation's episodes as the first log among ``sources`` that
        covers it ran them (``([], 0.0, None)`` when none does).

        Args:
            sources: evaluation directories (or their logs) *of the same policy*: the caller vouches for that.

        A log covers this one when both ran sequentially (no ``envs`` in the settings), under the same
        settings but for at least as many episodes of each task and at least these tasks, and this
        evaluation records no videos. Each episode is seeded on its own, the env and the policy's noise, so
        the first ``episodes_per_task`` episodes of each task there are the episodes this evaluation would
        run. ``seconds`` is the source's wall time in proportion to the env steps taken from it.
        """
        ours = self.settings
        if "envs" in ours or ours.get("video_episodes"):
            return [], 0.0, None
        for source in sources:
            source = Path(source)
            log = EpisodeLog(source / EPISODE_LOG_NAME if source.is_dir() else source, {})
            theirs, records, seconds = log._read()
            if (theirs is None or _fixed(theirs) != _fixed(ours)  # other settings, or batched (envs)
                    or theirs["episodes_per_task"] < ours["episodes_per_task"]
                    or not set(ours["tasks"]) <= set(theirs["tasks"])):
                continue
            taken = [r for r in records if r["task"] in ours["tasks"] and r["episode"] < ours["episodes_per_task"]]
            steps = sum(r.get("length") or 0 for r in records)
            share = sum(r.get("length") or 0 for r in taken) / steps if steps else 0.0
            return taken, seconds * share, log.path
        return [], 0.0, None

    def _read(self) -> tuple[dict | None, list[dict], float]:
        """``(settings, records, seconds)`` as logged; ``(None, [], 0.0)`` without a whole first line."""
        lines = self.path.read_text().splitlines() if self.path.exists() else []
        try:
            logged = json.loads(lines[0])["settings"] if lines else None
        except (json.JSONDecodeError, KeyError, TypeError):
            logged = None
        if logged is None:  # no log, or cut short before its first line was whole
            return None, [], 0.0
        records, seconds = [], 0.0
        for line in lines[1:]:
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue  # the last line, written when the evaluation was killed
            records.append(entry["record"])
            seconds = max(seconds, entry["seconds"])
        return logged, records, seconds

    def start(self, records: Sequence[dict] = (), seconds: float = 0.0) -> None:
        """(Re)write the log with the settings and ``records`` (those resumed from)."""
        lines = [json.dumps({"settings": self.settings})]
        lines += [json.dumps({"seconds": seconds, "record": record}) for record in records]
        write_text_atomic(self.path, "\n".join(lines) + "\n")

    def append(self, records: Sequence[dict], seconds: float) -> None:
        """Log finished ``records``; ``seconds``: the evaluation's wall time so far, resumed parts included."""
        with self.path.open("a") as f:
            f.writelines(json.dumps({"seconds": seconds, "record": record}) + "\n" for record in records)
