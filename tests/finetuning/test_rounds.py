"""aed-rl finetune end to end at tiny sizes: DAgger rounds on Meta-World, resumed after a kill, for every
policy kind; refusals before any rollout. (The more-demonstrations control runs in tests/test_experiment.py.)"""
import shutil

import pytest
import torch

from aed_rl import keys
from aed_rl.cli import main
from aed_rl.data import DemonstrationDataset
from aed_rl.finetuning import FinetuneConfig, FinetuneRefused, RolloutConfig, RoundEvalConfig, RoundTrainConfig, finetune
from aed_rl.trainers import load_checkpoint, train
from tests.tiny_runs import make_tiny_config

pytestmark = [pytest.mark.slow, pytest.mark.render]

TASKS = ["reach-v3", "button-press-topdown-v3"]  # the start run's (tests/finetuning/conftest.py)


def _config(checkpoint, out, rounds=2, episodes=2, **changes):
    return FinetuneConfig(checkpoint=str(checkpoint), out_dir=str(out), rounds=rounds, progress=False,
                          rollout=RolloutConfig(episodes_per_task=episodes, max_steps=24, workers=1, envs=2),
                          train=RoundTrainConfig(steps=3, slices=2, checkpoint_every=0),
                          eval=RoundEvalConfig(episodes_per_task=episodes, max_steps=24, workers=1, envs=2),
                          **changes)


def test_dagger_rounds_gather_labelled_data_train_evaluate_and_resume_to_the_same_products(checkpoint, tmp_path):
    out = tmp_path / "dagger"
    result = finetune(_config(checkpoint, out))
    rows = result["rounds"]
    assert [row["round"] for row in rows] == [0, 1, 2]
    data = DemonstrationDataset(out / "round-1" / "data")
    assert data.manifest.label_horizon == 8 and data.num_episodes == 4  # every episode kept, solved or not
    labelled = data.steps.get(keys.EXPERT_CHUNK_VALID_KEY)[:, 0]
    assert torch.equal(labelled, data.steps.get(keys.STEP_KEY) % 4 == 0)  # where the policy replans (n = 4)
    stats = rows[1]["data"]
    assert stats["episodes"] == 4 and stats["labels"] == int(labelled.sum())
    assert stats["env_steps"] == len(data) and stats["expert_steps"] == 0  # the learner executed every chunk
    assert 0 < stats["label_steps"] <= 8 * stats["labels"]
    assert stats["expert_env_steps"] == stats["label_steps"]
    assert set(stats["tasks"]["reach-v3"]["disagreement_by_phase"]) == {"early", "middle", "late"}
    # each round trains on from the previous round's weights
    w0, w1, w2 = (load_checkpoint(p)["model"] for p in (checkpoint, out / "round-1" / "train" / "checkpoint.pt",
                                                         out / "round-2" / "train" / "checkpoint.pt"))
    name = next(iter(w0))
    assert not torch.equal(w0[name], w1[name]) and not torch.equal(w1[name], w2[name])
    assert (out / "rounds.png").stat().st_size > 0 and "| 2 |" in (out / "rounds.md").read_text()
    assert result["final_rollouts"]["episodes"] == 4
    recorded = DemonstrationDataset(out / "round-2" / "data").manifest.step_hashes

    # a kill in round 2's gather: a half-written dataset, nothing after it; the rerun gathers the same episodes
    shutil.rmtree(out / "round-2")
    (out / "round-2" / "data.partial" / "steps").mkdir(parents=True)
    again = finetune(_config(checkpoint, out))
    assert not (out / "round-2" / "data.partial").exists()
    assert DemonstrationDataset(out / "round-2" / "data").manifest.step_hashes == recorded
    assert [r["eval"]["tasks"] for r in again["rounds"]] == [r["eval"]["tasks"] for r in rows]
    # finished rounds are read back, not rerun
    before = (out / "round-1" / "round.json").stat().st_mtime_ns
    finetune(_config(checkpoint, out))
    assert (out / "round-1" / "round.json").stat().st_mtime_ns == before
    with pytest.raises(FinetuneRefused, match="other settings"):
        finetune(_config(checkpoint, out, episodes=3))


def test_what_the_method_needs_is_checked_before_any_rollout(checkpoint, tmp_path, tiny_dataset, tiny_config):
    with pytest.raises(FinetuneRefused, match="no such checkpoint"):
        finetune(_config(tmp_path / "none.pt", tmp_path / "a"))
    with pytest.raises(FinetuneRefused, match="'push-v3' is not among the checkpoint's training tasks"):
        finetune(_config(checkpoint, tmp_path / "b", tasks=("push-v3",)))
    synthetic = train(tiny_config()).checkpoint  # tasks task-0, task-1: no scripted expert
    with pytest.raises(FinetuneRefused, match="'task-0' has no scripted expert"):
        finetune(_config(synthetic, tmp_path / "c"))
    with pytest.raises(FinetuneRefused, match="label_horizon=5"):
        finetune(_config(checkpoint, tmp_path / "d", label_horizon=5))
    with pytest.raises(FinetuneRefused, match="budget_from"):
        finetune(_config(checkpoint, tmp_path / "e", method="demos"))
    assert not any((tmp_path / name).exists() for name in "abcde")  # nothing written
    assert main(["finetune", "--config", "more_demos", f"checkpoint={checkpoint}"]) == 2  # one line, no traceback


@pytest.mark.parametrize("kind", ["flow_matching", "act", "diffusion"])
def test_every_baseline_kind_fine_tunes_with_dagger(checkpoint, tmp_path, kind):
    root = checkpoint.parent.parent  # the fixture's dataset
    run = train(make_tiny_config(root, f"policy={kind}", f"run_dir={tmp_path / kind}",
                                 "baseline.diffusion_steps=10")).checkpoint
    result = finetune(_config(run, tmp_path / "ft", rounds=1, episodes=1, final_rollouts=False))
    first = result["rounds"][1]
    assert first["data"]["labels"] > 0 and first["train"]["steps"] == 3 and first["train"]["windows"] > 0
    assert load_checkpoint(tmp_path / "ft" / "round-1" / "train" / "checkpoint.pt")["deployment"]["policy"] == kind
