import pytest
import torch
from tensordict import TensorDict

from aed_rl.analysis.end_states import end_state, end_state_table, end_states, plot_end_states
from aed_rl.keys import SIMULATOR_STATE_KEY, SUCCESS_KEY


def _rollout(hands, objects, goal, success):
    T = len(hands)
    obs = torch.zeros(T, 39)
    obs[:, 0:3], obs[:, 4:7], obs[:, 36:39] = torch.tensor(hands), torch.tensor(objects), torch.tensor(goal)
    return TensorDict({"next": {SIMULATOR_STATE_KEY: obs, SUCCESS_KEY: torch.tensor(success)[:, None]}}, [T])


def test_an_episode_that_passes_the_goal_and_leaves_has_a_small_minimum_and_a_large_final_distance():
    hands = [[0.0, 0.6, 0.2], [0.0, 0.8, 0.2], [0.3, 0.8, 0.2]]  # passes 3 cm from the goal, ends 33 cm away
    objects = [[0.0, 0.7, 0.0]] * 3  # 13 cm short of the goal along y and 20 cm below it
    s = end_state(_rollout(hands, objects, [0.0, 0.83, 0.2], [False] * 3), "reach-v3", 4)
    assert (s.task, s.episode, s.success, s.length) == ("reach-v3", 4, False, 3)
    assert s.hand_goal_min == pytest.approx(0.03, abs=1e-6)
    assert s.hand_goal_final == pytest.approx((0.3**2 + 0.03**2) ** 0.5, abs=1e-6)
    assert s.object_goal_min == s.object_goal_final == pytest.approx((0.13**2 + 0.2**2) ** 0.5, abs=1e-6)
    assert s.final_hand == pytest.approx((0.3, 0.8, 0.2)) and s.goal == pytest.approx((0.0, 0.83, 0.2))


def test_the_table_takes_medians_over_the_failed_episodes_only(tmp_path):
    goal = [0.0, 0.0, 0.0]
    far = [end_state(_rollout([[d, 0.0, 0.0]], [[0.0, 0.0, 0.0]], goal, [False]), "push-v3", i)
           for i, d in enumerate((0.10, 0.20, 0.40))]
    won = end_state(_rollout([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], goal, [True]), "push-v3", 3)
    table = end_state_table([*far, won])
    assert "| push-v3 | 1/4 | 20.0 | 20.0 | 0.0 | 0.0 |" in table.splitlines()
    path = plot_end_states([*far, won], tmp_path / "end.png")
    assert path.stat().st_size > 0


def test_a_state_that_is_not_a_meta_world_observation_is_named():
    td = TensorDict({"next": {SIMULATOR_STATE_KEY: torch.zeros(3, 6), SUCCESS_KEY: torch.zeros(3, 1, dtype=torch.bool)}},
                    [3])
    with pytest.raises(ValueError, match=r"'reach-v3' needs .*shape \[T, 39\].*got \(3, 6\)"):
        end_state(td, "reach-v3", 0)
    with pytest.raises(ValueError, match="not Meta-World tasks"):
        end_states(lambda td: td, ["point_mass-easy"], 1)


@pytest.mark.render
def test_the_scripted_expert_ends_at_the_reach_goal_and_the_same_episode_repeats():
    from aed_rl.collectors import make_expert

    runs = [end_states(make_expert("reach-v3"), ["reach-v3"], 1, max_steps=150, image_size=8, progress=False)
            for _ in range(2)]
    assert runs[0] == runs[1]
    (s,) = runs[0]
    assert s.success and s.length < 150
    assert s.hand_goal_final == s.hand_goal_min < 0.05


@pytest.mark.render
def test_the_example_script_rolls_a_trained_checkpoint_out_and_draws_its_end_states(runs, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "examples" / "experiments" / "end_states.py"
    spec = importlib.util.spec_from_file_location("example_end_states", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main([str(runs["full"]), "--tasks", "reach-v3", "--episodes", "2", "--max-steps", "4",
                 "--out", str(tmp_path / "end.png"), "--no-progress"])
    out = capsys.readouterr().out
    (row,) = [line for line in out.splitlines() if line.startswith("| reach-v3 |")]
    assert row.split(" | ")[1] in {"0/2", "1/2", "2/2"}
    assert (tmp_path / "end.png").stat().st_size > 0
