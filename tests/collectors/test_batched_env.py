"""BatchedEnv and evaluate(envs=N): the episode queue, per-slot failures, reproducibility, TorchRL's Collector."""
import json

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, Transform, TransformedEnv

from aed_rl import keys as K
from aed_rl.collectors import make_env, make_expert
from aed_rl.collectors.batched_env import BatchedEnv, EpisodeStart
from aed_rl.collectors.episode_log import EPISODE_LOG_NAME
from aed_rl.collectors.evaluation import evaluate, evaluation_env, evaluation_seed, run_episode
from test_evaluation import SMALL, _make_tiny_policy, _RaiseAtStep

pytestmark = pytest.mark.render
FIELDS = ("task", "episode", "seed", "success", "length", "error")


def _strip(out):
    return [{k: r[k] for k in FIELDS} for r in out["records"]]


def _recording(policy, actions):
    policy.register_forward_hook(lambda module, args, output: actions.append(output.get(K.ACTION_KEY).clone()))
    return policy


class _RecordKeys(Transform):
    """Records which keys each action tensordict carries into the env."""

    def __init__(self, seen):
        super().__init__()
        self.seen = seen

    def _inv_call(self, tensordict):
        self.seen.append(K.FRAME_REQUEST_KEY in tensordict.keys(True))
        return tensordict


@pytest.mark.slow
def test_the_queue_runs_the_sequential_episodes_with_their_seeds():
    args = dict(policy=make_expert, tasks=["point_mass-easy", "reach-v3"], episodes_per_task=5, max_steps=40,
                env_kwargs=SMALL, progress=False)
    sequential = evaluate(**args, envs=1)
    batched = evaluate(**args, envs=3)
    assert _strip(batched) == _strip(sequential)  # the expert is deterministic: same episodes, same outcomes
    assert [r["seed"] for r in batched["records"][:5]] == [evaluation_seed(0, "point_mass-easy", e) for e in range(5)]
    assert batched["settings"]["envs"] == 3


@pytest.mark.slow
def test_one_env_is_bit_identical_to_run_episode():
    policy = _make_tiny_policy()
    env, limit = evaluation_env("reach-v3", max_steps=10, **SMALL)
    sequential = [run_episode(env, policy, limit, evaluation_seed(0, "reach-v3", e)).get(K.ACTION_KEY)
                  for e in range(3)]
    env.close()
    actions = []
    out = evaluate(_recording(policy, actions), "reach-v3", 3, max_steps=10, env_kwargs=SMALL, envs=1,
                   progress=False)
    assert [r["length"] for r in out["records"]] == [10] * 3
    assert torch.equal(torch.cat(actions).reshape(3, 10, 4), torch.stack(sequential))


@pytest.mark.slow
def test_a_fixed_number_of_envs_is_reproducible_and_each_slot_starts_its_episode_afresh():
    policy = _make_tiny_policy(execute_steps=4)
    runs = []
    for _ in range(2):
        actions, plan_steps = [], []

        def record(module, args, output):
            actions.append(output.get(K.ACTION_KEY).clone())
            plan_steps.append(output.get(K.PLAN_STEP_KEY).tolist())

        policy.register_forward_hook(record)
        out = evaluate(policy, "reach-v3", 3, max_steps=6, env_kwargs=SMALL, envs=2, progress=False)
        policy._forward_hooks.clear()
        runs.append((_strip(out), torch.stack(actions)))
    assert runs[0][0] == runs[1][0] and torch.equal(runs[0][1], runs[1][1])
    # slot 0 runs episodes 0 then 2 (a fresh plan at its start: is_init True in its row), slot 1 episode 1 then idles
    assert [steps[0] for steps in plan_steps] == [0, 1, 2, 3, 0, 1] * 2
    assert [steps[1] for steps in plan_steps][:6] == [0, 1, 2, 3, 0, 1]


def test_an_env_raising_mid_batch_fails_only_its_episode():
    built = []

    def factory(task, **kwargs):  # the second env built (slot 1: episode 1) raises at step 5 of its first episode
        env = make_env(task, **kwargs)
        built.append(env)
        return TransformedEnv(env, _RaiseAtStep(RuntimeError, episode=1 if len(built) == 2 else -1))

    args = dict(policy=make_expert, tasks="point_mass-easy", episodes_per_task=5, max_steps=30, env_kwargs=SMALL,
                progress=False)
    with pytest.warns(RuntimeWarning, match="point_mass-easy episode 1 failed: RuntimeError: mjWARN_BADQACC"):
        out = evaluate(**args, envs=3, env_factory=factory)
    reference = _strip(evaluate(**args, envs=1))
    reference[1].update(success=False, length=None, error="RuntimeError: mjWARN_BADQACC: simulation unstable at step 5")
    assert _strip(out) == reference
    assert len(built) == 4  # three slots, and slot 1 rebuilt


def test_an_interrupted_batched_evaluation_resumes(tmp_path):
    args = dict(policy=make_expert, tasks="point_mass-easy", episodes_per_task=5, max_steps=30, env_kwargs=SMALL,
                envs=2, progress=False)
    whole = evaluate(**args, out_dir=tmp_path / "whole")
    log = tmp_path / "resumed" / EPISODE_LOG_NAME

    def interrupting(task, **kwargs):  # every env is killed at step 5 of its second episode
        return TransformedEnv(make_env(task, **kwargs), _RaiseAtStep(KeyboardInterrupt, episode=2))

    with pytest.raises(KeyboardInterrupt):
        evaluate(**args, out_dir=log.parent, env_factory=interrupting)
    kept = [json.loads(line)["record"]["episode"] for line in log.read_text().splitlines()[1:]]
    assert kept == [0, 1]
    resumed = evaluate(**args, out_dir=log.parent, resume=True)
    assert _strip(resumed) == _strip(whole)


def test_every_frame_episodes_get_actions_without_the_frame_request():
    seen = []

    def make():
        return TransformedEnv(make_env("point_mass-easy", **SMALL), _RecordKeys(seen))

    queue = [EpisodeStart(1, every_frame=True), EpisodeStart(2)]
    env = TransformedEnv(BatchedEnv(make, 2, queue, max_steps=3), InitTracker())
    td = env.reset()
    td.set(K.ACTION_KEY, torch.zeros(2, 2)).set(K.FRAME_REQUEST_KEY, torch.zeros(2, dtype=torch.bool))
    env.step(td)
    assert seen == [False, True]  # slot 0 records a video: its env renders every frame
    env.close()


def test_a_collector_runs_over_the_batched_env():
    env = TransformedEnv(BatchedEnv(lambda: make_env("point_mass-easy", max_steps=4, **SMALL), 2), InitTracker())
    policy = TensorDictModule(lambda state: torch.zeros(*state.shape[:-1], 2), in_keys=[K.STATE_KEY],
                              out_keys=[K.ACTION_KEY])
    collector = Collector(env, policy, frames_per_batch=12, total_frames=24)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].batch_size == torch.Size([2, 6])
    is_init = torch.cat([b.get("is_init") for b in batches], 1).squeeze(-1)
    # episodes of 4 steps, auto-reset by the collector in each slot
    assert is_init.tolist() == [[True, False, False, False] * 3] * 2


class _RaiseAtCall(torch.nn.Module):
    """Zero point-mass actions; raises at the ``call``-th call (a policy bug)."""

    def __init__(self, call):
        super().__init__()
        self.call, self.calls = call, 0

    def forward(self, td):
        self.calls += 1
        if self.calls == self.call:
            raise RuntimeError("policy bug")
        return td.set(K.ACTION_KEY, torch.zeros(*td.batch_size, 2))


def test_a_raising_policy_fails_the_running_episodes_and_the_queue_goes_on():
    with pytest.warns(RuntimeWarning, match="episode 1 failed: RuntimeError: policy bug"):
        out = evaluate(_RaiseAtCall(3), "point_mass-easy", 3, max_steps=5, env_kwargs=SMALL, envs=2, progress=False)
    assert [(r["episode"], r["error"], r["length"]) for r in out["records"]] == [
        (0, "RuntimeError: policy bug", None), (1, "RuntimeError: policy bug", None), (2, None, 5)]


def test_batched_video_episodes_keep_every_frame(tmp_path):
    out = evaluate(make_expert, "point_mass-easy", 3, max_steps=6, out_dir=tmp_path, video_episodes=2, envs=2,
                   env_kwargs=SMALL, progress=False)
    videos = [r["video"] for r in out["records"]]
    assert videos[0] and videos[1] and videos[2] is None
    assert all((tmp_path / "videos" / v.split("/")[-1]).stat().st_size > 0 for v in videos[:2])


def test_an_env_that_does_not_build_fails_only_the_episode_it_was_built_for():
    """As sequentially: the first env raising at construction fails episode 0; the others run on rebuilt envs,
    whichever slot a failing build belongs to."""
    from aed_rl.collectors import make_env

    for fail_at in (1, 2):  # the env evaluate builds first, then a slot's own
        calls = []

        def factory(task, **kw):
            calls.append(1)
            if len(calls) == fail_at:
                raise RuntimeError("mujoco.FatalError: simulated instability")
            return make_env(task, **kw)

        out = evaluate(make_expert, "point_mass-easy", 3, max_steps=3, progress=False, envs=2,
                       env_kwargs={"image_size": 8}, env_factory=factory)
        errors = [r["error"] for r in out["records"]]
        assert sum(e is not None for e in errors) == 1 and "instability" in next(e for e in errors if e), errors
        assert [r["episode"] for r in out["records"]] == [0, 1, 2]
