"""aed-rl experiment --launcher local --jobs N / --launcher submitit: the sequential path's runs and report from
worker processes and submitit jobs, a failed run reported while the others go on, refusals before any work."""
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import pytest
import torch

from aed_rl import experiments as ex
from aed_rl.cli import main
from aed_rl.trainers import load_checkpoint
from tests.test_experiment import _make_experiment

CORES = len(os.sched_getaffinity(0))
two_cores = pytest.mark.skipif(CORES < 2, reason="--jobs 2 needs two usable cores")


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """One output root for the module: the dataset is collected once and shared (runs are keyed apart)."""
    return tmp_path_factory.mktemp("launchers")


def _experiment(out: Path, name: str, variants: str, *flags: str) -> tuple[int, dict]:
    """``aed-rl experiment`` of :func:`_make_experiment`'s tiny experiment with ``variants`` and ``flags``:
    (its exit code, its results.json)."""
    path = _make_experiment(out, name, variants)
    code = main(["experiment", str(path), "--out", str(out), "--no-progress", *flags])
    return code, json.loads((out / name / "results.json").read_text())


def _without_timings(results: dict) -> dict:
    """``results.json``'s variants with the wall times, which differ run to run, left out."""
    variants = json.loads(json.dumps(results["variants"]))
    for variant in variants.values():
        for run in variant["runs"]:
            del run["train_seconds"], run["eval_seconds"]
    return variants


@pytest.mark.slow
@pytest.mark.render
@two_cores
def test_two_worker_processes_give_the_sequential_runs_and_report_and_a_failed_run_stops_no_other(out, capsys):
    # "broken" and "other eval" differ from full in their evaluation only: one worker runs full's run directory's
    # three runs in turn, while the other trains -MT. broken's evaluation, on another suite's task (state size
    # 4, not reacher's 6), fails; "other eval" runs after it all the same
    variants = ('full = []\n"-MT" = ["ablation=-MT"]\nbroken = ["eval.tasks=[\\"point_mass-easy\\"]"]\n'
                '"other eval" = ["eval.max_steps=4"]')
    code, sequential = _experiment(out, "tiny", variants, "--only", "full", "--only=-MT")
    assert code == 0
    runs = ex.plan_runs(ex.load_experiment(out / "tiny.toml"), out)[:2]
    weights = [load_checkpoint(run.checkpoint)["model"] for run in runs]
    records = [json.loads((run.eval_dir / "results.json").read_text())["records"] for run in runs]
    full_run, ablated_run = runs
    shutil.rmtree(full_run.cfg.run_dir)  # trained again from scratch in a one-thread worker process
    shutil.rmtree(ablated_run.eval_dir)  # its checkpoint is reused, as the sequential path reuses it

    code, results = _experiment(out, "tiny", variants, "--launcher", "local", "--jobs", "2")
    assert code == 1 and "1 run(s) failed: broken (seed 0)" in capsys.readouterr().err
    parallel, sequential = _without_timings(results), _without_timings(sequential)
    assert [parallel[v] for v in ("full", "-MT")] == [sequential[v] for v in ("full", "-MT")]  # the same run keys
    for run, before, episodes in zip(runs, weights, records):  # full: one thread, one seed, the same weights
        after = load_checkpoint(run.checkpoint)["model"]
        assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
        assert json.loads((run.eval_dir / "results.json").read_text())["records"] == episodes
    logs = [(out / "logs" / f"{Path(run.cfg.run_dir).name}.log").read_text() for run in runs]
    assert "trained 2 steps" in logs[0] and f"{ablated_run.checkpoint} is trained (2 steps): reused" in logs[1]

    full, broken, other = (parallel[v]["runs"][0] for v in ("full", "broken", "other eval"))
    assert broken["status"] == "failed" and other["status"] == "evaluated" and other["episodes"] == 1
    assert broken["run_dir"] == other["run_dir"] == full["run_dir"] and broken["steps"] == 2
    assert broken["error"].startswith("PolicyMismatch: evaluate: the policy was trained with state size 6")
    assert "| broken | 0 | failed: PolicyMismatch" in (out / "tiny" / "results.md").read_text()


@pytest.mark.slow
@pytest.mark.render
def test_the_submitit_launcher_runs_a_job_through_submitits_local_executor(out):
    pytest.importorskip("submitit")
    code, results = _experiment(out, "submitted", 'full = ["optim.lr=3e-4"]', "--launcher", "submitit",
                                "--submitit-cluster", "local", "--slurm-cpus", "1", "--slurm-time", "10")
    assert code == 0
    (run,) = results["variants"]["full"]["runs"]
    assert run["status"] == "evaluated" and run["steps"] == 2
    assert load_checkpoint(Path(run["run_dir"]) / "checkpoint.pt")["step"] == 2
    (log,) = (out / "logs").glob("*_0_log.err")  # the job's progress notes (logging: stderr), in submitit's folder
    assert "trained 2 steps" in log.read_text()


def test_more_jobs_than_usable_cores_are_refused_before_anything_runs(tmp_path, capsys):
    path = _make_experiment(tmp_path, "tiny")
    flags = ["--out", str(tmp_path / "out"), "--launcher", "local", "--jobs", str(CORES + 1)]
    assert main(["experiment", str(path), *flags]) == 2
    assert f"--jobs {CORES + 1} is more than the {CORES} cores" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--slurm-time", "5"]) == 2
    assert "--slurm-time: settings of --launcher submitit" in capsys.readouterr().err


def test_the_submitit_launcher_without_submitit_is_refused_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "submitit", None)  # `import submitit` raises ImportError
    path = _make_experiment(tmp_path, "tiny")
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--launcher", "submitit"]) == 2
    err = capsys.readouterr().err
    assert "needs the submitit package" in err and "pip install 'aed-rl[cluster]'" in err
    assert not (tmp_path / "out").exists()


class _ReportGPU:
    """A task writing the ``CUDA_VISIBLE_DEVICES`` its worker process sees into ``<root>/<name>``."""

    size = 1

    def __init__(self, root: Path, name: str) -> None:
        self.root, self.name, self.label = root, name, name

    def __call__(self, threads: int) -> list[str | None]:
        (self.root / self.name).write_text(os.environ.get("CUDA_VISIBLE_DEVICES", "unset"))
        return [None]


@pytest.mark.slow
@two_cores
def test_each_local_worker_slot_sees_one_gpu_of_the_machines(tmp_path, monkeypatch):
    from aed_rl.experiments import launchers

    monkeypatch.setattr(launchers, "visible_gpus", lambda: ["3", "5"])  # as on a machine with GPUs 3 and 5
    tasks = [_ReportGPU(tmp_path, f"task{i}") for i in range(3)]
    assert launchers.LocalLauncher(2, tmp_path / "logs").launch(tasks) == [[None]] * 3
    seen = [(tmp_path / f"task{i}").read_text() for i in range(3)]
    assert sorted(seen[:2]) == ["3", "5"] and seen[2] in ("3", "5")  # the third takes the slot freed first


@pytest.mark.slow
@pytest.mark.render
def test_a_preempted_submitit_job_is_requeued_and_resumes_its_run_from_its_checkpoint(out):
    submitit = pytest.importorskip("submitit")
    from aed_rl.experiments.launchers import SubmititLauncher
    from aed_rl.experiments.running import _RunGroup

    path = _make_experiment(out, "preempted", 'full = ["optim.steps=40", "checkpoint_every=5"]')
    (run,) = ex.plan_runs(ex.load_experiment(path), out)
    ex.collect_dataset(run.data, out, progress=False)
    task = _RunGroup((run,), out, ())
    delayed = task.checkpoint(1)  # what submitit pickles again for the requeued job: this task, same threads
    assert isinstance(delayed, submitit.helpers.DelayedSubmission) and delayed.function == task
    assert delayed.args == (1,)

    launcher = SubmititLauncher(out / "preempted-logs", cluster="local", cpus_per_task=1, time_minutes=10)
    job = launcher.executor.submit(task, 1)
    checkpoint, step = Path(run.checkpoint), 0
    for _ in range(6000):  # until the job has saved its first checkpoint (polled every 0.05 s, at most 5 min)
        if checkpoint.exists():
            step = load_checkpoint(checkpoint)["step"]
            if 0 < step < 40:
                break
        assert job.state not in ("FINISHED", "INTERRUPTED"), "the job ended before it could be preempted"
        time.sleep(0.05)
    # SLURM's preemption signal (submitit's SIGUSR2) to the job's process: the child of submitit's local controller
    controller = job._process.pid
    (worker,) = Path(f"/proc/{controller}/task/{controller}/children").read_text().split()
    os.kill(int(worker), submitit.JobEnvironment._usr_sig())
    assert job.result() == [None]
    assert load_checkpoint(checkpoint)["step"] == 40 and (run.eval_dir / "results.json").exists()
    log = Path(job.paths.stderr).read_text()
    resumed = re.search(r"resuming \S+ at step (\d+)/40", log)
    assert "Caught signal SIGUSR2" in log and resumed and int(resumed.group(1)) >= step


def test_an_exit_that_cleanup_code_turns_into_an_error_still_exits_the_job(out, monkeypatch):
    # submitit's requeue exits from its signal handler wherever the job is; a `finally` on the way out that
    # fails in turn must not turn the requeue into a failed run
    from aed_rl.experiments import running

    def preempted(*args):
        try:
            raise SystemExit(3)  # what submitit's local requeue raises
        finally:
            raise RuntimeError("cleanup failed while exiting")

    def failing(*args):
        raise RuntimeError("a real error")

    (run,) = ex.plan_runs(ex.load_experiment(_make_experiment(out, "exiting", "full = []")), out)
    monkeypatch.setattr(running, "_execute", preempted)
    with pytest.raises(SystemExit) as exited:
        running._RunGroup((run,), out, ())(1)
    assert exited.value.code == 3
    monkeypatch.setattr(running, "_execute", failing)
    assert running._RunGroup((run,), out, ())(1) == ["RuntimeError: a real error"]
