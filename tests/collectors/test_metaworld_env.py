import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from aed_rl.collectors import make_env, MetaWorldEnv, MetaWorldExpert, METAWORLD_INSTRUCTIONS, METAWORLD_TASKS, MT10_TASKS
from aed_rl import keys as K
from aed_rl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, SUCCESS_KEY

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def env():
    env = MetaWorldEnv("drawer-open-v3", image_size=16, max_steps=8, seed=0)
    yield env
    env.close()


def test_specs_and_keys(env):
    check_env_specs(env)
    td = env.reset()
    assert td[IMAGE_KEY].shape == (3, 16, 32) and td[IMAGE_KEY].dtype == torch.uint8
    assert td[STATE_KEY].shape == (7,)
    assert td[INSTRUCTION_KEY] == METAWORLD_INSTRUCTIONS["drawer-open-v3"]
    assert td[SUCCESS_KEY].dtype == torch.bool and not td[SUCCESS_KEY]


def test_two_cameras_differ_and_are_not_black(env):
    image = env.reset()[IMAGE_KEY]
    left, right = image[..., :16], image[..., 16:]
    assert left.float().mean() > 20 and right.float().mean() > 20
    assert (left.float() - right.float()).abs().mean() > 10


def test_corner_view_is_flipped_right_side_up():
    from aed_rl.collectors import CameraRig

    env = MetaWorldEnv("reach-v3", image_size=16, cameras=("corner",), seed=0)
    image = env.reset()[IMAGE_KEY]
    model, data = env._sim.model, env._sim.data
    # MuJoCo's image "up" is the camera frame's y axis: Meta-World mounts `corner` with it pointing down.
    assert data.cam_xmat[model.camera("corner").id].reshape(3, 3)[2, 1] < 0
    raw = CameraRig(model, ["corner"], 16)
    upside_down = raw.render(data)
    raw.close()
    env.close()
    assert torch.equal(image, upside_down.flip(1, 2)) and not torch.equal(image, upside_down)


def test_two_envs_in_one_process_render_their_own_scenes():
    a = MetaWorldEnv("reach-v3", image_size=16, seed=0)
    frame_a = a.reset()[IMAGE_KEY]
    b = MetaWorldEnv("window-close-v3", image_size=16, seed=0)
    frame_b = b.reset()[IMAGE_KEY]
    again_a = a._rig.render(a._sim.data)  # same state as frame_a, drawn after b's context was created
    a.close()
    b.close()
    assert torch.equal(again_a, frame_a)
    assert not torch.equal(frame_a, frame_b)


def test_seeded_variations():
    def goals(seed):
        env = MetaWorldEnv("reach-v3", image_size=8, seed=seed)
        out = [env.reset()[STATE_KEY][4:].clone() for _ in range(3)]
        env.close()
        return torch.stack(out)

    first, same, other = goals(1), goals(1), goals(2)
    unseen = make_env("reach-v3", image_size=8, seed=1, task_set_seed=7)
    assert not torch.equal(unseen.reset()[STATE_KEY][4:], first[0])  # another variation set
    unseen.close()
    assert torch.equal(first, same)
    assert not torch.equal(first, other)
    assert not torch.equal(first[0], first[1])  # a new variation per reset


def test_the_variations_are_drawn_once_per_task_and_are_metaworlds_own():
    import metaworld

    from aed_rl.collectors.metaworld_env import task_variations

    MetaWorldEnv("reach-v3", image_size=8).close()
    hits = task_variations.cache_info().hits
    MetaWorldEnv("reach-v3", image_size=8).close()
    assert task_variations.cache_info().hits == hits + 1
    _, cached = task_variations("reach-v3", 0)
    assert [t.data for t in cached] == [t.data for t in metaworld.MT1("reach-v3", seed=0).train_tasks]


def test_a_saved_state_continues_bit_for_bit_here_and_in_another_env_of_the_task():
    def replay(env, actions):  # each step rendered (no frame request)
        steps = [env.step(TensorDict({"action": a}))["next"] for a in actions]
        return [(s[STATE_KEY], s[K.SIMULATOR_STATE_KEY], s["reward"], s[SUCCESS_KEY], s[IMAGE_KEY]) for s in steps]

    torch.manual_seed(0)
    env = MetaWorldEnv("push-v3", image_size=16, seed=3)
    env.reset()
    for a in torch.rand(20, 4) * 2 - 1:  # into the episode, hand and puck moving
        env.step(TensorDict({"action": a}))
    state = env.save_state()
    actions = torch.rand(15, 4) * 2 - 1
    first = replay(env, actions)
    env.load_state(state)
    again = replay(env, actions)
    other = MetaWorldEnv("push-v3", image_size=16, seed=99)
    other.reset()  # another variation, another goal: the state overwrites all of it
    other.load_state(state)
    elsewhere = replay(other, actions)
    for a, b, c in zip(first, again, elsewhere):
        for x, y, z in zip(a, b, c):
            assert torch.equal(x, y) and torch.equal(x, z)
    assert not torch.equal(first[0][1], first[-1][1])  # the replay moved the simulator
    with pytest.raises(ValueError, match=r"MetaWorldEnv\('reach-v3'\).load_state: a state of 'push-v3'"):
        MetaWorldEnv("reach-v3", image_size=8).load_state(state)
    env.close()
    other.close()


def test_expert_succeeds_and_done_comes_after_post_success_steps():
    env = MetaWorldEnv("reach-v3", image_size=8, post_success_steps=3, seed=0)
    td = env.rollout(500, MetaWorldExpert("reach-v3"), break_when_any_done=True)
    env.close()
    success = td["next", SUCCESS_KEY]
    first = int(success.float().argmax())
    assert success.any() and td.shape[0] == first + 4
    assert td["next", "terminated"][-1].item() and not td["next", "done"][:-1].any()


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown task 'reach'.*'reach-v3'"):
        MetaWorldEnv("reach")


def test_every_task_has_an_instruction_and_mt10_is_included():
    import metaworld

    assert set(METAWORLD_TASKS) == set(metaworld.ALL_V3_ENVIRONMENTS)
    assert set(MT10_TASKS) <= set(METAWORLD_TASKS) and len(MT10_TASKS) == 10
    assert all(len(METAWORLD_INSTRUCTIONS[t]) > 10 for t in METAWORLD_TASKS)


def test_mujoco_imported_before_the_backend_choice_gives_an_actionable_error():
    import os
    import subprocess
    import sys

    code = "import mujoco\nfrom aed_rl.collectors import MetaWorldEnv\nMetaWorldEnv('reach-v3')\n"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode != 0
    assert "RenderingUnavailableError" in out.stderr and "import aed_rl (or set MUJOCO_GL)" in out.stderr
