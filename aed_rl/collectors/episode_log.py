"""An append-only log of finished evaluation episodes, so that an interrupted evaluation resumes.

``evaluate(..., out_dir=D)`` appends one JSON line per finished episode to
``D/episodes.jsonl`` (after a first line with the evaluation's settings), and
``evaluate(..., resume=True)`` skips the episodes it already holds (without it,
a log that holds episodes is refused, never overwritten). Every
episode is seeded on its own (``evaluation_seed``), so a resumed evaluation
gives the results an uninterrupted one would. A line cut short by a kill
does not parse and is dropped: its episode simply runs again. The file also
shows a long evaluation's progress: ``wc -l D/episodes.jsonl``.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from aed_rl.files import write_text_atomic

__all__ = ["EPISODE_LOG_NAME", "EpisodeLog"]

#: The log's file name inside ``evaluate``'s ``out_dir``.
EPISODE_LOG_NAME = "episodes.jsonl"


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
