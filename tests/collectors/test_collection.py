import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from aed_rl.cli import main
from aed_rl.collectors import collect_demonstrations, resolve_tasks
from aed_rl.data import DemonstrationDataset, WindowSampler
from aed_rl.keys import ACTION_CHUNK_KEY, HISTORY_IMAGE_KEY, IMAGE_KEY, SUCCESS_KEY


@pytest.mark.slow
@pytest.mark.render
def test_metaworld_collection_end_to_end(tmp_path):
    report = collect_demonstrations(["reach-v3", "button-press-topdown-v3"], 2, tmp_path / "ds", image_size=16,
                                    post_success_steps=3, workers=2, progress=False)
    ds = DemonstrationDataset(tmp_path / "ds")
    m = ds.manifest
    assert report.attempted == {"reach-v3": 2, "button-press-topdown-v3": 2}
    assert m.expert_success["reach-v3"]["succeeded"] == report.succeeded["reach-v3"] >= 1
    assert m.cameras == ["corner", "gripperPOV"] and m.arm_mask == [True, True, True, False]
    assert m.action_dim == 4 and m.state_dim == 7 and m.num_steps == len(ds) > 0
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        assert ep[SUCCESS_KEY][-3:].all()  # recorded past the first success
        assert ep[IMAGE_KEY].float().mean() > 20
    batch = WindowSampler(ds).sample(4)
    assert batch[HISTORY_IMAGE_KEY].shape == (4, 9, 3, 16, 32) and batch[ACTION_CHUNK_KEY].shape == (4, 32, 4)


@pytest.mark.render
def test_collection_is_seeded(tmp_path):
    a = collect_demonstrations("point_mass-easy", 2, tmp_path / "a", image_size=8, workers=1, progress=False)
    b = collect_demonstrations("point_mass-easy", 2, tmp_path / "b", image_size=8, workers=1, progress=False)
    assert a.manifest.episodes == b.manifest.episodes
    assert torch.equal(DemonstrationDataset(tmp_path / "a").steps["action"],
                       DemonstrationDataset(tmp_path / "b").steps["action"])


def test_action_noise_executes_a_perturbed_action_and_keeps_the_clean_one():
    from tensordict import TensorDict

    from aed_rl.collectors.collection import _with_action_noise

    clean = torch.tensor([0.95, -0.5])
    policy = _with_action_noise(lambda td: td.set("action", clean.clone()), 0.1, -torch.ones(2), torch.ones(2),
                                torch.Generator().manual_seed(3))
    td = policy(TensorDict({}, []))
    noise = 0.1 * torch.randn(2, generator=torch.Generator().manual_seed(3))
    assert torch.equal(td["expert_action"], clean)
    assert torch.equal(td["action"], (clean + noise).clamp(-1, 1)) and not torch.equal(td["action"], clean)


@pytest.mark.render
def test_noisy_collection_records_the_experts_actions_on_other_states(tmp_path):
    kw = dict(image_size=8, workers=1, progress=False)
    collect_demonstrations("point_mass-easy", 1, tmp_path / "clean", **kw)
    collect_demonstrations("point_mass-easy", 1, tmp_path / "noisy", action_noise=0.5, **kw)
    clean, noisy = (DemonstrationDataset(tmp_path / name).steps for name in ("clean", "noisy"))
    # the same first state and clean first action; the noise then moves the states away
    assert torch.equal(clean["observation", "state"][0], noisy["observation", "state"][0])
    assert torch.equal(clean["action"][0], noisy["action"][0])
    assert not torch.equal(clean["observation", "state"][1], noisy["observation", "state"][1])
    with pytest.raises(ValueError, match="action_noise must be a finite float >= 0, got -1"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "never", action_noise=-1, **kw)


@pytest.mark.render
def test_collect_command(tmp_path, capsys):
    assert main(["collect", "--tasks", "reacher-easy", "--episodes", "2", "--out", str(tmp_path / "ds"),
                 "--image-size", "8", "--workers", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "reacher-easy" in out and "steps/s" in out
    assert DemonstrationDataset(tmp_path / "ds").manifest.tasks == ["reacher-easy"]


@pytest.mark.render
def test_collect_takes_a_config_file_then_overrides_then_flags(tmp_path, capsys):
    config = tmp_path / "collect.toml"
    config.write_text(f'tasks = ["reacher-easy"]\nepisodes = 3\nimage_size = 16\nworkers = 1\n'
                      f'out = "{tmp_path / "ds"}"\n')
    assert main(["collect", "--config", str(config), "episodes=1", "seed=4", "--image-size", "8", "--no-progress"]) == 0
    assert f"dataset: {tmp_path / 'ds'}" in capsys.readouterr().out
    manifest = DemonstrationDataset(tmp_path / "ds").manifest
    assert manifest.tasks == ["reacher-easy"] and manifest.image_size == 8  # the flag wins over the file
    assert manifest.expert_success["reacher-easy"]["attempted"] == 1  # the override wins over the file
    assert main(["collect", "--config", str(config), "out=", "--no-progress"]) == 2
    assert "no dataset directory: give --out DIR" in capsys.readouterr().err


def test_task_names_are_checked(tmp_path):
    assert resolve_tasks("mt10")[0] == "reach-v3"
    with pytest.raises(ValueError, match=r"unknown task 'reach-v2'.*'reach-v3'.*'point_mass-easy'"):
        resolve_tasks("reach-v2,push-v3")
    with pytest.raises(ValueError, match="one suite per dataset"):
        collect_demonstrations("reach-v3,point_mass-easy", 1, tmp_path / "ds", progress=False)
    assert not (tmp_path / "ds").exists()  # refused before the directory is made


@pytest.mark.parametrize("kwargs, match", [
    (dict(episodes_per_task=0), "episodes_per_task must be an int >= 1, got 0"),
    (dict(image_size=0), "image_size must be an int >= 1, got 0"),
    (dict(max_steps=0), "max_steps must be None or an int >= 1, got 0"),
    (dict(post_success_steps=-1), "post_success_steps must be an int >= 0, got -1"),
    (dict(action_noise=float("inf")), "action_noise must be a finite float >= 0, got inf"),
    (dict(action_noise=float("nan")), "action_noise must be a finite float >= 0, got nan"),
    (dict(seed=-1), "seed must be an int >= 0, got -1"),
    (dict(workers=0), "workers must be None or an int >= 1, got 0"),
])
def test_arguments_are_checked_before_anything_is_written(tmp_path, kwargs, match):
    args = dict(tasks="point_mass-easy", episodes_per_task=1, path=tmp_path / "ds", progress=False) | kwargs
    with pytest.raises(ValueError, match=f"collect_demonstrations: {match}"):
        collect_demonstrations(**args)
    assert not (tmp_path / "ds").exists()


def test_a_second_writer_is_refused_while_a_collection_holds_the_directory(tmp_path):
    from aed_rl.files import DirectoryBusy, exclusive_directory

    with exclusive_directory(tmp_path / "ds", "aed-rl collect"):  # what a running collection holds
        with pytest.raises(DirectoryBusy, match=f"{tmp_path / 'ds'} is in use by another aed-rl collect"):
            collect_demonstrations("point_mass-easy", 1, tmp_path / "ds", progress=False)
    assert [p.name for p in (tmp_path / "ds").iterdir()] == [".lock"]


@pytest.mark.render
def test_an_interrupted_directory_is_named_as_such_and_a_complete_one_as_a_dataset(tmp_path):
    (tmp_path / "cut" / "steps").mkdir(parents=True)  # what a killed collection leaves: no manifest.json
    kw = dict(image_size=8, workers=1, progress=False)
    with pytest.raises(ValueError, match=r"cut holds an interrupted collection \(steps/ without manifest.json\); "
                                         "delete it"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "cut", **kw)
    collect_demonstrations("point_mass-easy", 1, tmp_path / "done", **kw)
    with pytest.raises(ValueError, match="done already holds a dataset"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "done", **kw)
    with pytest.raises(ValueError, match="is a file; aed-rl collect expected a directory"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "done" / "manifest.json", **kw)
    with pytest.raises(ValueError, match="aed-rl collect cannot create the directory .*/manifest.json/ds: Not a dir"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "done" / "manifest.json" / "ds", **kw)


@pytest.mark.render
def test_the_space_checked_up_front_is_the_size_of_the_step_files(tmp_path):
    report = collect_demonstrations("point_mass-easy", 2, tmp_path / "ds", image_size=8, max_steps=150,
                                    post_success_steps=2, workers=1, progress=False)
    written = sum(f.stat().st_size for f in (tmp_path / "ds" / "steps").rglob("*.memmap"))
    row = 3 * 8 * 16 + 4 * 4 + 2 * 4 + 3 * 8 + 1 + 4 + 1  # image, state, action, 3 int64 ids, success, the action's
    # reward and outcome
    assert report.storage_bytes == written == 2 * (150 + 2) * row


@pytest.mark.render
@pytest.mark.timeout(60)
def test_a_dataset_that_cannot_fit_is_refused_before_any_rollout(tmp_path):
    from aed_rl.files import DiskFull

    # 10^9 episodes of 200 steps of 64 px: ~2.5e15 bytes, more than any disk here
    with pytest.raises(DiskFull, match=f"disk full: collecting 1 x 1000000000 episodes needs .* GB in {tmp_path}"):
        collect_demonstrations("point_mass-easy", 10**9, tmp_path / "ds", progress=False)
    assert not (tmp_path / "ds" / "steps").exists()


def _spawned_workers(pid: int) -> list[int]:
    """Pids of ``pid``'s children that are multiprocessing spawn workers (not its resource tracker)."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    cmdlines = {int(c): Path(f"/proc/{c}/cmdline").read_bytes() for c in children if Path(f"/proc/{c}").exists()}
    return [c for c, cmd in cmdlines.items() if b"spawn_main" in cmd and b"resource_tracker" not in cmd]


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.timeout(180)
def test_a_killed_collection_worker_is_an_error_within_seconds_not_a_hang(tmp_path):
    command = [sys.executable, "-m", "aed_rl.cli", "collect", "--tasks", "point_mass-easy", "--episodes", "60",
               "--image-size", "8", "--workers", "2", "--out", str(tmp_path / "ds"), "--no-progress"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        # the first episodes are written once a job is done: the workers are then in their next jobs
        while not (tmp_path / "ds" / "steps").exists() and proc.poll() is None:
            time.sleep(0.1)
        os.kill(_spawned_workers(proc.pid)[0], signal.SIGKILL)  # what the OOM killer or a MuJoCo abort does
        _, err = proc.communicate(timeout=60)  # a hang fails here
    finally:
        proc.kill()
    assert proc.returncode == 1 and "aed-rl collect: collect_demonstrations: a worker process died" in err
    assert "Traceback" not in err
    assert not (tmp_path / "ds" / "manifest.json").exists()


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.timeout(120)
def test_a_running_collection_refuses_a_second_one_and_once_killed_is_named_interrupted(tmp_path):
    out = tmp_path / "ds"
    command = [sys.executable, "-m", "aed_rl.cli", "collect", "--tasks", "point_mass-easy", "--episodes", "40",
               "--image-size", "8", "--workers", "1", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        while not (out / "steps").exists() and proc.poll() is None:  # writing its first episodes
            time.sleep(0.1)
        with pytest.raises(ValueError, match=f"in use by another aed-rl collect \\(pid {proc.pid}\\)"):
            collect_demonstrations("point_mass-easy", 1, out, image_size=8, workers=1, progress=False)
    finally:
        proc.kill()
        proc.wait()
    with pytest.raises(ValueError, match="holds an interrupted collection"):
        collect_demonstrations("point_mass-easy", 1, out, image_size=8, workers=1, progress=False)
