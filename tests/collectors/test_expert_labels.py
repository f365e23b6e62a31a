"""expert_chunk: the scripted expert's actions from a learner's state, the learner's episode untouched."""
import pytest
import torch
from tensordict import TensorDict

from aed_rl.collectors import MetaWorldEnv, expert_chunk, make_env, make_expert
from aed_rl.keys import ACTION_KEY, SIMULATOR_STATE_KEY, SUCCESS_KEY

pytestmark = pytest.mark.render


def _into_episode(env, steps=12):
    torch.manual_seed(0)
    obs = env.reset()
    for a in torch.rand(steps, 4) * 2 - 1:  # a learner wandering off the expert's path
        obs = env.step(TensorDict({ACTION_KEY: a}))["next"]
    return obs


def test_the_chunk_is_the_experts_own_rollout_unrendered_and_the_episode_goes_on_untouched():
    env, expert = MetaWorldEnv("push-v3", image_size=16, seed=1), make_expert("push-v3")
    obs = _into_episode(env)
    renders = []
    render = env._rig.render
    env._rig.render = lambda data: renders.append(1) or render(data)
    chunk = expert_chunk(env, expert, obs, horizon=10)
    assert chunk.shape == (10, 4) and not renders  # physics only
    env._rig.render = render
    # the env is where it was: the expert run for real from here takes the same actions, and so on
    td, actions = obs, []
    for _ in range(10):
        action = expert(TensorDict({SIMULATOR_STATE_KEY: td[SIMULATOR_STATE_KEY]}))[ACTION_KEY]
        actions.append(action)
        td = env.step(TensorDict({ACTION_KEY: action}))["next"]
    assert torch.equal(torch.stack(actions), chunk)
    env.close()


def test_the_chunk_ends_with_the_experts_episode():
    env = MetaWorldEnv("reach-v3", image_size=8, seed=2, max_steps=200)
    obs = env.reset()
    chunk = expert_chunk(env, make_expert("reach-v3"), obs, horizon=200)
    assert 1 < len(chunk) < 200  # the expert reaches the goal first
    td = obs
    for action in chunk:  # and its last action is the one that succeeds
        td = env.step(TensorDict({ACTION_KEY: action}))["next"]
    assert bool(td[SUCCESS_KEY]) and bool(td["done"])
    env.close()


def test_bad_input_is_refused_before_any_step():
    env = MetaWorldEnv("reach-v3", image_size=8, seed=0)
    obs = env.reset()
    with pytest.raises(ValueError, match="horizon must be a positive int, got 0"):
        expert_chunk(env, make_expert("reach-v3"), obs, horizon=0)
    with pytest.raises(ValueError, match="no \\('observation', 'simulator_state'\\)"):
        expert_chunk(env, make_expert("reach-v3"), obs.exclude(SIMULATOR_STATE_KEY), horizon=4)
    env.close()
    point_mass = make_env("point_mass-easy", image_size=8)
    with pytest.raises(ValueError, match="cannot save and restore its simulator state"):
        expert_chunk(point_mass, make_expert("point_mass-easy"), point_mass.reset(), horizon=4)
    point_mass.close()
