import pytest
import torch
from torchrl.envs.utils import check_env_specs

from aed_rl.collectors import DMControlTaskEnv, PointMassExpert, ReacherExpert
from aed_rl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, SUCCESS_KEY

pytestmark = pytest.mark.render


@pytest.mark.parametrize("task,state_dim", [("reacher-easy", 6), ("point_mass-easy", 4)])
def test_specs_keys_and_cameras(task, state_dim):
    env = DMControlTaskEnv(task, image_size=16, max_steps=5, seed=0)
    check_env_specs(env)
    td = env.reset()
    env.close()
    image = td[IMAGE_KEY]
    assert image.shape == (3, 16, 32) and image.dtype == torch.uint8
    assert td[STATE_KEY].shape == (state_dim,) and isinstance(td[INSTRUCTION_KEY], str)
    assert image.float().mean() > 10 and not torch.equal(image[..., :16], image[..., 16:])


@pytest.mark.parametrize("task,expert", [("reacher-easy", ReacherExpert), ("point_mass-easy", PointMassExpert)])
def test_scripted_experts_solve_their_tasks(task, expert):
    env = DMControlTaskEnv(task, image_size=8, max_steps=200, post_success_steps=2, seed=3)
    policy = expert()
    solved = []
    for seed in range(4):
        env.set_seed(seed)
        td = env.rollout(300, policy, break_when_any_done=True)
        solved.append(bool(td["next", SUCCESS_KEY].any()) and bool(td["next", "terminated"][-1]))
    env.close()
    assert all(solved), solved


def test_step_limit_truncates():
    env = DMControlTaskEnv("point_mass-easy", image_size=8, max_steps=4, seed=0)
    td = env.rollout(10)
    env.close()
    assert td.shape[0] == 4 and td["next", "truncated"][-1].item()


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown task 'cheetah-run'.*'reacher-easy'"):
        DMControlTaskEnv("cheetah-run")
