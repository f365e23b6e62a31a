"""aed-rl finetune --config critic end to end at tiny sizes on Meta-World: the critic trained on the
demonstrations, best-of-N rollouts with their rewards, the critic and the distilled policy trained on them,
both evaluations; a kill in the middle resumes to the same products; bad input refused before any rollout."""
import dataclasses
import json
import shutil

import pytest
import torch

from aed_rl import keys
from aed_rl.cli import main
from aed_rl.data import DemonstrationDataset
from aed_rl.finetuning import (
    CriticConfig,
    FinetuneConfig,
    FinetuneRefused,
    NoiseActorConfig,
    RolloutConfig,
    RoundEvalConfig,
    RoundTrainConfig,
    finetune,
)
from aed_rl.finetuning.round_steps import sha256
from aed_rl.trainers import load_checkpoint, train

pytestmark = [pytest.mark.slow, pytest.mark.render]

TASKS = ["reach-v3", "button-press-topdown-v3"]  # the start run's (tests/finetuning/conftest.py)


def _config(policy, out, rounds=1, **critic):
    return FinetuneConfig(checkpoint=str(policy), out_dir=str(out), rounds=rounds, method="critic",
                          progress=False,
                          critic=CriticConfig(**({"steps": 6, "batch_size": 8, "hidden": 16, "n": 3,
                                                  "temperature": 1.0, "checkpoint_every": 2,
                                                  "selection_observations": 6} | critic)),
                          rollout=RolloutConfig(episodes_per_task=2, max_steps=24, workers=1, envs=2),
                          train=RoundTrainConfig(steps=3, slices=2, checkpoint_every=0),
                          eval=RoundEvalConfig(episodes_per_task=2, max_steps=24, workers=1, envs=2))


@pytest.fixture(scope="module")
def dense_run(checkpoint, tmp_path_factory):
    """One round under the dense reward: ``(out_dir, result)``."""
    out = tmp_path_factory.mktemp("critic") / "dense"
    return out, finetune(_config(checkpoint, out, rounds=1, reward="dense"))


def test_critic_rounds_gather_rewarded_rollouts_train_critic_and_policy_evaluate_both_and_resume(checkpoint,
                                                                                                   dense_run):
    out, result = dense_run
    rows = result["rounds"]
    assert [row["round"] for row in rows] == [0, 1]
    demos = DemonstrationDataset(load_checkpoint(checkpoint)["config"]["dataset"])
    assert demos.manifest.rewards  # collection keeps the env's reward of every step
    data = DemonstrationDataset(out / "round-1" / "data")
    assert data.manifest.rewards and data.manifest.label_horizon == 0 and data.num_episodes == 4  # every episode
    stats = rows[1]["data"]
    assert stats["env_steps"] == len(data) and stats["episodes"] == 4
    assert stats["mean_return"] == pytest.approx(float(data.steps.get(keys.REWARD_KEY).sum()) / 4, rel=1e-5)
    # the critic: trained in round 0 on the demonstrations, then on from the previous round's; its values recorded
    critics = [load_checkpoint(out / f"round-{r}" / "critic" / "critic.pt") for r in range(2)]
    assert [c["step"] for c in critics] == [6, 6]
    name = "critic_params.members.0.0.weight"
    assert not torch.equal(critics[0]["model"][name], critics[1]["model"][name])
    for row in rows:
        assert row["critic"]["q_min"] <= row["critic"]["q_mean"] <= row["critic"]["q_max"]
        assert set(row["eval"]["tasks"]) == set(row["eval_best_of_n"]["tasks"]) == set(TASKS)
    # the policy distilled from the starting weights; both evaluations of each round on the same episodes
    w0, w1 = (load_checkpoint(p)["model"] for p in (checkpoint, out / "round-1" / "train" / "checkpoint.pt"))
    weight = next(iter(w0))
    assert not torch.equal(w0[weight], w1[weight])
    assert rows[1]["policy"].endswith("round-1/train/checkpoint.pt") and rows[0]["policy"] == str(checkpoint)
    best = json.loads((out / "round-1" / "eval-best-of-n" / "results.json").read_text())
    assert best["settings"]["policy_settings"]["best_of_n"] == 3
    assert (out / "rounds.png").stat().st_size > 0 and "| 1 |" in (out / "rounds.md").read_text()
    # each round's choice inspected on 6 observations of its critic's data: 3 candidates, 2 members
    for row in rows:
        selection = row["selection"]
        assert (selection["observations"], selection["candidates"], selection["members"]) == (6, 3, 2)
        assert 0 <= selection["changed"] <= 1 and 0 <= selection["member_agreement"] <= 1
        assert selection["candidate_range"] >= selection["gain"] >= 0  # the best over the policy's own chunk
    assert "(chance 33 %)" in (out / "rounds.md").read_text()
    recorded = data.manifest.step_hashes

    # a kill anywhere in round 1 (its dataset, critic, distillation, evaluations gone): redone to the same products
    shutil.rmtree(out / "round-1")
    again = finetune(_config(checkpoint, out, rounds=1, reward="dense"))
    assert DemonstrationDataset(out / "round-1" / "data").manifest.step_hashes == recorded
    assert [r["critic"]["loss_q"] for r in again["rounds"]] == pytest.approx([r["critic"]["loss_q"] for r in rows])
    assert [r["eval"]["tasks"] for r in again["rounds"]] == [r["eval"]["tasks"] for r in rows]
    assert again["rounds"][1]["selection"] == rows[1]["selection"]  # seeded
    with pytest.raises(FinetuneRefused, match="other settings"):
        finetune(_config(checkpoint, out, rounds=1, reward="dense", n=4))
    # a run recorded before a setting existed resumes, the setting at its default (the earlier behaviour)
    recorded = json.loads((out / "finetune.json").read_text())
    del recorded["critic"]["reward_scale"]
    (out / "finetune.json").write_text(json.dumps(recorded))
    assert finetune(_config(checkpoint, out, rounds=1, reward="dense"))["rounds"][1] == again["rounds"][1]
    with pytest.raises(FinetuneRefused, match=r"other settings \(critic\)"):
        finetune(_config(checkpoint, out, rounds=1, reward="dense", reward_scale=0.5))
    # more rounds continue the run: the finished ones are read back, one more is added from them
    before = (out / "round-1" / "round.json").stat().st_mtime_ns
    grown = finetune(_config(checkpoint, out, rounds=2, reward="dense"))
    assert [r["round"] for r in grown["rounds"]] == [0, 1, 2]
    assert (out / "round-1" / "round.json").stat().st_mtime_ns == before
    w2 = load_checkpoint(out / "round-2" / "train" / "checkpoint.pt")["model"]
    assert not torch.equal(w1[weight], w2[weight]) and "| 2 |" in (out / "rounds.md").read_text()


def test_the_critic_learns_from_the_demonstrations_it_is_given(checkpoint, dense_run, tmp_path):
    # the checkpoint's own demonstrations, copied elsewhere: read through the run's frozen stages, the same
    # transitions, so the same round-0 critic as the dense run's (trained on the checkpoint's data directly)
    copy = shutil.copytree(load_checkpoint(checkpoint)["config"]["dataset"], tmp_path / "copy")
    finetune(_config(checkpoint, tmp_path / "run", rounds=1, reward="dense", demos=str(copy)))
    given, own = (load_checkpoint(out / "round-0" / "critic" / "critic.pt")["model"]
                  for out in (tmp_path / "run", dense_run[0]))
    assert given.keys() == own.keys()
    for name in given:
        torch.testing.assert_close(given[name], own[name], rtol=1e-4, atol=1e-5)


def test_at_n_1_the_best_of_n_evaluation_is_the_policys_own_run_once(checkpoint, dense_run, tmp_path):
    # the filtered behaviour-cloning control: the policy's own chunks, evaluated once a round. Over the dense
    # run's rollouts, distilled weights and N = 1 evaluations (copied): the critics are trained again, and no
    # best-of-N evaluation runs
    out = tmp_path / "n1"
    for r in (0, 1):
        for product in ("data", "train", "eval") if r else ("eval",):
            shutil.copytree(dense_run[0] / f"round-{r}" / product, out / f"round-{r}" / product)
    rows = finetune(_config(checkpoint, out, rounds=1, reward="dense", n=1))["rounds"]
    for r, row in enumerate(rows):
        assert row["eval_best_of_n"] == row["eval"]
        dense = dense_run[1]["rounds"][r]["eval"]
        assert (row["eval"]["success"], row["eval"]["tasks"]) == (dense["success"], dense["tasks"])
        assert not (out / f"round-{r}" / "eval-best-of-n").exists() and "selection" not in row
        assert (out / f"round-{r}" / "critic" / "critic.pt").exists()
    assert "| 1 | " in (out / "rounds.md").read_text()


def test_the_lookahead_example_records_how_a_rounds_critic_ranks_the_candidates(checkpoint, dense_run, tmp_path,
                                                                                   capsys):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "examples" / "experiments" / "lookahead_selection.py"
    spec = importlib.util.spec_from_file_location("example_lookahead_selection", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    critics = [f"r{r}={dense_run[0] / f'round-{r}' / 'critic' / 'critic.pt'}" for r in (0, 1)]
    args = [str(checkpoint), str(tmp_path / "look"), "--tasks", "reach-v3", "--episodes", "2", "--n", "3",
            "--max-steps", "24", "--no-progress"]
    module.main([*args, "--critic", critics[0], "--critic", critics[1]])
    assert "by a one-chunk lookahead" in capsys.readouterr().out
    stats = json.loads((tmp_path / "look" / "lookahead.json").read_text())
    assert stats["decisions"] >= 2 and stats["candidates"] == 3 and set(stats["critics"]) == {"r0", "r1"}
    for critic in stats["critics"].values():
        assert 0.0 <= critic["hits"] <= 1.0 and stats["gain"] >= critic["gain"]  # the oracle's pick is the best
        assert critic["rank_correlation"] is None or -1.0 <= critic["rank_correlation"] <= 1.0
    # the critics only watch: one of them alone replays the same decisions
    module.main([*args[:1], str(tmp_path / "alone"), *args[2:], "--critic", critics[1]])
    alone = json.loads((tmp_path / "alone" / "lookahead.json").read_text())
    assert alone["critics"]["r1"] == stats["critics"]["r1"] and alone["gain"] == stats["gain"]
    with pytest.raises(SystemExit):
        module.main([*args[:1], str(tmp_path / "bad"), *args[2:], "--critic", "no-name"])


def test_zero_rounds_is_round_0_alone_the_same_as_a_longer_runs(checkpoint, dense_run, tmp_path):
    # round 0 is reproducible: the same critic bit for bit, so the dense run's evaluations (copied) are read back
    out = tmp_path / "zero"
    for product in ("eval", "eval-best-of-n"):
        shutil.copytree(dense_run[0] / "round-0" / product, out / "round-0" / product)
    rows, dense = finetune(_config(checkpoint, out, rounds=0, reward="dense"))["rounds"], dense_run[1]["rounds"][0]
    assert len(rows) == 1 and not (out / "round-1").exists()
    assert {**rows[0]["critic"], "seconds": 0} == {**dense["critic"], "seconds": 0}
    for key in ("eval", "eval_best_of_n"):
        assert {**rows[0][key], "seconds": 0} == {**dense[key], "seconds": 0}
    assert rows[0]["selection"] == dense["selection"]
    with pytest.raises(ValueError, match="rounds"):
        FinetuneConfig(checkpoint=str(checkpoint), method="dagger", rounds=0)


def test_the_noise_actor_ablation_is_added_to_a_finished_run(checkpoint, dense_run):
    out = dense_run[0]
    noise = NoiseActorConfig(evaluate=True, passes=2, observations=4, noises=2, steps=3, batch_size=4, hidden=8)
    rows = finetune(dataclasses.replace(_config(checkpoint, out, rounds=1, reward="dense"), noise_actor=noise))["rounds"]
    for r, row in enumerate(rows):
        ablation = row["eval_noise_actor"]
        assert [p["steps"] for p in ablation["train"]["passes"]] == [3, 3]
        assert set(ablation["eval"]["tasks"]) == set(TASKS)
        results = json.loads((out / f"round-{r}" / "eval-noise-actor" / "results.json").read_text())
        actor = out / f"round-{r}" / "noise-actor" / "noise_actor.pt"
        assert results["settings"]["policy_settings"]["noise_actor_sha256"] == sha256(actor)
        assert json.loads((out / f"round-{r}" / "round.json").read_text())["eval_noise_actor"] == ablation
    assert "| success, noise actor |" in (out / "rounds.md").read_text()
    # read back, not trained again
    before = actor.stat().st_mtime_ns
    finetune(dataclasses.replace(_config(checkpoint, out, rounds=1, reward="dense"), noise_actor=noise))
    assert actor.stat().st_mtime_ns == before


def test_bad_input_is_refused_before_any_rollout(checkpoint, dense_run, tmp_path, tiny_dataset, tiny_config, capsys):
    with pytest.raises(ValueError, match="n must be a finite number > 0, got 0"):
        CriticConfig(n=0)
    with pytest.raises(ValueError, match="reward='shaped'; expected one of"):
        CriticConfig(reward="shaped")
    with pytest.raises(ValueError, match="an absorbing success needs gamma < 1"):
        CriticConfig(reward="dense", gamma=1.0, absorbing_success=True)
    with pytest.raises(ValueError, match="absorbing_success=True applies to reward='dense' only"):
        CriticConfig(absorbing_success=True)
    CriticConfig(reward="dense", gamma=1.0)
    # a dataset written before rewards were recorded: the dense reward is refused, naming it
    old = train(tiny_config()).checkpoint
    assert not DemonstrationDataset(tiny_dataset.path).manifest.rewards
    with pytest.raises(FinetuneRefused, match="holds no per-step rewards"):
        finetune(_config(old, tmp_path / "a", reward="dense"))
    # critic.demos without rewards, or of other tasks than the checkpoint's, refused naming the setting
    with pytest.raises(FinetuneRefused, match=r"critic.demos='.*': .* holds no per-step rewards"):
        finetune(_config(checkpoint, tmp_path / "b", reward="dense", demos=str(tiny_dataset.path)))
    with pytest.raises(FinetuneRefused, match=r"critic.demos='.*': .* its tasks .* differ"):
        finetune(_config(checkpoint, tmp_path / "b", demos=str(tiny_dataset.path)))
    with pytest.raises(FinetuneRefused, match=r"critic.demos='.*nowhere'"):
        finetune(_config(checkpoint, tmp_path / "b", demos=str(tmp_path / "nowhere")))
    assert not (tmp_path / "b").exists()
    # a critic of another observation layout (the dense run's, of width 16, for a critic of width 8)
    other = dense_run[0] / "round-0" / "critic" / "critic.pt"
    with pytest.raises(FinetuneRefused, match=r"another observation layout: hidden 16 \(this run: 8\)"):
        finetune(_config(checkpoint, tmp_path / "c", checkpoint=str(other), hidden=8))
    assert not (tmp_path / "c" / "round-0").exists()
    # the CLI says it in one line
    assert main(["finetune", "--config", "critic", f"checkpoint={checkpoint}", f"out_dir={tmp_path / 'd'}",
                 "critic.n=0"]) == 2
    assert "n must be a finite number > 0" in capsys.readouterr().err
