"""An append-only log of finished evaluation episodes, so that an interrupted evaluation resumes.

``evaluate(..., out_dir=D)`` appends one JSON line per finished episode to
``D/episodes.jsonl`` (after a first line with the evaluation's settings), and
``evaluate(..., resume=True)`` skips the episodes it already holds (without it,
a log that holds episodes is refused, never overwritten). Every
episode is seeded on its own (``evaluation_seed``), so a resumed evaluation
gives the results an uninterrupted one would. A line cut short by a kill
does not parse and is dropped: its episode simply runs again. The file also
shows a long evaluation's progress: ``wc -l D/episodes.jsonl``.

For the same reason a sequential evaluation (``envs=1``) runs none of the
episodes that another one of the same policy, under the same settings, already
logged: episode ``e`` of a task is the same in both (:meth:`EpisodeLog.covered_by`).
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
        """``(records, seconds, source)``: the episodes of this evaluation that one of ``sources`` already ran,
        from the log among them that holds the most (``([], 0.0, None)`` when none holds any).

        Args:
            sources: evaluation directories (or their logs) *of the same policy*: the caller vouches for that.

        A log may give its episodes when both evaluations ran sequentially (no ``envs`` in the settings) under
        the same settings but for the tasks, the episodes per task and the videos, and this one records no
        videos. Each episode is seeded on its own, the env and the policy's noise, so episode ``e`` of a task
        there is the episode ``e`` this evaluation would run: a log of more episodes or tasks gives all of
        them, a shorter or unfinished one the first few (the caller runs the rest). The records are taken
        without their videos. ``seconds`` is the source's wall time in proportion to the env steps taken.
        """
        ours = self.settings
        if "envs" in ours or ours.get("video_episodes"):
            return [], 0.0, None
        best: tuple[list[dict], float, Path | None] = ([], 0.0, None)
        for source in sources:
            source = Path(source)
            log = EpisodeLog(source / EPISODE_LOG_NAME if source.is_dir() else source, {})
            theirs, records, seconds = log._read()
            if theirs is None or _fixed(theirs) != _fixed(ours):  # other settings, or batched (envs)
                continue
            taken = list({(r["task"], r["episode"]): dict(r, video=None) for r in records
                          if r["task"] in ours["tasks"] and r["episode"] < ours["episodes_per_task"]}.values())
            if len(taken) > len(best[0]):
                steps = sum(r.get("length") or 0 for r in records)
                share = sum(r.get("length") or 0 for r in taken) / steps if steps else 0.0
                best = taken, seconds * share, log.path
        return best

    def _read(self) -> tuple[dict | None, list[dict], float]:
        """``(settings, records, seconds)`` as logged; ``(None, [], 0.0)`` without a whole first line. A line
        that is not a whole entry (cut short by a kill, or corrupt) is skipped."""
        lines = self.path.read_text(errors="replace").splitlines() if self.path.exists() else []
        try:
            logged = json.loads(lines[0])["settings"] if lines else None
        except (json.JSONDecodeError, KeyError, TypeError):
            logged = None
        if not isinstance(logged, dict):  # no log, or cut short before its first line was whole
            return None, [], 0.0
        records, seconds = [], 0.0
        for line in lines[1:]:
            try:
                entry = json.loads(line)
                record, at = entry["record"], float(entry["seconds"])
            except (KeyError, TypeError, ValueError):  # JSONDecodeError is a ValueError
                continue  # the last line, cut short when the evaluation was killed
            if not isinstance(record, dict) or not {"task", "episode", "success"} <= record.keys():
                continue  # corrupt
            records.append(record)
            seconds = max(seconds, at)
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
