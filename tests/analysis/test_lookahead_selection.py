import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from aed_rl.analysis.lookahead_selection import LOOKAHEAD_NAME, LookaheadPlanner, lookahead_evaluation, lookahead_summary
from aed_rl.modules import ChunkCritic


def _planner(policy, **kwargs):
    return LookaheadPlanner(policy.planner, **({"n": 3, "steps": policy.execute_steps,
                                                "env_actions": policy.env_actions} | kwargs))


def test_the_summary_of_two_hand_made_decisions():
    decisions = [{"task": "a", "returns": [1.0, 3.0, 2.0], "choice": 1, "spread": 0.25,
                  "scores": {"q": [0.1, 0.0, 0.5], "good": [0.0, 2.0, 1.0]}},
                 {"task": "a", "returns": [5.0, 5.0, 5.0], "choice": 0, "spread": 0.75,
                  "scores": {"q": [1.0, 2.0, 3.0], "good": [1.0, 0.0, 0.0]}}]
    s = lookahead_summary(decisions)
    assert {k: v for k, v in s.items() if k != "critics"} == {
        "decisions": 2, "candidates": 3, "changed": 0.5, "gain": 1.0, "candidate_range": 1.0, "action_spread": 0.5}
    # q picks candidate 2 both times: true gains 2 - 1 and 5 - 5; it never picks the oracle's. The ranks of
    # its first scores (2, 1, 3) against the returns' (1, 3, 2): rho = 1 - 6 * 6 / (3 * 8) = -0.5; the second
    # decision's returns are all equal, so it has no rank correlation
    assert s["critics"]["q"] == {"gain": 0.5, "hits": 0.0, "rank_correlation": pytest.approx(-0.5), "rank_defined": 1}
    assert s["critics"]["good"] == {"gain": 1.0, "hits": 1.0, "rank_correlation": pytest.approx(1.0), "rank_defined": 1}
    assert "critics" not in lookahead_summary([{k: v for k, v in d.items() if k != "scores"} for d in decisions])
    assert lookahead_summary([]) == {"decisions": 0, "candidates": 0}


def test_bad_input_is_refused_naming_what_is_wrong(runs):
    from aed_rl.trainers import load_policy

    policy = load_policy(runs["full"])
    planner = _planner(policy)
    chunks = torch.zeros(2, policy.horizon, policy.action_dim)
    with pytest.raises(ValueError, match="set planner.env"):
        planner.returns(chunks)
    planner.env = object()
    with pytest.raises(ValueError, match="object cannot save and restore"):
        planner.returns(chunks)
    with pytest.raises(ValueError, match="2 observations at once.*envs=1"):
        planner.sample(TensorDict({}, batch_size=[2]))
    with pytest.raises(ValueError, match=r"steps=99 must lie in \[1, horizon"):
        _planner(policy, steps=99)
    critic = ChunkCritic(latent_tokens=2, latent_channels=8, state_dim=7, text_tokens=3, text_dim=16,
                         action_dim=policy.action_dim, chunk_steps=policy.execute_steps + 1, hidden=8)
    with pytest.raises(ValueError, match="critic 'q' scores"):
        _planner(policy, critics={"q": critic})


@pytest.mark.render
def test_the_executed_candidate_is_the_one_with_most_reward_and_the_episode_gets_exactly_that_reward(runs):
    from aed_rl.collectors import make_env
    from aed_rl.trainers import load_policy

    policy = load_policy(runs["full"])
    planner = _planner(policy)
    policy.planner = planner
    planner.env = make_env("reach-v3", image_size=policy.image_size, max_steps=40, task_set_seed=1)
    steps = policy.execute_steps
    planner.env.set_seed(3)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        rollout = TransformedEnv(planner.env, InitTracker()).rollout(3 * steps, policy, break_when_any_done=True)
    rewards = rollout["next", "reward"][:, 0].double()
    assert len(planner.decisions) == 3 and len(rewards) == 3 * steps
    assert any(len(set(d["returns"])) == 3 for d in planner.decisions)  # the candidates differ
    for i, d in enumerate(planner.decisions):
        assert d["task"] == "reach-v3" and d["choice"] == max(range(3), key=d["returns"].__getitem__)
        assert d["spread"] > 0
        # the lookahead restored the simulator bit for bit: the chosen chunk earns what it was scored
        assert float(rewards[i * steps:(i + 1) * steps].sum()) == pytest.approx(d["returns"][d["choice"]], abs=1e-4)


@pytest.mark.render
def test_a_lookahead_evaluation_writes_an_evaluation_and_its_decisions(runs, tmp_path):
    from aed_rl.trainers import load_policy

    policy = load_policy(runs["full"])
    result = lookahead_evaluation(policy, ["reach-v3"], 2, tmp_path / "look", n=2, max_steps=12, progress=False)
    stats = json.loads((tmp_path / "look" / LOOKAHEAD_NAME).read_text())
    saved = json.loads((tmp_path / "look" / "results.json").read_text())
    assert saved["settings"]["policy_settings"] == {"planner": "lookahead", "n": 2}
    assert saved["settings"]["envs"] == 1 and result["lookahead"] == stats
    # two episodes of at most 12 steps, a replanning every execute_steps
    assert 2 <= stats["decisions"] <= 2 * math.ceil(12 / policy.execute_steps)
    assert stats["tasks"]["reach-v3"]["decisions"] == stats["decisions"] and stats["candidates"] == 2
    with pytest.raises(ValueError, match="episodes"):  # a second run into it is refused, never appended
        lookahead_evaluation(load_policy(runs["full"]), ["reach-v3"], 2, tmp_path / "look", n=2, max_steps=12,
                             progress=False)
