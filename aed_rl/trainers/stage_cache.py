"""A fingerprinted on-disk cache of training stages (tokenizer, VAE, frozen features).

Each artefact lives in ``<root>/<stage>-<fingerprint>/`` with a ``stage.json``
naming its stage and full fingerprint. The fingerprint hashes everything the
artefact depends on (the dataset's manifest and step data, the stage's config,
upstream fingerprints), so a changed config maps to a new directory and is recomputed,
while an unchanged one is found and skipped. Writes go to a temporary
directory renamed into place, so a killed stage leaves no half artefact.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

from aed_rl.data import DemonstrationDataset

__all__ = ["StageCache", "fingerprint", "dataset_fingerprint", "without_added_fields"]

#: The manifest fields added after datasets were fingerprinted, and the value they had before.
ADDED_MANIFEST_FIELDS = {"label_horizon": 0, "rewards": False}

META_NAME = "stage.json"
#: The sidecar in a cache's root remembering the step files' hashes (:func:`dataset_fingerprint`).
HASH_MEMO_NAME = "dataset-hashes.json"


def fingerprint(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable ``parts``.

    Examples:
        >>> fingerprint({"a": 1}, "x") == fingerprint({"a": 1}, "x") != fingerprint({"a": 2}, "x")
        True
    """
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def dataset_fingerprint(dataset: DemonstrationDataset, memo: str | os.PathLike | None = None) -> str:
    """Hash of a dataset's manifest and step data: changes whenever either does.

    The step files' SHA-256 (:meth:`~aed_rl.data.DemonstrationDataset.content_hashes`) are checked
    against those recorded at collection; ``memo`` remembers them for files unchanged since
    (``StageCache.hash_memo``), so only the first run reads the data.

    Raises:
        ValueError: naming the step file whose content changed after collection.
    """
    manifest = without_added_fields(dataclasses.asdict(dataset.manifest), ADDED_MANIFEST_FIELDS)
    return fingerprint(manifest, dataset.content_hashes(memo))


def without_added_fields(values: dict[str, Any], added: dict[str, Any]) -> dict[str, Any]:
    """``values`` less the fields that were ``added`` later where they still hold the value they had before
    (``added``: name -> that value), so that what was fingerprinted without them keeps its fingerprint.

    Examples:
        >>> without_added_fields({"scale": 10, "pretrained": ""}, {"pretrained": ""})
        {'scale': 10}
    """
    return {k: v for k, v in values.items() if k not in added or added[k] != v}


class StageCache:
    """Finds or builds stage artefacts under ``root``.

    Args:
        root: the cache directory (created on first write).

    Examples:
        >>> import tempfile
        >>> cache = StageCache(tempfile.mkdtemp())
        >>> built = []
        >>> def build(d):
        ...     built.append(1); (d / "x.txt").write_text("hi")
        >>> path = cache.get_or_build("demo", fingerprint(1), build)
        >>> path = cache.get_or_build("demo", fingerprint(1), build)  # cached: not rebuilt
        >>> len(built), (path / "x.txt").read_text()
        (1, 'hi')
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self._dataset_keys: dict[Path, str] = {}

    def path(self, stage: str, key: str) -> Path:
        return self.root / f"{stage}-{key}"

    @property
    def hash_memo(self) -> Path:
        """The sidecar remembering datasets' step-file hashes (see :func:`dataset_fingerprint`)."""
        return self.root / HASH_MEMO_NAME

    def dataset_key(self, dataset: DemonstrationDataset) -> str:
        """:func:`dataset_fingerprint` of ``dataset`` with this cache's :attr:`hash_memo`, computed once per
        cache object (every stage of one :func:`~aed_rl.trainers.stages.prepare_stages` keys on it)."""
        path = Path(dataset.path).resolve()
        if path not in self._dataset_keys:
            self._dataset_keys[path] = dataset_fingerprint(dataset, self.hash_memo)
        return self._dataset_keys[path]

    def lookup(self, stage: str, key: str) -> Path | None:
        """The cached artefact's directory, or ``None``.

        Raises:
            ValueError: the directory exists but its ``stage.json`` is missing or
                names another stage/fingerprint (a foreign or tampered cache).
        """
        path = self.path(stage, key)
        if not path.exists():
            return None
        meta_file = path / META_NAME
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{meta_file}: unreadable stage cache ({err}); delete {path} to rebuild it") from err
        if meta.get("stage") != stage or meta.get("fingerprint") != key:
            raise ValueError(f"{path}: the cache holds stage {meta.get('stage')!r} with fingerprint "
                             f"{meta.get('fingerprint')!r}, expected {stage!r} / {key!r}; delete it to rebuild")
        return path

    def get_or_build(self, stage: str, key: str, build: Callable[[Path], None], info: dict | None = None) -> Path:
        """The cached directory for ``(stage, key)``, built by ``build(tmp_dir)`` if absent."""
        found = self.lookup(stage, key)
        if found is not None:
            return found
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=self.root, prefix=f".{stage}-{key}."))
        try:
            build(tmp)
            (tmp / META_NAME).write_text(json.dumps({"stage": stage, "fingerprint": key, **(info or {})}, indent=1))
            try:
                os.replace(tmp, self.path(stage, key))
            except OSError:
                if self.lookup(stage, key) is None:
                    raise
                # another process (a run beside this one) built it meanwhile: the first artefact wins
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.path(stage, key)
