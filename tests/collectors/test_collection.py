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
    with pytest.raises(ValueError, match="action_noise must be >= 0, got -1"):
        collect_demonstrations("point_mass-easy", 1, tmp_path / "never", action_noise=-1, **kw)


@pytest.mark.render
def test_collect_command(tmp_path, capsys):
    assert main(["collect", "--tasks", "reacher-easy", "--episodes", "2", "--out", str(tmp_path / "ds"),
                 "--image-size", "8", "--workers", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "reacher-easy" in out and "steps/s" in out
    assert DemonstrationDataset(tmp_path / "ds").manifest.tasks == ["reacher-easy"]


def test_task_names_are_checked():
    assert resolve_tasks("mt10")[0] == "reach-v3"
    with pytest.raises(ValueError, match=r"unknown task 'reach-v2'.*'reach-v3'.*'point_mass-easy'"):
        resolve_tasks("reach-v2,push-v3")
    with pytest.raises(ValueError, match="one suite per dataset"):
        collect_demonstrations("reach-v3,point_mass-easy", 1, "/nonexistent/never-written", progress=False)
