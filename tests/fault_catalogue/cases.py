"""The catalogue of issue 18: fault and bad-input cases against the CLI and the API, tried as a new user would.

Each :class:`Case` names the issue item it belongs to (1-15; 0 for behaviour that was already good), builds
what it needs in its own :class:`~fault_catalogue.fixtures.Workspace` (a copy of the tiny synthetic dataset,
a tiny trained checkpoint, then damages it), runs the CLI (in this process, or in a subprocess where a hang,
a kill, another process's lock or a file-size limit is the point) or the API, and returns a
:class:`~fault_catalogue.judge.Verdict`. Cases judge what the issue asks for (the exit code, one line naming
the file, key or argument; an invariant on disk), never the exact wording.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .fixtures import (
    TINY,
    Workspace,
    edit_manifest,
    loss_csv_steps,
    random_bytes,
    tensors_finite,
    truncate,
    write_value,
)
from .judge import (
    SUBPROCESS_PATH,
    Outcome,
    Run,
    Verdict,
    changed_files,
    expect_error,
    expect_works,
    judge_refusal,
    run_cli,
    run_subprocess,
    snapshot,
)

__all__ = ["Case", "CASES", "ITEMS"]

#: Issue 18's items (0: what already behaved well).
ITEMS = {
    0: "already good: inconsistent manifests, pickled checkpoints, config typos, raising envs",
    1: "truncated data and cache files",
    2: "stage-cache fingerprint of the data itself",
    3: "one writer per run / dataset directory",
    4: "a dead collection worker",
    5: "a full disk",
    6: "manifest storage path and field types",
    7: "non-finite numbers",
    8: "evaluation of incompatible setups",
    9: "unbounded batch sizes",
    10: "MT interval and flow-time shift definitions",
    11: "tracebacks and late checks in the CLI and modules",
    12: "aed-rl eval --resume",
    13: "policies without InitTracker after an auto-reset",
    14: "TorchRL's loss contracts",
    15: "exploration type DETERMINISTIC",
}


@dataclass(frozen=True)
class Case:
    """One catalogue entry: ``run(workspace) -> Verdict``; ``slow`` ones take seconds (subprocesses, envs)."""

    id: str
    item: int
    what: str
    run: Callable[[Workspace], Verdict]
    slow: bool = False


CASES: list[Case] = []


def case(id: str, item: int, what: str, *, slow: bool = False):
    """Register the decorated ``run(workspace)`` as a :class:`Case`."""
    def register(run: Callable[[Workspace], Verdict]) -> Callable[[Workspace], Verdict]:
        if any(c.id == id for c in CASES):
            raise ValueError(f"duplicate case id {id!r}")
        CASES.append(Case(id, item, what, run, slow))
        return run
    return register


# -- shared judging steps ------------------------------------------------------------------------------------
def refused(argv: list, *tokens, code: int | None = 2, watch: tuple[Path, ...] = (),
            unwritten: tuple[Path, ...] = ()) -> Verdict:
    """Run the CLI; a refusal naming ``tokens`` was due, leaving the ``watch`` files as they were and creating
    none of ``unwritten``."""
    before = snapshot(*[p for p in watch if p.exists()])
    run = run_cli(argv)
    return _after(judge_refusal(run, *tokens, code=code), before, unwritten)


def _after(verdict: Verdict, before: dict, unwritten: tuple[Path, ...] = ()) -> Verdict:
    if changed := changed_files(before):
        return Verdict(Outcome.LOST, f"{changed} changed on disk ({verdict.outcome.value}: {verdict.detail})")
    written = [p.name for p in unwritten if p.exists()]
    if verdict.outcome is Outcome.CLEAR and written:
        return Verdict(Outcome.UNCLEAR, f"refused, but only after writing {written}: {verdict.detail}")
    return verdict


def works(run: Run, check: Callable[[], str | None] = lambda: None) -> Verdict:
    """The CLI run was to succeed (exit 0) and then ``check()`` to hold (it returns what is wrong, or None)."""
    if run.exception is not None or "Traceback (most recent call last)" in run.stderr:
        lines = [line for line in run.stderr.splitlines() if line.strip()]
        return Verdict(Outcome.TRACEBACK, f"exit {run.code}: {lines[-1][:300] if lines else ''}")
    if run.code is None:
        return Verdict(Outcome.HUNG, f"no exit within {run.seconds:.0f} s")
    if run.code != 0:
        return Verdict(Outcome.UNCLEAR, f"exit {run.code} where it should work: {run.stderr.strip()[-300:]}")
    wrong = check()
    return Verdict(Outcome.SILENT, wrong) if wrong else Verdict(Outcome.CLEAR, "works as documented")


def either(run: Run, check: Callable[[], str | None], *tokens, code: int | None = 2) -> Verdict:
    """Two good outcomes: a refusal naming ``tokens``, or exit 0 with ``check()`` holding."""
    if run.code == 0 and run.exception is None:
        return works(run, check)
    return judge_refusal(run, *tokens, code=code)


def train_cli(ws: Workspace, dataset: Path | None = None, *overrides: str, run: str = "run",
              resume: bool = False) -> Run:
    return run_cli(ws.train_args(dataset, run, *overrides) + (["--resume"] if resume else []))


def _fingerprints(checkpoint: Path) -> dict:
    import torch

    return torch.load(checkpoint, weights_only=True)["fingerprints"]


def _arg(name: str) -> tuple[str, str]:
    """An argument's two spellings: ``--image-size`` / ``image_size``."""
    return (f"--{name}", name.replace("-", "_"))


STEP_FILES = ("action.memmap", "observation/state.memmap", "observation/image.memmap", "episode_id.memmap",
              "step.memmap", "success.memmap", "task_id.memmap")


# == 1: truncated data and cache files ============================================================================
def _truncated_step_file(relative: str, keep: float):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        target = ds / "steps" / relative
        truncate(target, keep)
        return refused(ws.train_args(ds), Path(relative).name, watch=(target,))
    return run


for _rel in STEP_FILES:
    _name = Path(_rel).stem
    case(f"train-truncated-{_name}", 1, f"train on a dataset whose steps/{_rel} was cut to half")(
        _truncated_step_file(_rel, 0.5))
case("train-empty-action-file", 1, "train on a dataset whose action.memmap is 0 bytes")(
    _truncated_step_file("action.memmap", 0.0))
case("train-state-one-row-short", 1, "train on a dataset whose state.memmap lacks its last row")(
    _truncated_step_file("observation/state.memmap", 1 - 1 / 115))


@case("load-truncated-image", 1, "DemonstrationDataset() of a dataset whose image.memmap was cut short")
def _(ws):
    from aed_rl.data import DemonstrationDataset

    ds = ws.dataset(cache=False)
    target = ds / "steps" / "observation" / "image.memmap"
    truncate(target, 0.3)
    before = snapshot(target)
    return _after(expect_error(lambda: DemonstrationDataset(ds), "image.memmap"), before)


@case("train-missing-action-file", 1, "train on a dataset whose action.memmap was deleted")
def _(ws):
    ds = ws.dataset()
    (ds / "steps" / "action.memmap").unlink()
    return refused(ws.train_args(ds), "action", unwritten=(ds / "steps" / "action.memmap",))


_IN_PLACE_EDIT = ("import sys; from aed_rl.data import DemonstrationDataset; "
                  "DemonstrationDataset(sys.argv[1]).steps.get('action').mul_(0.5)")  # a user's in-place scaling


@case("dataset-opened-read-only", 1, "an in-place edit of a loaded dataset's actions does not reach the file",
      slow=True)
def _(ws):
    ds = ws.dataset(cache=False)
    before = snapshot(ds / "steps" / "action.memmap")
    run = run_subprocess(["-c", _IN_PLACE_EDIT, ds], timeout=120)  # a read-only mapping may end it by SIGSEGV
    return _after(Verdict(Outcome.CLEAR, f"the file is unchanged (exit {run.code})"), before)


CACHE_FILES = {  # name -> (stage directory prefix, path inside it)
    "token-ids": ("tokenizer", "ids/ids.memmap"),
    "token-mask": ("tokenizer", "ids/mask.memmap"),
    "tokenizer-bpe": ("tokenizer", "tokenizer/bpe.json"),
    "latents": ("features", "steps/latents.memmap"),
    "targets": ("features", "steps/targets.memmap"),
    "instructions": ("features", "tasks/instructions.memmap"),
    "vae-weights": ("vae", "vae.pt"),
}


def _cache_file(ds: Path, stage: str, inside: str) -> Path:
    (directory,) = (ds / "cache").glob(f"{stage}-*")
    return directory / inside


def _truncated_cache(stage: str, inside: str):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        target = _cache_file(ds, stage, inside)
        original = target.read_bytes()
        truncate(target, 0.5)
        result = train_cli(ws, ds)

        def rebuilt() -> str | None:  # rebuilding it is as good as refusing it
            now = target.read_bytes() if target.exists() else b""
            if now == original:
                return None
            half = len(original) // 2
            zeros = len(now) == len(original) and now[half:].count(0) == len(original) - half
            return f"trained on {target.name} {'regrown with zeros' if zeros else 'cut short'} ({len(now)} bytes)"
        return either(result, rebuilt, target.name)
    return run


for _name, (_stage, _inside) in CACHE_FILES.items():
    case(f"train-truncated-cache-{_name}", 1, f"train over a stage cache whose {_stage} {_inside} was cut to half")(
        _truncated_cache(_stage, _inside))


@case("train-cache-without-stage-json", 1, "train over a stage cache directory whose stage.json was deleted")
def _(ws):
    ds = ws.dataset()
    _cache_file(ds, "vae", "stage.json").unlink()
    return refused(ws.train_args(ds), "stage.json")


# == 2: the stage-cache fingerprint =========================================================================
def _reverse_rows(path: Path, start: int, stop: int, width: int, dtype: str = "float32") -> None:
    import numpy as np

    array = np.memmap(path, dtype=dtype, mode="r+").reshape(-1, width)
    array[start:stop] = array[start:stop][::-1].copy()
    array.flush()


def _stale_cache(edit: Callable[[Path], None], stages: tuple[str, ...]):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        edit(ds)  # the manifest (episodes, action min/max) stays as it was
        result = train_cli(ws, ds)
        shared = _fingerprints(ws.shared.checkpoint("aed"))

        def fresh() -> str | None:
            stale = [s for s in stages if _fingerprints(ws.path("run") / "checkpoint.pt")[s] == shared[s]]
            return f"reused the stale {stale} cache of the unchanged manifest" if stale else None
        return either(result, fresh, ("cache", "changed"))  # or refused: the data changed after collection
    return run


case("stale-tokenizer-after-action-edit", 2, "actions reordered in action.memmap, manifest unchanged: retrain")(
    _stale_cache(lambda ds: _reverse_rows(ds / "steps" / "action.memmap", 0, 30, 4), ("tokenizer",)))
case("stale-tokenizer-after-one-value", 2, "one action value changed within range, manifest unchanged: retrain")(
    _stale_cache(lambda ds: write_value(ds / "steps" / "action.memmap", 4 * 3, 0.0), ("tokenizer",)))
case("stale-vae-after-image-edit", 2, "frames reordered in image.memmap, manifest unchanged: retrain")(
    _stale_cache(lambda ds: _reverse_rows(ds / "steps" / "observation" / "image.memmap", 0, 30, 3 * 16 * 32,
                                          "uint8"), ("vae", "features")))


@case("resume-after-data-changed", 2, "train --resume after the step data changed under an unchanged manifest")
def _(ws):
    ds = ws.dataset()
    ws.checkpoint("aed")
    _reverse_rows(ds / "steps" / "action.memmap", 0, 30, 4)
    before = snapshot(ws.path("run") / "checkpoint.pt")
    return _after(judge_refusal(train_cli(ws, ds, "optim.steps=4", resume=True), ("data", "dataset", "stage")),
                  before)


@case("resume-after-frames-changed", 2, "train --resume after the frames changed under an unchanged manifest")
def _(ws):
    ds = ws.dataset()
    ws.checkpoint("aed")
    _reverse_rows(ds / "steps" / "observation" / "image.memmap", 0, 30, 3 * 16 * 32, "uint8")
    before = snapshot(ws.path("run") / "checkpoint.pt")
    return _after(judge_refusal(train_cli(ws, ds, "optim.steps=4", resume=True), ("data", "dataset", "stage")),
                  before)


@case("shared-cache-dir-two-datasets", 2, "two datasets with the same manifest but other actions share a "
      "cache_dir: the second does not get the first's tokenizer")
def _(ws):
    first, second = ws.dataset("first", cache=False), ws.dataset("second", cache=False)
    _reverse_rows(second / "steps" / "action.memmap", 0, 30, 4)
    cache = f"cache_dir={ws.path('cache')}"
    train_cli(ws, first, cache, run="run-first")
    result = train_cli(ws, second, cache, run="run-second")

    def fresh() -> str | None:
        a, b = (_fingerprints(ws.path(run) / "checkpoint.pt")["tokenizer"] for run in ("run-first", "run-second"))
        return "the second dataset reused the first's tokenizer cache" if a == b else None
    return either(result, fresh, ("cache", "changed"))


@case("unchanged-copy-reuses-cache", 2, "a byte-identical copy of a dataset reuses its stage caches")
def _(ws):
    ds = ws.dataset()
    result = train_cli(ws, ds)
    shared = _fingerprints(ws.shared.checkpoint("aed"))
    return works(result, lambda: None if _fingerprints(ws.path("run") / "checkpoint.pt") == shared
                 else "an unchanged copy got other fingerprints")


# == 3: one writer per directory ============================================================================
_HOLD_LOCK = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644); "
              "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, str(os.getpid()).encode()); print('held', flush=True); "
              "time.sleep(60)")


def _with_lock_held(directory: Path, action: Callable[[], Verdict]) -> Verdict:
    """``action()`` while another process holds ``directory``'s lock (:data:`aed_rl.files.LOCK_NAME`)."""
    from aed_rl.files import LOCK_NAME

    directory.mkdir(parents=True, exist_ok=True)
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(directory / LOCK_NAME)],
                              stdout=subprocess.PIPE, text=True)
    try:
        holder.stdout.readline()  # 'held'
        return action()
    finally:
        holder.kill()
        holder.wait()


@case("train-into-locked-run-dir", 3, "train into a run_dir that another running train holds")
def _(ws):
    ds = ws.dataset()
    run = ws.path("busy-run")
    return _with_lock_held(run, lambda: refused(ws.train_args(ds, run.name), run.name,
                                                unwritten=(run / "checkpoint.pt",)))


@case("collect-into-locked-dir", 3, "collect into a directory that another running collect holds")
def _(ws):
    out = ws.path("busy-dataset")
    argv = ["collect", "--tasks", "reacher-easy", "--episodes", "1", "--image-size", "8", "--workers", "1",
            "--no-progress", "--out", out]
    return _with_lock_held(out, lambda: refused(argv, out.name, unwritten=(out / "manifest.json",)))


@case("two-trains-one-run-dir", 3, "a second train into the run_dir of a train still running", slow=True)
def _(ws):
    from aed_rl.files import LOCK_NAME

    ds = ws.dataset()
    run = ws.path("shared-run")
    first = subprocess.Popen([sys.executable, "-m", "aed_rl.cli", *ws.train_args(ds, run.name, "optim.steps=150")],
                             env=dict(os.environ, PYTHONPATH=SUBPROCESS_PATH, OMP_NUM_THREADS="1"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not run.exists() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        settled = time.monotonic() + 1.0  # the first train holds its lock from its start, or is under way
        while not (run / LOCK_NAME).exists() and time.monotonic() < settled:
            time.sleep(0.05)
        second = run_cli(ws.train_args(ds, run.name, "optim.steps=2"))
        first.communicate(timeout=120)
    finally:
        first.kill()
        first.wait()
    verdict = judge_refusal(second, run.name)
    if first.returncode != 0:
        return Verdict(Outcome.LOST, f"the first train failed (exit {first.returncode}); second: {verdict.detail}")
    import torch

    steps = torch.load(run / "checkpoint.pt", weights_only=True)["step"]
    if steps != 150:
        return Verdict(Outcome.LOST, f"the first train's checkpoint was overwritten (step {steps}); {verdict.detail}")
    return verdict


@case("resume-after-kill-duplicates-loss-rows", 3, "resume after a kill between the last logged step and the "
      "final save: loss.csv has no duplicate steps")
def _(ws):
    ds = ws.dataset()
    csv = ("logger=csv", "log_every=1")
    first = train_cli(ws, ds, *csv, "optim.steps=4")
    if first.code != 0:
        return works(first)
    saved = ws.path("step4.pt")
    shutil.copy2(ws.path("run") / "checkpoint.pt", saved)
    train_cli(ws, ds, *csv, "optim.steps=6", resume=True)
    shutil.copy2(saved, ws.path("run") / "checkpoint.pt")  # what a kill before the step-6 save leaves
    again = train_cli(ws, ds, *csv, "optim.steps=6", resume=True)

    def unique() -> str | None:
        steps = loss_csv_steps(ws.path("run"))
        return None if steps == sorted(set(steps)) else f"loss.csv steps {steps}"
    return works(again, unique)


@case("resume-keeps-loss-rows-unique", 3, "a plain resume appends loss.csv rows without duplicates")
def _(ws):
    ds = ws.dataset()
    train_cli(ws, ds, "logger=csv", "log_every=1", "optim.steps=3")
    again = train_cli(ws, ds, "logger=csv", "log_every=1", "optim.steps=5", resume=True)
    return works(again, lambda: None if loss_csv_steps(ws.path("run")) == [1, 2, 3, 4, 5]
                 else f"loss.csv steps {loss_csv_steps(ws.path('run'))}")


@case("collect-into-interrupted-dir", 3, "collect into the directory of an interrupted collection")
def _(ws):
    ds = ws.dataset(cache=False)
    (ds / "manifest.json").unlink()  # an interrupted collection writes no manifest
    argv = ["collect", "--tasks", "reacher-easy", "--episodes", "1", "--image-size", "8", "--workers", "1",
            "--no-progress", "--out", ds]
    return refused(argv, "interrupted", watch=(ds / "steps",))


@case("collect-into-complete-dataset", 3, "collect into a directory that holds a complete dataset")
def _(ws):
    ds = ws.dataset("complete-dataset", cache=False)
    argv = ["collect", "--tasks", "reacher-easy", "--episodes", "1", "--image-size", "8", "--workers", "1",
            "--no-progress", "--out", ds]
    return refused(argv, str(ds.name), watch=(ds,))


@case("train-over-existing-run", 3, "train (no --resume) into a run_dir that holds a checkpoint")
def _(ws):
    ckpt = ws.checkpoint("aed")
    return refused(ws.train_args(), "--resume", watch=(ckpt,))


@case("stale-lock-file-of-killed-run", 3, "train into a run_dir whose killed run left its lock file behind")
def _(ws):
    from aed_rl.files import LOCK_NAME

    ws.path("run").mkdir()
    (ws.path("run") / LOCK_NAME).write_text("999999")
    return works(train_cli(ws))


# == 4: a dead worker =======================================================================================
def _kill_a_worker(cpu_seconds: float, killed: list):
    """``on_start`` of :func:`run_subprocess`: SIGKILL the first spawned worker of the process once it has
    used ``cpu_seconds`` of CPU (past its imports: inside a job); its pid goes into ``killed``."""
    tick = os.sysconf("SC_CLK_TCK")

    def kill(process: subprocess.Popen) -> None:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and process.poll() is None:
            for pid in filter(str.isdigit, os.listdir("/proc")):
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
                except OSError:
                    continue
                if int(fields[1]) == process.pid and b"spawn_main" in cmdline \
                        and (int(fields[11]) + int(fields[12])) / tick >= cpu_seconds:
                    os.kill(int(pid), signal.SIGKILL)
                    killed.append(int(pid))
                    return
            time.sleep(0.2)
    return kill


def _worker_dies(argv: list) -> Verdict:
    """A refusal naming the dead worker within 60 s of the kill."""
    killed: list = []
    run = run_subprocess(argv, timeout=60, on_start=_kill_a_worker(8.0, killed))
    if not killed:
        return Verdict(Outcome.UNCLEAR, f"the catalogue found no worker to kill (exit {run.code})")
    return judge_refusal(run, "worker", code=None)


@case("collect-worker-killed", 4, "collect --workers 2 while a worker is killed (OOM-killer): an error, no hang",
      slow=True)
def _(ws):
    argv = ["-m", "aed_rl.cli", "collect", "--tasks", "reach-v3", "--episodes", "12", "--image-size", "8",
            "--max-steps", "60", "--workers", "2", "--no-progress", "--out", ws.path("ds")]
    return _worker_dies(argv)


@case("eval-worker-killed", 4, "eval --workers 2 while a worker is killed: one line, no traceback", slow=True)
def _(ws):
    ckpt = ws.checkpoint("aed")
    argv = ["-m", "aed_rl.cli", "eval", ckpt, "--tasks", "reach-v3", "--episodes", "8", "--max-steps", "40",
            "--workers", "2", "--no-progress"]
    return _worker_dies(argv)


# == 5: a full disk (RLIMIT_FSIZE: a write past the limit fails with EFBIG, as ENOSPC would) ================
def _cli_subprocess(argv: list, limit: int, timeout: float = 120) -> Run:
    return run_subprocess(["-m", "aed_rl.cli", *argv], timeout=timeout, file_size_limit=limit)


@case("collect-disk-full", 5, "collect onto a disk that fills up", slow=True)
def _(ws):
    out = ws.path("ds")
    argv = ["collect", "--tasks", "reacher-easy", "--episodes", "2", "--image-size", "16", "--workers", "1",
            "--no-progress", "--out", out]
    return judge_refusal(_cli_subprocess(argv, 100_000), "disk full", "ds", code=1)


@case("train-checkpoint-disk-full", 5, "train whose checkpoint save finds the disk full", slow=True)
def _(ws):
    ds = ws.dataset()
    verdict = judge_refusal(_cli_subprocess(ws.train_args(ds), 200_000), "disk full", "checkpoint", code=1)
    leftovers = [p.name for p in ws.path("run").glob("*")] if ws.path("run").exists() else []
    if verdict.outcome is Outcome.CLEAR and any("checkpoint" in name for name in leftovers):
        return Verdict(Outcome.UNCLEAR, f"left {leftovers} behind: {verdict.detail}")
    return verdict


@case("resume-disk-full-keeps-checkpoint", 5, "train --resume on a full disk keeps the previous checkpoint",
      slow=True)
def _(ws):
    ds = ws.dataset()
    ckpt = ws.checkpoint("aed")
    before = snapshot(ckpt)
    run = _cli_subprocess(ws.train_args(ds, "run", "optim.steps=5") + ["--resume"], 200_000)
    return _after(judge_refusal(run, "disk full", "checkpoint", code=1), before)


@case("stage-cache-disk-full", 5, "train whose stage cache fills the disk: no half cache left", slow=True)
def _(ws):
    ds = ws.dataset(cache=False)
    verdict = judge_refusal(_cli_subprocess(ws.train_args(ds), 60_000), "disk full", "cache", code=1)
    stages = [p for p in (ds / "cache").glob("*") if p.is_dir() and not p.name.startswith(".")]  # not sidecars
    if half := [p.name for p in stages if not (p / "stage.json").exists()]:
        return Verdict(Outcome.LOST, f"a cache directory without stage.json: {half}")
    return verdict


@case("eval-results-disk-full", 5, "eval whose results cannot be written (disk full)", slow=True)
def _(ws):
    ckpt = ws.checkpoint("aed")
    argv = ["eval", ckpt, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2", "--no-progress"]
    return judge_refusal(_cli_subprocess(argv, 600), "disk full", code=1)


@case("collect-larger-than-disk", 5, "collect 100000 episodes of 64 px frames (TBs) onto a disk with GBs free",
      slow=True)
def _(ws):
    argv = ["-m", "aed_rl.cli", "collect", "--tasks", "reach-v3", "--episodes", "100000", "--workers", "1",
            "--no-progress", "--out", ws.path("ds")]
    return judge_refusal(run_subprocess(argv, timeout=20), "disk full", code=1)


# == 6: the manifest's storage path and field types =========================================================
def _manifest_case(edit: Callable[[Path], None], *tokens):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        edit(ds)
        return refused(ws.train_args(ds), *tokens)
    return run


def _outside_storage(ds: Path, storage: str | None = None) -> None:
    shutil.copytree(ds / "steps", ds.parent / "elsewhere")
    edit_manifest(ds, storage=storage or "../elsewhere")


MANIFEST_EDITS = {
    "storage-parent": (lambda ds: _outside_storage(ds), "storage"),
    "storage-absolute": (lambda ds: _outside_storage(ds, str(ds.parent / "elsewhere")), "storage"),
    "storage-int": (lambda ds: edit_manifest(ds, storage=5), "storage"),
    "storage-empty": (lambda ds: edit_manifest(ds, storage=""), "storage"),
    "image-size-str": (lambda ds: edit_manifest(ds, image_size="16"), "image_size"),
    "image-size-float": (lambda ds: edit_manifest(ds, image_size=16.0), "image_size"),
    "action-dim-float": (lambda ds: edit_manifest(ds, action_dim=4.0), "action_dim"),
    "state-dim-str": (lambda ds: edit_manifest(ds, state_dim="7"), "state_dim"),
    "num-steps-float": (lambda ds: edit_manifest(ds, num_steps=115.0), "num_steps"),
    "episodes-dict": (lambda ds: edit_manifest(ds, episodes={"0": 1}), "episodes"),
    "episode-length-str": (lambda ds: _edit_episode(ds, length="30"), "episodes"),
    "episode-task-float": (lambda ds: _edit_episode(ds, task_id=0.0), "episodes"),
    "tasks-str": (lambda ds: edit_manifest(ds, tasks="task-0"), "tasks"),
    "instructions-int": (lambda ds: edit_manifest(ds, instructions=[1, 2]), "instructions"),
    "arm-mask-str": (lambda ds: edit_manifest(ds, arm_mask=["yes", "yes", "yes", "no"]), "arm_mask"),
    "action-min-str": (lambda ds: edit_manifest(ds, action_min=["a", "b", "c", "d"]), "action_min"),
    "scale-floor-str": (lambda ds: edit_manifest(ds, action_scale_floor="0.01"), "action_scale_floor"),
    "expert-success-list": (lambda ds: edit_manifest(ds, expert_success=[1]), "expert_success"),
    "cameras-str": (lambda ds: edit_manifest(ds, cameras="left"), "cameras"),
}


def _edit_episode(ds: Path, **fields) -> None:
    episodes = json.loads((ds / "manifest.json").read_text())["episodes"]
    episodes[0].update(fields)
    edit_manifest(ds, episodes=episodes)


for _name, (_edit, _token) in MANIFEST_EDITS.items():
    case(f"manifest-{_name}", 6, f"train on a dataset whose manifest has {_name.replace('-', ' ')}")(
        _manifest_case(_edit, _token))


@case("load-manifest-storage-outside", 6, "DemonstrationDataset() of a manifest whose storage leaves the dataset")
def _(ws):
    from aed_rl.data import DemonstrationDataset

    ds = ws.dataset(cache=False)
    _outside_storage(ds)
    return expect_error(lambda: DemonstrationDataset(ds), "storage")


# == 7: non-finite numbers ==================================================================================
def _nan_free(run_dir: Path) -> str | None:
    ckpt = run_dir / "checkpoint.pt"
    return None if tensors_finite(ckpt) else f"{ckpt.name} holds non-finite weights"


def _training_refused(ws: Workspace, ds: Path, *tokens) -> Verdict:
    """Training on ``ds`` was to be refused naming ``tokens``; a silent run says whether it saved NaN weights."""
    verdict = judge_refusal(train_cli(ws, ds), *tokens)
    if verdict.outcome is Outcome.SILENT and (wrong := _nan_free(ws.path("run"))):
        return Verdict(Outcome.SILENT, f"{wrong}; {verdict.detail}")
    return verdict


def _bad_data(relative: str, index: int, value: float, *tokens):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        write_value(ds / relative, index, value)
        return _training_refused(ws, ds, *tokens)
    return run


case("train-nan-state-row", 7, "train on a dataset with NaN in the state of row 37")(
    _bad_data("steps/observation/state.memmap", 37 * 7 + 2, math.nan, "state", "37"))
case("train-inf-state-row", 7, "train on a dataset with +inf in the state of row 37")(
    _bad_data("steps/observation/state.memmap", 37 * 7, math.inf, "state", "37"))
case("train-nan-action-row", 7, "train on a dataset with NaN in the action of row 41")(
    _bad_data("steps/action.memmap", 41 * 4 + 1, math.nan, "action", "41"))
case("train-inf-action-row", 7, "train on a dataset with -inf in the action of row 41")(
    _bad_data("steps/action.memmap", 41 * 4, -math.inf, "action", "41"))


@case("train-random-bytes-state", 7, "train on a dataset whose state.memmap holds random bytes")
def _(ws):
    ds = ws.dataset()
    random_bytes(ds / "steps" / "observation" / "state.memmap")
    return _training_refused(ws, ds, "state")


def _bad_cache(stage: str, inside: str, *tokens):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset()
        write_value(_cache_file(ds, stage, inside), 10, math.nan)
        return _training_refused(ws, ds, *tokens)
    return run


case("train-nan-cached-latents", 7, "train over a stage cache with NaN in latents.memmap")(
    _bad_cache("features", "steps/latents.memmap", "latents"))
case("train-nan-cached-targets", 7, "train over a stage cache with NaN in targets.memmap")(
    _bad_cache("features", "steps/targets.memmap", "targets"))
case("train-nan-cached-instructions", 7, "train over a stage cache with NaN in instructions.memmap")(
    _bad_cache("features", "tasks/instructions.memmap", "instructions"))


def _diverging(*overrides: str):
    def run(ws: Workspace) -> Verdict:
        result = train_cli(ws, None, *overrides)
        if result.code == 0 and (wrong := _nan_free(ws.path("run"))):
            return Verdict(Outcome.SILENT, f"exit 0 and {wrong}")
        verdict = judge_refusal(result, ("lr", "step", "finite", "nan"))
        if (wrong := _nan_free(ws.path("run"))):
            return Verdict(Outcome.SILENT, f"{wrong}; {verdict.detail}")
        return verdict
    return run


case("train-lr-inf", 7, "train with optim.lr=inf")(_diverging("optim.lr=inf"))
case("train-lr-huge", 7, "train with optim.lr=1e30 (the loss turns NaN): stop at the first non-finite loss")(
    _diverging("optim.lr=1e30", "optim.steps=6"))
case("train-lr-huge-checkpoints", 7, "train with optim.lr=1e30 and a checkpoint every step: none holds NaN")(
    _diverging("optim.lr=1e30", "optim.steps=6", "checkpoint_every=1"))
case("train-lr-nan", 7, "train with optim.lr=nan")(lambda ws: refused(ws.train_args(None, "run", "optim.lr=nan"),
                                                                      "lr"))
case("train-action-weight-inf", 7, "train with loss.action_weight=inf")(
    lambda ws: refused(ws.train_args(None, "run", "loss.action_weight=inf"), "action_weight"))


@case("load-nan-state", 7, "DemonstrationDataset() of a dataset with NaN in the state of row 37")
def _(ws):
    from aed_rl.data import DemonstrationDataset

    ds = ws.dataset(cache=False)
    write_value(ds / "steps" / "observation" / "state.memmap", 37 * 7, math.nan)
    return expect_error(lambda: DemonstrationDataset(ds), "state", "37")


def _constant_policy(value: float):
    import torch

    def make(task: str):
        def act(td):
            return td.set("action", torch.full(td.batch_size + (2,), value))
        return act
    return make


def _names_nonfinite(error: str | None) -> bool:
    return bool(error) and any(word in error.lower() for word in ("finite", "nan", "inf"))


def _nonfinite_actions(value: float):
    def run(ws: Workspace) -> Verdict:
        import warnings

        from aed_rl.collectors.evaluation import evaluate

        def records() -> list:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return evaluate(_constant_policy(value), "point_mass-easy", 2, max_steps=3, progress=False,
                                env_kwargs={"image_size": 8})["records"]
        found = []
        verdict = expect_works(lambda: found.extend(records()))
        if verdict.outcome is not Outcome.CLEAR:
            return verdict
        errors = [r["error"] for r in found]
        if all(map(_names_nonfinite, errors)):
            return Verdict(Outcome.CLEAR, f"each episode an error: {errors[0]}")
        if all(errors):
            return Verdict(Outcome.UNCLEAR, f"episode errors that do not name the {value} action: {errors[0]}")
        return Verdict(Outcome.SILENT, f"episodes ran on {value} actions; errors {errors}")
    return run


case("eval-nan-action-is-an-error", 7, "evaluate a policy that returns NaN actions: each episode an error")(
    _nonfinite_actions(math.nan))
case("eval-inf-action-is-an-error", 7, "evaluate a policy that returns +inf actions: each episode an error")(
    _nonfinite_actions(math.inf))


@case("eval-nan-checkpoint", 7, "eval a checkpoint whose weights hold NaN", slow=True)
def _(ws):
    import torch

    ckpt = ws.checkpoint("aed")
    state = torch.load(ckpt, weights_only=True)
    for values in state["model"].values():
        if values.is_floating_point():
            values.fill_(math.nan)
    torch.save(state, ckpt)
    out = ws.path("eval")
    run = run_cli(["eval", ckpt, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "3", "--out", out,
                   "--no-progress"])

    def errors() -> str | None:
        records = json.loads((out / "results.json").read_text())["records"]
        flagged = [r for r in records if _names_nonfinite(r["error"])]
        return None if len(flagged) == len(records) else f"NaN actions not flagged: {records}"
    return either(run, errors, ("finite", "nan"))


# == 8: evaluation of incompatible setups ===================================================================
def _eval_other_task(task: str, policy: str = "aed"):
    def run(ws: Workspace) -> Verdict:
        ckpt = ws.checkpoint(policy)
        out = ws.path("eval")
        return refused(["eval", ckpt, "--tasks", task, "--episodes", "1", "--max-steps", "2", "--out", out,
                        "--no-progress"], ("action", "state", "dim"), unwritten=(out / "results.json",))
    return run


for _task in ("point_mass-easy", "reacher-easy", "reacher-hard"):
    case(f"eval-on-{_task}", 8, f"eval a Meta-World-shaped checkpoint (4-D actions, 7-D state) on {_task}")(
        _eval_other_task(_task))
case("eval-baseline-on-point-mass", 8, "eval a flow-matching baseline checkpoint on point_mass-easy")(
    _eval_other_task("point_mass-easy", "flow_matching"))
case("eval-mixed-suites", 8, "eval on reach-v3,point_mass-easy: refused before the reach-v3 rollouts")(
    _eval_other_task("reach-v3,point_mass-easy"))


@case("evaluate-api-other-dims", 8, "evaluate(load_policy(...), 'point_mass-easy'): refused before any rollout")
def _(ws):
    from aed_rl.collectors.evaluation import evaluate
    from aed_rl.trainers import load_policy

    policy = load_policy(ws.checkpoint("aed"))
    return expect_error(lambda: evaluate(policy, "point_mass-easy", 1, max_steps=2, progress=False,
                                         env_kwargs={"image_size": 16}), ("action", "state", "dim"))


def _with_argument(argv: list, name: str, value: str) -> list:
    """``argv`` with ``--name value`` set (replaced when present)."""
    flag = f"--{name}"
    return argv[:argv.index(flag) + 1] + [value] + argv[argv.index(flag) + 2:] if flag in argv else argv + [flag, value]


def _eval_argument(name: str, value: str, token=None):
    def run(ws: Workspace) -> Verdict:
        out = ws.path("eval")
        argv = ["eval", ws.checkpoint("aed"), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2",
                "--out", out, "--no-progress"]
        return refused(_with_argument(argv, name, value), token or _arg(name), unwritten=(out / "results.json",))
    return run


case("eval-max-steps-0", 8, "eval --max-steps 0")(_eval_argument("max-steps", "0"))
case("eval-max-steps-negative", 8, "eval --max-steps -3")(_eval_argument("max-steps", "-3"))


# == 9: unbounded batch sizes (a subprocess under a 6 GB address-space limit: never the machine's memory) ===
_MEMORY = 6 * 1024 ** 3


def _bounded(ws: Workspace, argv: list, token) -> Verdict:
    run = run_subprocess(["-m", "aed_rl.cli", *argv], timeout=180, memory_limit=_MEMORY)
    if run.code == 0:
        return Verdict(Outcome.CLEAR, "bounded: ran within the memory limit")
    return judge_refusal(run, token)


@case("train-batch-100000", 9, "train with optim.batch_size=100000 on a 115-step dataset", slow=True)
def _(ws):
    return _bounded(ws, ws.train_args(None, "run", "optim.batch_size=100000"), "batch_size")


@case("train-vae-batch-100000", 9, "train with vae.batch_size=100000 on a 115-step dataset", slow=True)
def _(ws):
    return _bounded(ws, ws.train_args(ws.dataset(cache=False), "run", "vae.batch_size=100000"), "batch_size")


@case("analyze-windows-100000", 9, "analyze --windows-per-task 100000 on a 115-step dataset", slow=True)
def _(ws):
    ckpt = ws.checkpoint("aed")
    ws.dataset()
    return _bounded(ws, ["analyze", ckpt, "--dataset", ws.path("ds"), "--windows-per-task", "100000",
                         "--no-figures", "--threads", "1"], "windows")


@case("train-features-batch-100000", 9, "train with features.batch_size=100000 on a 115-step dataset", slow=True)
def _(ws):
    return _bounded(ws, ws.train_args(ws.dataset(cache=False), "run", "features.batch_size=100000"), "batch_size")


# == 10: one MT interval, one flow-time shift ===============================================================
case("train-horizon-4-history-8-mt", 10, "train with model.horizon=4 (history 8) and MT on")(
    lambda ws: refused(ws.train_args(None, "run", "model.horizon=4"), ("horizon", "history")))
case("train-horizon-16-history-8-mt", 10, "train with model.horizon=16 (history 8) and MT on")(
    lambda ws: refused(ws.train_args(None, "run", "model.horizon=16"), ("horizon", "history")))
case("train-history-16-horizon-8-mt", 10, "train with model.history=16 (horizon 8) and MT on")(
    lambda ws: refused(ws.train_args(None, "run", "model.history=16"), ("horizon", "history")))
case("train-horizon-4-without-mt", 10, "train with model.horizon=4 and ablation=-MT (no MT: nothing to agree)")(
    lambda ws: works(train_cli(ws, None, "model.horizon=4", "ablation=-MT")))


def _shift_agrees(policy: str, *overrides: str):
    def run(ws: Workspace) -> Verdict:
        result = train_cli(ws, None, f"policy={policy}", *overrides)

        def agree() -> str | None:
            import torch

            from aed_rl.trainers import load_policy

            ckpt = ws.path("run") / "checkpoint.pt"
            trained = torch.load(ckpt, weights_only=True)["config"]["loss"]["tau_shift"]
            deployed = load_policy(ckpt).planner.shift
            return None if deployed == trained else f"trained with tau_shift={trained}, deployed with {deployed}"
        return either(result, agree, "tau_shift")
    return run


case("tau-shift-disagree", 10, "train with model.tau_shift=2 and loss.tau_shift=5")(
    _shift_agrees("aed", "model.tau_shift=2", "loss.tau_shift=5"))
case("tau-shift-loss-only", 10, "train with loss.tau_shift=3 (model's left at 5)")(
    _shift_agrees("aed", "loss.tau_shift=3"))
case("tau-shift-model-only", 10, "train with model.tau_shift=3 (loss's left at 5)")(
    _shift_agrees("aed", "model.tau_shift=3"))
case("tau-shift-baseline", 10, "train policy=flow_matching with loss.tau_shift=3")(
    _shift_agrees("flow_matching", "loss.tau_shift=3"))


# == 11: tracebacks and late checks ==========================================================================
def _checkpoint_argv(ws: Workspace, command: str, ckpt: Path) -> list:
    """What reads a checkpoint: ``train --resume``, ``eval`` or ``analyze``."""
    return {"resume": ws.train_args(None, "run", "optim.steps=5") + ["--resume"],
            "eval": ["eval", ckpt, "--tasks", "reach-v3", "--episodes", "1", "--no-progress"],
            "analyze": ["analyze", ckpt, "--no-figures"]}[command]


def _foreign(ckpt: Path) -> None:
    import torch

    torch.save({"weights": torch.zeros(3)}, ckpt)


CHECKPOINT_DAMAGE = {"random": random_bytes, "truncated": lambda p: truncate(p, 0.5),
                     "empty": lambda p: truncate(p, 0.0), "foreign": _foreign}


def _damaged_checkpoint(command: str, damage: Callable[[Path], None]):
    def run(ws: Workspace) -> Verdict:
        ckpt = ws.checkpoint("aed")
        damage(ckpt)
        return refused(_checkpoint_argv(ws, command, ckpt), "checkpoint.pt", watch=(ckpt,))
    return run


for _kind, _damage in CHECKPOINT_DAMAGE.items():
    for _command in ("resume", "eval", "analyze"):
        case(f"{_command}-{_kind}-checkpoint", 11, f"{'train --resume' if _command == 'resume' else _command} "
             f"on a {_kind} checkpoint.pt")(_damaged_checkpoint(_command, _damage))

case("eval-missing-checkpoint", 11, "eval a checkpoint path that does not exist")(
    lambda ws: refused(["eval", ws.path("run/checkpoint.pt"), "--tasks", "reach-v3", "--no-progress"],
                       "checkpoint.pt"))
case("analyze-missing-checkpoint", 11, "analyze a checkpoint path that does not exist")(
    lambda ws: refused(["analyze", ws.path("run/checkpoint.pt"), "--no-figures"], "checkpoint.pt"))


@case("eval-directory-as-checkpoint", 11, "eval the run directory instead of its checkpoint")
def _(ws):
    run_dir = ws.checkpoint("aed", run="my-run").parent
    return refused(["eval", run_dir, "--tasks", "reach-v3", "--no-progress"], "my-run")


@case("analyze-directory-as-checkpoint", 11, "analyze the run directory instead of its checkpoint")
def _(ws):
    run_dir = ws.checkpoint("aed", run="my-run").parent
    return refused(["analyze", run_dir, "--no-figures"], "my-run")


case("analyze-missing-dataset", 11, "analyze --dataset of a directory that does not exist")(
    lambda ws: refused(["analyze", ws.checkpoint("aed"), "--dataset", ws.path("nowhere"), "--no-figures"],
                       "nowhere"))


@case("eval-checkpoint-of-other-shapes", 11, "eval a checkpoint whose recorded model sizes do not fit its weights")
def _(ws):
    import torch

    ckpt = ws.checkpoint("aed")
    state = torch.load(ckpt, weights_only=True)
    state["deployment"]["model_config"]["layers"] = 3
    torch.save(state, ckpt)
    return refused(["eval", ckpt, "--tasks", "reach-v3", "--no-progress"], "checkpoint.pt")


_COLLECT = ["collect", "--tasks", "reacher-easy", "--episodes", "1", "--image-size", "8", "--workers", "1",
            "--no-progress"]


def _collect_argument(name: str, value: str, token=None):
    def run(ws: Workspace) -> Verdict:
        out = ws.path("ds")
        return refused(_with_argument(_COLLECT + ["--out", out], name, value), token or _arg(name), unwritten=(out,))
    return run


COLLECT_ARGUMENTS = [("episodes", "0"), ("episodes", "-2"), ("episodes", "abc"), ("image-size", "0"),
                     ("image-size", "-16"), ("image-size", "2.5"), ("max-steps", "0"), ("max-steps", "-5"),
                     ("post-success-steps", "-1"), ("workers", "0"), ("workers", "-1"), ("seed", "-1"),
                     ("action-noise", "-0.5"), ("action-noise", "nan"), ("action-noise", "inf")]
for _name, _value in COLLECT_ARGUMENTS:
    case(f"collect-{_name}-{_value}", 11, f"collect --{_name} {_value}")(_collect_argument(_name, _value))
case("collect-tasks-empty", 11, "collect --tasks ''")(_collect_argument("tasks", "", _arg("tasks")))
case("collect-tasks-unknown", 11, "collect --tasks reach-v9")(_collect_argument("tasks", "reach-v9", "reach-v9"))
case("collect-mixed-suites", 11, "collect --tasks reach-v3,point_mass-easy (two suites)")(
    _collect_argument("tasks", "reach-v3,point_mass-easy", "suite"))


@case("collect-out-is-a-file", 11, "collect --out naming an existing file")
def _(ws):
    target = ws.path("notes.txt")
    target.write_text("my notes")
    return refused(list(_COLLECT) + ["--out", target], "notes.txt", watch=(target,))


EVAL_ARGUMENTS = [("episodes", "0"), ("episodes", "-2"), ("workers", "0"), ("videos", "-1"), ("threads", "0"),
                  ("threads", "-1"), ("seed", "-1"), ("task-set-seed", "-1"), ("euler-steps", "0"),
                  ("execute-steps", "0"), ("execute-steps", "999")]
for _name, _value in EVAL_ARGUMENTS:
    case(f"eval-{_name}-{_value}", 11, f"eval --{_name} {_value}")(_eval_argument(_name, _value))
case("eval-tasks-unknown", 11, "eval --tasks reach-v9")(_eval_argument("tasks", "reach-v9", "reach-v9"))


@case("eval-out-is-a-file", 11, "eval --out naming an existing file")
def _(ws):
    target = ws.path("notes.txt")
    target.write_text("my notes")
    return refused(["eval", ws.checkpoint("aed"), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2",
                    "--out", target, "--no-progress"], "notes.txt", watch=(target,))


def _late_config(*overrides: str, token):
    def run(ws: Workspace) -> Verdict:
        ds = ws.dataset(cache=False)
        return refused(ws.train_args(ds, "run", *overrides), token, unwritten=(ds / "cache",))
    return run


case("train-vae-stages-9", 11, "train with vae.stages=9 on 16 px frames: refused before any stage runs")(
    _late_config("vae.stages=9", token="stages"))
case("train-vae-stages-5", 11, "train with vae.stages=5 on 16 px frames: refused before any stage runs")(
    _late_config("vae.stages=5", token="stages"))
case("train-target-stages-9", 11, "train with features.target_stages=9 on 16 px frames: refused before any stage")(
    _late_config("features.target_stages=9", token="stages"))
@case("train-dictionary-too-small", 11, "train with model.dictionary_size=2 (FAST cannot fit): refused before "
      "the VAE trains, no stage artefact left")
def _(ws):
    # the symbols FAST must fit depend on the data (known once it is quantised): the tokenizer stage refuses it,
    # first of the stages; only the cache's hash sidecar may be written by then
    ds = ws.dataset(cache=False)
    verdict = refused(ws.train_args(ds, "run", "model.dictionary_size=2"), "dictionary_size")
    stages = [p.name for p in (ds / "cache").glob("*") if p.is_dir()] if (ds / "cache").exists() else []
    if verdict.outcome is Outcome.CLEAR and stages:
        return Verdict(Outcome.UNCLEAR, f"refused, but only after writing the stages {stages}: {verdict.detail}")
    return verdict


def _tokenizer():
    import torch

    from aed_rl.modules import FASTActionTokenizer

    return FASTActionTokenizer.fit(torch.rand(300, 4) * 2 - 1, vocab_size=64, max_tokens=8)


def _empty_encode(shape: tuple[int, ...]):
    def run(ws: Workspace) -> Verdict:
        import torch

        tok = _tokenizer()

        def empty() -> str | None:
            ids, mask = tok.encode(torch.zeros(shape))
            expected = (*shape[:-1], ids.shape[-1])
            return None if tuple(ids.shape) == expected == tuple(mask.shape) else f"ids {tuple(ids.shape)}"
        verdict = expect_works(empty)
        said_empty = verdict.detail.startswith("ValueError") and "empty" in verdict.detail
        if verdict.outcome is Outcome.TRACEBACK and said_empty:  # a one-line refusal of the empty batch is fine too
            return Verdict(Outcome.CLEAR, verdict.detail)
        return verdict
    return run


case("tokenizer-encode-empty", 11, "FASTActionTokenizer.encode of an empty batch [0, d_f]")(_empty_encode((0, 4)))
case("tokenizer-encode-empty-intervals", 11, "FASTActionTokenizer.encode of an empty batch [0, V, d_f]")(
    _empty_encode((0, 4, 4)))


@case("tokenizer-fit-empty", 11, "FASTActionTokenizer.fit on no actions")
def _(ws):
    import torch

    from aed_rl.modules import FASTActionTokenizer

    return expect_error(lambda: FASTActionTokenizer.fit(torch.zeros(0, 4)), "shape")


def _model_and_batch(batch=(2,), dtype=None):
    """A tiny AED world model (MT predictor included) and a training-shaped batch of size ``batch``."""
    import torch
    from tensordict import TensorDict

    from aed_rl import keys as K
    from aed_rl.config import get_preset
    from aed_rl.modules import AEDWorldActionModel

    torch.manual_seed(0)
    cfg = get_preset("tiny")
    dims = dict(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, vocab_size=64, text_dim=12)
    model = AEDWorldActionModel.from_config(cfg, transition_dim=16, **dims)
    V, H, M, R, c = cfg.intervals, cfg.horizon, cfg.max_tokens, 6, 8
    g = torch.Generator().manual_seed(1)
    n = math.prod(batch)
    flat = TensorDict({
        K.HISTORY_LATENT_KEY: torch.randn(n, V + 1, R, c, generator=g),
        K.STATE_KEY: torch.randn(n, 5, generator=g),
        K.INSTRUCTION_EMBEDDING_KEY: torch.randn(n, 3, 12, generator=g),
        K.TOKEN_IDS_KEY: torch.randint(0, 64, (n, V, M), generator=g),
        K.TOKEN_MASK_KEY: torch.ones(n, V, M, dtype=torch.bool),
        K.ACTION_CHUNK_KEY: torch.randn(n, H, 4, generator=g),
        K.FUTURE_LATENT_KEY: torch.randn(n, V, R, c, generator=g),
        K.TRANSITION_FEATURES_KEY: torch.randn(n, V + 1, 2, 16, generator=g),
    }, batch_size=[n])
    if dtype is not None:
        flat = flat.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
    return model, flat.reshape(*batch) if batch else flat[0]


@case("model-float64-input", 11, "AEDWorldActionModel forward on float64 inputs: one clear error (or it works)")
def _(ws):
    import torch

    from aed_rl.objectives import LossConfig, make_aed_loss

    model, batch = _model_and_batch(dtype=torch.float64)
    loss = make_aed_loss(model, LossConfig())
    verdict = expect_error(lambda: loss(batch), ("float64", "dtype", "double"), errors=(ValueError, TypeError))
    if verdict.outcome is Outcome.SILENT:
        return Verdict(Outcome.CLEAR, "works on float64")
    return verdict


@case("model-float-token-ids", 11, "AEDWorldActionModel forward with float token ids: one clear error")
def _(ws):
    from aed_rl import keys as K
    from aed_rl.objectives import LossConfig, make_aed_loss

    model, batch = _model_and_batch()
    batch.set(K.TOKEN_IDS_KEY, batch.get(K.TOKEN_IDS_KEY).float())
    return expect_error(lambda: make_aed_loss(model, LossConfig())(batch), ("token", "ids"),
                        errors=(ValueError, TypeError))


@case("model-int-token-mask", 11, "AEDWorldActionModel forward with an int64 token mask: one clear error "
      "(or it works)")
def _(ws):
    from aed_rl import keys as K
    from aed_rl.objectives import LossConfig, make_aed_loss

    model, batch = _model_and_batch()
    batch.set(K.TOKEN_MASK_KEY, batch.get(K.TOKEN_MASK_KEY).long())
    verdict = expect_error(lambda: make_aed_loss(model, LossConfig())(batch), "mask", errors=(ValueError, TypeError))
    return Verdict(Outcome.CLEAR, "works") if verdict.outcome is Outcome.SILENT else verdict


def _module_argument(build: Callable[[], object], token: str):
    return lambda ws: expect_error(build, token)


def _dictionary(**kw):
    from aed_rl.modules import ActionExperienceDictionary

    return ActionExperienceDictionary(**{"num_entries": 64, "dim": 32, "intervals": 4, **kw})


def _aggregator(intervals):
    from aed_rl.modules import HistoryActionAggregator

    return HistoryActionAggregator([True, True, True, False], intervals)


for _kw in ({"num_entries": 0}, {"num_entries": -1}, {"dim": 0}, {"intervals": 0}):
    (_key, _value), = _kw.items()
    case(f"dictionary-{_key}-{_value}", 11, f"ActionExperienceDictionary({_key}={_value})")(
        _module_argument(lambda kw=_kw: _dictionary(**kw), _key))
for _value in (0, -2):
    case(f"aggregator-intervals-{_value}", 11, f"HistoryActionAggregator(intervals={_value})")(
        _module_argument(lambda v=_value: _aggregator(v), "intervals"))


# == 12: aed-rl eval --resume ================================================================================
def _interrupted_eval(ws: Workspace, episodes: int = 2) -> tuple[Path, list]:
    """``(checkpoint, eval argv)`` with ``<run>/eval`` holding an evaluation interrupted after its first episode.

    Sequential (``--envs 1``): a batched evaluation reruns an unfinished task from its first episode, so
    that its records equal an uninterrupted run's (``tests/collectors/test_evaluation.py``)."""
    ckpt = ws.checkpoint("aed")
    out = ws.path("run") / "eval"
    argv = ["eval", ckpt, "--tasks", "reach-v3", "--episodes", str(episodes), "--max-steps", "2", "--out", out,
            "--no-progress", "--envs", "1"]
    run_cli(argv)
    log = out / "episodes.jsonl"
    settings, first = log.read_text().splitlines()[:2]
    entry = json.loads(first)
    entry["record"]["length"] = 1  # marks the finished episode: a rerun of it would log length 2
    log.write_text(f"{settings}\n{json.dumps(entry)}\n")  # what an interruption after one episode leaves
    for name in ("results.json", "results.md"):
        (out / name).unlink(missing_ok=True)
    return ckpt, argv


def _logged(ws: Workspace) -> list[dict]:
    log = ws.path("run") / "eval" / "episodes.jsonl"
    return [json.loads(line)["record"] for line in log.read_text().splitlines()[1:]] if log.exists() else []


@case("eval-resume-finishes-interrupted", 12, "eval --resume of an interrupted evaluation keeps its episodes",
      slow=True)
def _(ws):
    ckpt, argv = _interrupted_eval(ws)
    first = _logged(ws)[0]

    def kept() -> str | None:
        records = _logged(ws)
        if not records or records[0] != first or len(records) != 2:
            return f"log holds {[(r['task'], r['episode']) for r in records]}"
        return None
    return works(run_cli(argv + ["--resume"]), kept)


@case("eval-rerun-keeps-interrupted", 12, "eval (no --resume) into an interrupted evaluation's directory: its "
      "finished episodes are not wiped", slow=True)
def _(ws):
    ckpt, argv = _interrupted_eval(ws)
    first = _logged(ws)[0]
    run = run_cli(argv)
    if first not in _logged(ws):
        return Verdict(Outcome.LOST, f"the finished episode was wiped (exit {run.code})")
    return either(run, lambda: None, "resume")


@case("eval-resume-other-seed", 12, "eval --resume with another --seed than the interrupted evaluation", slow=True)
def _(ws):
    ckpt, argv = _interrupted_eval(ws)
    before = snapshot(ws.path("run") / "eval" / "episodes.jsonl")
    return _after(judge_refusal(run_cli(argv + ["--resume", "--seed", "7"]), "seed"), before)


@case("eval-resume-nothing-to-resume", 12, "eval --resume with no earlier evaluation: starts one (or says so)",
      slow=True)
def _(ws):
    ckpt = ws.checkpoint("aed")
    run = run_cli(["eval", ckpt, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2", "--no-progress",
                   "--resume"])
    return either(run, lambda: None, "episodes.jsonl")


@case("eval-resume-complete", 12, "eval --resume of a finished evaluation runs no episode again", slow=True)
def _(ws):
    ckpt = ws.checkpoint("aed")
    out = ws.path("run") / "eval"
    argv = ["eval", ckpt, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2", "--out", out,
            "--no-progress"]
    run_cli(argv)
    before = _logged(ws)
    return works(run_cli(argv + ["--resume"]), lambda: None if _logged(ws) == before
                 else f"log {before} became {_logged(ws)}")


@case("evaluate-api-resume", 12, "evaluate(resume=True) skips the logged episodes (API)")
def _(ws):
    from aed_rl.collectors import make_expert
    from aed_rl.collectors.evaluation import evaluate

    out = ws.path("eval")
    # sequential: a batched evaluation reruns an unfinished task whole (see _interrupted_eval)
    kw = dict(max_steps=3, progress=False, env_kwargs={"image_size": 8}, out_dir=out, envs=1)

    def resumed() -> str | None:
        evaluate(make_expert, "point_mass-easy", 2, **kw)
        log = out / "episodes.jsonl"
        lines = log.read_text().splitlines(keepends=True)
        log.write_text("".join(lines[:-1]))  # interrupted before its last episode was logged
        again = evaluate(make_expert, "point_mass-easy", 2, resume=True, **kw)
        if log.read_text().splitlines(keepends=True)[:-1] != lines[:-1]:
            return "the logged episodes were rewritten"
        return None if again["tasks"]["point_mass-easy"]["episodes"] == 2 else "wrong episode count"
    return expect_works(resumed)


# == 13: policies without InitTracker =========================================================================
def _auto_reset(policy_kind: str, init_tracker: bool):
    def run(ws: Workspace) -> Verdict:
        from torchrl.envs import InitTracker, TransformedEnv

        from aed_rl import keys as K
        from aed_rl.collectors import make_env
        from aed_rl.trainers import load_policy

        policy = load_policy(ws.checkpoint(policy_kind))
        env = make_env("reach-v3", image_size=16, max_steps=3)
        if init_tracker:
            env = TransformedEnv(env, InitTracker())

        def restarted() -> str | None:
            import torch

            try:
                with torch.no_grad():
                    rollout = env.rollout(7, policy, break_when_any_done=False)
            except ValueError as err:  # refused: the policy needs is_init
                if "InitTracker" in str(err) or "is_init" in str(err):
                    return None
                raise
            done = rollout.get(("next", "done")).reshape(-1)
            first = int(done.nonzero()[0]) + 1  # the auto-reset episode's first step
            plan_step = int(rollout.get(K.PLAN_STEP_KEY)[first])
            wrong = [] if plan_step == 0 else [f"plan step {plan_step}"]
            if K.HISTORY_ACTION_KEY in rollout.keys(include_nested=True):
                if rollout.get(K.HISTORY_ACTION_KEY)[first].abs().sum() != 0:
                    wrong.append("a non-empty action history")
            return f"after the auto-reset the policy went on with {' and '.join(wrong)}" if wrong else None
        try:
            return expect_works(restarted)
        finally:
            env.close()
    return run


case("aed-policy-auto-reset-no-init-tracker", 13, "AEDPolicy in env.rollout(break_when_any_done=False) without "
     "InitTracker", slow=True)(_auto_reset("aed", False))
case("chunk-policy-auto-reset-no-init-tracker", 13, "a flow-matching ChunkPolicy after an auto-reset without "
     "InitTracker", slow=True)(_auto_reset("flow_matching", False))
case("aed-policy-auto-reset-with-init-tracker", 13, "AEDPolicy after an auto-reset with InitTracker starts afresh",
     slow=True)(_auto_reset("aed", True))


# == 14: TorchRL's loss contracts ===========================================================================
def _stand_in_fm(**kw):
    """FlowMatchingLoss over a linear velocity model (any leading dims), and a batch maker."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from aed_rl import keys as K
    from aed_rl.objectives import FlowMatchingLoss

    class Velocity(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.v = torch.nn.Linear(3, 3), torch.nn.Linear(5, 5)

        def forward(self, noisy_action, noisy_latent):
            return self.a(noisy_action), self.v(noisy_latent)

    torch.manual_seed(0)
    model = TensorDictModule(Velocity(), in_keys=[K.NOISY_ACTION_KEY, K.NOISY_LATENT_KEY],
                             out_keys=[K.ACTION_VELOCITY_KEY, K.VIDEO_VELOCITY_KEY])

    def batch(*shape):
        g = torch.Generator().manual_seed(2)
        return TensorDict({K.ACTION_CHUNK_KEY: torch.randn(*shape, 8, 3, generator=g),
                           K.FUTURE_LATENT_KEY: torch.randn(*shape, 2, 6, 5, generator=g)}, batch_size=list(shape))
    return FlowMatchingLoss(model, **kw), batch


def _per_sample_fm(td, key_clean, key_noisy, key_tau, key_velocity, event_dims):
    """Hand-computed per-sample FM loss from what the loss wrote into ``td``: ``mean ||v - (eps - x)||^2``."""
    x, noisy, tau, v = (td.get(k) for k in (key_clean, key_noisy, key_tau, key_velocity))
    tau_b = tau.reshape(*tau.shape, *(1,) * event_dims)
    eps = (noisy - (1 - tau_b) * x) / tau_b
    return (v - (eps - x)).pow(2).flatten(tau.ndim).mean(-1)


def _reduction(mode: str):
    def run(ws: Workspace) -> Verdict:
        import torch

        from aed_rl import keys as K

        def semantics() -> str | None:
            loss, batch = _stand_in_fm(reduction=mode)
            td = batch(4)
            out = loss(td)
            per = _per_sample_fm(td, K.ACTION_CHUNK_KEY, K.NOISY_ACTION_KEY, K.ACTION_TAU_KEY,
                                 K.ACTION_VELOCITY_KEY, 2)
            expected = {"none": per, "sum": per.sum(), "mean": per.mean()}[mode]
            got = out.get("loss_action_fm")
            if got.shape != expected.shape or not torch.allclose(got, expected, atol=1e-4):
                return f"loss_action_fm {got.detach()} (shape {tuple(got.shape)}), expected {expected.detach()}"
            return None
        return expect_works(semantics)
    return run


for _mode in ("none", "sum", "mean"):
    case(f"flow-matching-reduction-{_mode}", 14, f"FlowMatchingLoss(reduction={_mode!r}) gives TorchRL's "
         "per-sample semantics")(_reduction(_mode))


def _loss_and_batch(loss_kind: str):
    """``(loss, batch [4])``: the stand-in flow-matching loss, or the AED loss over the tiny model."""
    if loss_kind == "flow_matching":
        loss, make = _stand_in_fm()
        return loss, make(4)
    from aed_rl.objectives import LossConfig, make_aed_loss

    model, td = _model_and_batch((4,))
    return make_aed_loss(model, LossConfig()), td


def _mask_ignored(loss_kind: str):
    def run(ws: Workspace) -> Verdict:
        import torch

        def excluded() -> str | None:
            loss, td = _loss_and_batch(loss_kind)
            mask = torch.tensor([True, True, False, False])
            results = []
            for fill in (0.0, 1e3):
                data = td.clone()
                for key in data.keys(include_nested=True, leaves_only=True):
                    value = data.get(key)
                    if value.is_floating_point():
                        value[~mask] = fill  # the padded rows' content must not matter
                data.set(("collector", "mask"), mask)
                torch.manual_seed(5)
                results.append(float(loss(data).get("loss_action_fm").detach()))
            return None if math.isclose(*results, rel_tol=1e-5) else f"masked rows change the loss: {results}"
        return expect_works(excluded)
    return run


case("flow-matching-collector-mask", 14, "FlowMatchingLoss leaves rows with ('collector', 'mask') False out")(
    _mask_ignored("flow_matching"))
case("aed-loss-collector-mask", 14, "AEDLoss leaves rows with ('collector', 'mask') False out")(
    _mask_ignored("aed"))


def _select_out_keys(loss_kind: str):
    def run(ws: Workspace) -> Verdict:
        def selected() -> str | None:
            loss, td = _loss_and_batch(loss_kind)
            loss.select_out_keys("loss_action_fm")
            keys = sorted(map(str, loss(td).keys()))
            return None if keys == ["loss_action_fm"] else f"output keys {keys}"
        return expect_works(selected)
    return run


case("flow-matching-select-out-keys", 14, "FlowMatchingLoss.select_out_keys('loss_action_fm')")(
    _select_out_keys("flow_matching"))
case("aed-loss-select-out-keys", 14, "AEDLoss.select_out_keys('loss_action_fm')")(_select_out_keys("aed"))


def _reset_parameters(loss_kind: str):
    def run(ws: Workspace) -> Verdict:
        import torch

        def reset() -> str | None:
            from aed_rl.objectives import LossConfig, make_aed_loss

            model, _ = _model_and_batch()
            loss = make_aed_loss(model, LossConfig())
            if loss_kind == "flow_matching":
                loss = loss.flow_matching
            elif loss_kind == "transition":
                loss = loss.transition
            params = [p for p in loss.parameters() if p.requires_grad]
            with torch.no_grad():
                for p in params:
                    p.add_(torch.randn_like(p) + 3.0)  # off any initial value
            before = [p.detach().clone() for p in params]
            loss.reset_parameters_recursive()
            untouched = sum(torch.equal(p, b) for p, b in zip(params, before))
            return None if untouched == 0 else f"{untouched} of {len(params)} learned tensors were not reset"
        return expect_works(reset)
    return run


for _kind in ("aed", "flow_matching", "transition"):
    case(f"{_kind}-loss-reset-parameters", 14, f"reset_parameters_recursive() of the {_kind} loss resets every "
         "learned tensor")(_reset_parameters(_kind))


def _batch_shape(loss_kind: str, shape: tuple[int, ...]):
    def run(ws: Workspace) -> Verdict:
        import torch

        def matches_flat() -> str | None:
            if loss_kind == "flow_matching":
                loss, make = _stand_in_fm()
                td, flat = make(*shape), make(max(math.prod(shape), 1))
                if not shape:
                    flat = make(1)
            else:
                from aed_rl.objectives import LossConfig, make_aed_loss

                model, td = _model_and_batch(shape)
                _, flat = _model_and_batch((max(math.prod(shape), 1),))
                loss = make_aed_loss(model, LossConfig(interval_sampler="fixed", fixed_start=0, fixed_span=2))
            torch.manual_seed(3)
            got = loss(td)
            torch.manual_seed(3)
            want = loss(flat)
            a, b = (float(out.get("loss_action_fm").detach()) for out in (got, want))
            return None if math.isclose(a, b, rel_tol=1e-4) else f"loss {a} on {list(shape)}, {b} flattened"
        return expect_works(matches_flat)
    return run


case("flow-matching-batch-unbatched", 14, "FlowMatchingLoss on an unbatched tensordict (batch [])")(
    _batch_shape("flow_matching", ()))
case("flow-matching-batch-2x3", 14, "FlowMatchingLoss on a batch [2, 3] equals the flattened [6]")(
    _batch_shape("flow_matching", (2, 3)))
case("aed-loss-batch-2x3", 14, "AEDLoss (real model, MT on) on a batch [2, 3] equals the flattened [6]")(
    _batch_shape("aed", (2, 3)))
case("aed-loss-batch-unbatched", 14, "AEDLoss (real model) on an unbatched tensordict (batch [])")(
    _batch_shape("aed", ()))


@case("transition-loss-batch-2x3", 14, "MotionAwareTransitionLoss on a batch [2, 3] (stand-in predictor)")
def _(ws):
    import torch
    from tensordict import TensorDict

    from aed_rl import keys as K
    from aed_rl.objectives import MotionAwareTransitionLoss
    from aed_rl.objectives.interval_samplers import make_interval_sampler

    class Predictor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.proj = torch.nn.Linear(4, 6)

        def forward(self, h, u, u_valid):
            w = u_valid.unsqueeze(-1).float()
            return h * 0 + self.proj((u * w).sum(1) / w.sum(1)).unsqueeze(1)

    def agrees() -> str | None:
        loss = MotionAwareTransitionLoss(Predictor(), interval_sampler=make_interval_sampler("fixed", start=0,
                                                                                             span=2))
        g = torch.Generator().manual_seed(0)
        flat = TensorDict({K.TRANSITION_FEATURES_KEY: torch.randn(6, 5, 2, 6, generator=g),
                           K.ACTION_HIDDEN_KEY: torch.randn(6, 8, 4, generator=g)}, [6])
        a, b = (float(loss(td)["loss_transition"].detach()) for td in (flat.reshape(2, 3), flat))
        return None if math.isclose(a, b, rel_tol=1e-5) else f"{a} on [2, 3], {b} flattened"
    return expect_works(agrees)


# == 15: exploration type DETERMINISTIC ======================================================================
def _policy_actions(ws: Workspace, kind: str, exploration: str) -> Callable[[], str | None]:
    def check() -> str | None:
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        from aed_rl.trainers import load_policy

        policy = load_policy(ws.checkpoint(kind))
        g = torch.Generator().manual_seed(0)
        td = TensorDict({("observation", "image"): torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8,
                                                                 generator=g),
                         ("observation", "state"): torch.randn(2, 7, generator=g),
                         "language_instruction": ["Do task 0.", "Do task 1."]}, [2])
        actions = []
        for seed in (1, 2):
            policy.reset()
            torch.manual_seed(seed)
            with set_exploration_type(getattr(ExplorationType, exploration)):
                actions.append(policy(td.clone())["action"])
        same = torch.equal(*actions)
        if exploration == "DETERMINISTIC":
            return None if same else "two seeds gave different actions under DETERMINISTIC"
        return None if not same else "two seeds gave identical actions under RANDOM"
    return check


for _kind in ("aed", "flow_matching"):
    case(f"{_kind}-deterministic-exploration", 15, f"the {_kind} policy under set_exploration_type(DETERMINISTIC): "
         "identical actions from any seed")(lambda ws, k=_kind: expect_works(_policy_actions(ws, k, "DETERMINISTIC")))
case("aed-random-exploration", 15, "the AED policy under RANDOM exploration still samples (seeds differ)")(
    lambda ws: expect_works(_policy_actions(ws, "aed", "RANDOM")))


# == 0: what already behaves well ===========================================================================
case("manifest-inconsistent-episodes", 0, "train on a manifest whose episodes do not cover num_steps")(
    _manifest_case(lambda ds: edit_manifest(ds, num_steps=200), "num_steps"))
case("manifest-missing", 0, "train on a directory without manifest.json (an interrupted collection)")(
    _manifest_case(lambda ds: (ds / "manifest.json").unlink(), "manifest.json"))
case("manifest-not-json", 0, "train on a dataset whose manifest.json is not JSON")(
    _manifest_case(lambda ds: (ds / "manifest.json").write_text("{oops"), "manifest.json"))
case("manifest-foreign-format", 0, "train on a directory whose manifest.json is someone else's")(
    _manifest_case(lambda ds: edit_manifest(ds, format="lerobot"), "format"))
case("manifest-unknown-field", 0, "train on a manifest with an unknown field")(
    _manifest_case(lambda ds: edit_manifest(ds, colour="red"), "colour"))
case("manifest-instruction-count", 0, "train on a manifest with fewer instructions than tasks")(
    _manifest_case(lambda ds: edit_manifest(ds, instructions=["one"]), "instructions"))


class _Payload:
    """A pickle that would create ``marker`` when loaded."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({self.marker!r}, 'w').write('ran')",))


def _malicious(command: str):
    def run(ws: Workspace) -> Verdict:
        ckpt = ws.checkpoint("aed")
        marker = ws.path("code-ran")
        with open(ckpt, "wb") as f:
            pickle.dump({"format": "aed_rl.checkpoint", "model": _Payload(str(marker))}, f)
        verdict = refused(_checkpoint_argv(ws, command, ckpt), "checkpoint.pt")
        if marker.exists():
            return Verdict(Outcome.LOST, f"the pickled code ran ({verdict.detail})")
        return verdict
    return run


for _command in ("resume", "eval", "analyze"):
    case(f"{_command}-malicious-pickle", 0, f"{_command} of a pickled checkpoint whose code would run on load")(
        _malicious(_command))

case("config-key-typo", 0, "train with optim.lrr=1e-3: exit 2 with the valid keys")(
    lambda ws: refused(ws.train_args(None, "run", "optim.lrr=1e-3"), "lrr", "lr"))
case("config-section-typo", 0, "train with optimm.lr=1e-3")(
    lambda ws: refused(ws.train_args(None, "run", "optimm.lr=1e-3"), "optimm"))
case("config-value-type", 0, "train with optim.steps=many")(
    lambda ws: refused(ws.train_args(None, "run", "optim.steps=many"), "steps"))
case("config-batch-zero", 0, "train with optim.batch_size=0")(
    lambda ws: refused(ws.train_args(None, "run", "optim.batch_size=0"), "batch_size"))


@case("config-file-unknown-key", 0, "train --config of a TOML file with an unknown key")
def _(ws):
    path = ws.path("x.toml")
    path.write_text("[optim]\nstepz = 3\n")
    return refused(ws.train_args() + ["--config", path], "stepz")


@case("config-file-invalid-toml", 0, "train --config of a file that is not TOML")
def _(ws):
    path = ws.path("x.toml")
    path.write_text("[optim\nsteps = 3\n")
    return refused(ws.train_args() + ["--config", path], "x.toml")


case("config-file-missing", 0, "train --config of a file that does not exist")(
    lambda ws: refused(ws.train_args() + ["--config", ws.path("none.toml")], "none.toml"))
case("train-no-dataset", 0, "train without dataset=")(
    lambda ws: refused(["train", *TINY, f"run_dir={ws.path('run')}"], "dataset"))
case("train-missing-dataset", 0, "train with dataset= a directory that does not exist")(
    lambda ws: refused(ws.train_args(ws.path("nowhere")), "nowhere"))


@case("evaluate-raising-env", 0, "evaluate with an env that raises: a failed episode with its reason, the rest runs")
def _(ws):
    from aed_rl.collectors import make_env, make_expert
    from aed_rl.collectors.evaluation import evaluate

    calls = []

    def factory(task, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("mujoco.FatalError: simulated instability")
        return make_env(task, **kw)

    def recorded() -> str | None:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = evaluate(make_expert, "point_mass-easy", 2, max_steps=3, progress=False,
                           env_kwargs={"image_size": 8}, env_factory=factory)
        errors = [r["error"] for r in out["records"]]
        return None if errors[0] and "instability" in errors[0] and errors[1] is None else f"errors {errors}"
    return expect_works(recorded)


class _Interrupted(BaseException):
    """What a Ctrl-C right after a checkpoint save raises."""


@case("resume-identical-losses", 0, "train 6 steps vs interrupted after the step-3 checkpoint then --resume: "
      "the same weights, bit for bit")
def _(ws):
    import torch

    import aed_rl.trainers.trainer as trainer

    ds = ws.dataset()
    whole = train_cli(ws, ds, "optim.steps=6", run="whole")
    save = trainer.save_checkpoint

    def save_then_stop(path, **kw):
        save(path, **kw)
        if kw["step"] == 3:
            raise _Interrupted

    trainer.save_checkpoint = save_then_stop
    try:
        try:
            run_cli(ws.train_args(ds, "parts", "optim.steps=6", "checkpoint_every=3"))
        except _Interrupted:
            pass
    finally:
        trainer.save_checkpoint = save
    resumed = train_cli(ws, ds, "optim.steps=6", "checkpoint_every=3", run="parts", resume=True)

    def identical() -> str | None:
        a = torch.load(ws.path("whole") / "checkpoint.pt", weights_only=True)["model"]
        b = torch.load(ws.path("parts") / "checkpoint.pt", weights_only=True)["model"]
        return None if whole.code == 0 and all(torch.equal(a[k], b[k]) for k in a) else "weights differ"
    return works(resumed, identical)
