"""evaluate(): real Meta-World / dm_control rollouts of scripted experts and an untrained AEDPolicy."""
import functools
import json
import os

import mujoco
import pytest
import torch
from torchrl.envs import Transform, TransformedEnv

from aed_rl import keys as K
from aed_rl.collectors import make_env, make_expert
from aed_rl.collectors.episode_log import EPISODE_LOG_NAME
from aed_rl.collectors.evaluation import EVAL_TASK_SET_SEED, evaluate, evaluation_seed
from aed_rl.config import get_preset
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)

pytestmark = pytest.mark.render
SMALL = {"image_size": 16}


class _RaiseAtStep(Transform):
    """Raises like an unstable simulator at step ``step`` of the env's ``episode``-th episode."""

    def __init__(self, error, episode=2, step=5):
        super().__init__()
        self.error, self.episode, self.step, self.resets, self.count = error, episode, step, 0, 0

    def _reset(self, tensordict, tensordict_reset):
        self.resets, self.count = self.resets + 1, 0
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        self.count += 1
        if self.resets == self.episode and self.count == self.step:
            raise self.error("mjWARN_BADQACC: simulation unstable at step 5\nsecond line")
        return next_tensordict


def _make_raising_env_factory(error):
    def factory(task, **kwargs):
        """A real env whose second episode raises (the env evaluate rebuilds afterwards starts afresh)."""
        return TransformedEnv(make_env(task, **kwargs), _RaiseAtStep(error))

    return factory


class _EndOnHighAction(Transform):
    """Ends an episode in success when the action's first component exceeds 0.8: a random policy's
    episodes then last a random number of steps, set by the policy's noise."""

    def _step(self, tensordict, next_tensordict):
        high = tensordict.get(K.ACTION_KEY)[..., :1] > 0.8
        next_tensordict.set(K.SUCCESS_KEY, high.squeeze(-1))
        for key in ("terminated", "done"):
            next_tensordict.set(key, next_tensordict.get(key) | high)
        return next_tensordict


class _RandomPolicy(torch.nn.Module):
    def forward(self, td):
        return td.set(K.ACTION_KEY, torch.rand(*td.batch_size, 2) * 2 - 1)


def _coin_env(task, error=None, **kwargs):
    env = TransformedEnv(make_env(task, **kwargs), _EndOnHighAction())
    return env.append_transform(_RaiseAtStep(error, episode=2, step=1)) if error else env


def _make_tiny_policy(task="reach-v3", execute_steps=4):
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    vae = ConvVideoVAE(SMALL["image_size"], latent_channels=8, width=16, stages=2).freeze()
    tok = FASTActionTokenizer.fit(torch.rand(300, 4) * 2 - 1, vocab_size=64, max_tokens=cfg.max_tokens)
    env = make_env(task, max_steps=1, **SMALL)
    state_dim = env.observation_spec[K.STATE_KEY].shape[-1]
    env.close()
    model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=state_dim, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=16)
    aggregator = HistoryActionAggregator([True] * 3 + [False], cfg.intervals)
    return AEDPolicy(model, vae=vae, tokenizer=tok, aggregator=aggregator,
                     instruction_encoder=HashingInstructionEncoder(embed_dim=16), history=cfg.history,
                     execute_steps=execute_steps, steps=2, action_low=-torch.ones(4), action_high=torch.ones(4))


class _ExitOnFirstAction(torch.nn.Module):
    def forward(self, td):
        os._exit(3)  # what a MuJoCo abort does to a worker: no Python exception, the process is gone


def _make_dying_policy(task):
    return _ExitOnFirstAction()


class _NonFiniteAtCall(torch.nn.Module):
    """Zero point-mass actions, but ``[nan, 0]`` at the ``call``-th call."""

    def __init__(self, call):
        super().__init__()
        self.call, self.calls = call, 0

    def forward(self, td):
        self.calls += 1
        action = torch.tensor([float("nan") if self.calls == self.call else 0.0, 0.0])
        return td.set(K.ACTION_KEY, action.expand(*td.batch_size, 2))


class _RecordActions(Transform):
    def __init__(self, actions):
        super().__init__()
        self.actions = actions

    def _inv_call(self, tensordict):
        self.actions.append(tensordict.get(K.ACTION_KEY).clone())
        return tensordict


class TestEvaluate:
    def test_expert_succeeds_and_writes_results(self, tmp_path):
        out = evaluate(make_expert, ["reach-v3", "point_mass-easy"], 3, out_dir=tmp_path, env_kwargs=SMALL,
                       progress=False)
        assert out["mean_success_rate"] >= 0.8
        for task in ("reach-v3", "point_mass-easy"):
            row = out["tasks"][task]
            low, high = row["ci95"]
            assert row["episodes"] == 3 and 0 <= low <= row["success_rate"] <= high <= 1
            assert row["mean_length"] > 0 and row["failures"] == []
        saved = json.loads((tmp_path / "results.json").read_text())
        assert saved["mean_success_rate"] == out["mean_success_rate"]
        assert saved["settings"]["task_set_seed"] == EVAL_TASK_SET_SEED
        assert len(saved["records"]) == 6 and all(r["error"] is None for r in saved["records"])
        table = (tmp_path / "results.md").read_text()
        assert "| reach-v3 |" in table and "95 % CI" in table and "**mean**" in table
        assert out["env_steps"] == sum(r["length"] for r in out["records"]) > 0

    @pytest.mark.parametrize("error", [RuntimeError, mujoco.FatalError])
    def test_raising_episode_is_a_failure_and_evaluation_goes_on(self, error):
        name = error.__name__
        with pytest.warns(RuntimeWarning, match=f"reach-v3 episode 1 failed: {name}"):
            out = evaluate(make_expert, "reach-v3", 3, env_kwargs=SMALL, env_factory=_make_raising_env_factory(error),
                           envs=1, progress=False)
        row = out["tasks"]["reach-v3"]
        assert row["episodes"] == 3 and row["successes"] == 2
        assert row["failures"] == [f"episode 1: {name}: mjWARN_BADQACC: simulation unstable at step 5"]
        failed = out["records"][1]
        assert failed["error"].startswith(name) and failed["length"] is None and not failed["success"]
        assert [r["success"] for r in out["records"]] == [True, False, True]  # the env was rebuilt after the error
        assert len(row["failures"]) == 1 and row["mean_length"] > 0

    def test_env_that_cannot_be_built_fails_each_episode(self):
        def broken(task, **kwargs):
            raise OSError("no GL context")

        with pytest.warns(RuntimeWarning, match="no GL context"):
            out = evaluate(make_expert, "reach-v3", 2, env_factory=broken, progress=False)
        assert out["tasks"]["reach-v3"]["failures"] == ["episode 0: OSError: no GL context",
                                                       "episode 1: OSError: no GL context"]
        assert out["mean_success_rate"] == 0.0

    def test_untrained_aed_policy_replans_with_finite_actions(self, tmp_path):
        policy = _make_tiny_policy()
        actions, plan_steps = [], []

        def record(module, args, output):
            actions.append(output.get(K.ACTION_KEY).clone())
            plan_steps.append(int(output.get(K.PLAN_STEP_KEY)))

        policy.register_forward_hook(record)
        out = evaluate(policy, "reach-v3", 2, max_steps=12, out_dir=tmp_path, video_episodes=1, env_kwargs=SMALL,
                       envs=1, progress=False)
        assert [r["length"] for r in out["records"]] == [12, 12]
        assert all(torch.isfinite(a).all() for a in actions) and len(actions) == 24
        # plan, execute 4, replan, ...; every episode starts with a fresh plan
        assert plan_steps == [0, 1, 2, 3] * 3 * 2
        video = out["records"][0]["video"]
        assert video is not None and out["records"][1]["video"] is None
        assert (tmp_path / "videos").is_dir() and tmp_path.joinpath("videos", video.split("/")[-1]).stat().st_size > 0

    def test_parallel_workers_give_the_same_episodes(self):
        serial = evaluate(make_expert, "point_mass-easy", 4, env_kwargs=SMALL, max_steps=60, progress=False)
        parallel = evaluate(make_expert, "point_mass-easy", 4, env_kwargs=SMALL, max_steps=60, workers=2,
                            progress=False)
        strip = [{k: r[k] for k in ("task", "episode", "seed", "success", "length")} for r in serial["records"]]
        assert strip == [{k: r[k] for k in ("task", "episode", "seed", "success", "length")}
                         for r in parallel["records"]]

    def test_a_dying_worker_raises_instead_of_hanging(self):
        with pytest.raises(RuntimeError, match="worker process died"):
            evaluate(_make_dying_policy, "point_mass-easy", 2, env_kwargs=SMALL, max_steps=5, workers=2,
                     progress=False)

    def test_an_interrupted_evaluation_resumes_with_the_episodes_an_uninterrupted_one_gives(self, tmp_path):
        args = dict(policy=make_expert, tasks="point_mass-easy", episodes_per_task=4, env_kwargs=SMALL, max_steps=60,
                    envs=1, progress=False)
        whole = evaluate(**args, out_dir=tmp_path / "whole")
        log = tmp_path / "resumed" / EPISODE_LOG_NAME
        with pytest.raises(KeyboardInterrupt):  # a kill during episode 1
            evaluate(**args, out_dir=log.parent, env_factory=_make_raising_env_factory(KeyboardInterrupt))
        assert len(log.read_text().splitlines()) == 1 + 1
        with log.open("a") as f:
            f.write('{"seconds": 3.0, "record": {"task": "point_')  # a line cut short by the kill

        envs = []

        def counting(task, **kwargs):
            envs.append(TransformedEnv(make_env(task, **kwargs), _RaiseAtStep(RuntimeError, episode=-1)))
            return envs[-1]

        resumed = evaluate(**args, out_dir=log.parent, env_factory=counting, resume=True)
        assert sum(env.transform.resets for env in envs) == 3  # episode 0 did not run again
        fields = ("task", "episode", "seed", "success", "length")
        assert [{k: r[k] for k in fields} for r in resumed["records"]] == [{k: r[k] for k in fields}
                                                                          for r in whole["records"]]
        assert resumed["tasks"] == whole["tasks"] and resumed["env_steps"] == whole["env_steps"]
        assert len(log.read_text().splitlines()) == 1 + 4  # the cut line is gone
        assert json.loads((log.parent / "results.json").read_text())["mean_success_rate"] == whole["mean_success_rate"]
        again = evaluate(**args, out_dir=log.parent, resume=True, workers=2)  # all done: nothing runs
        assert again["records"] == resumed["records"]

        with pytest.raises(ValueError, match=r"episodes.jsonl: logged under other settings \(episodes_per_task differ"):
            evaluate(**(args | dict(episodes_per_task=5)), out_dir=log.parent, resume=True)
        with pytest.raises(ValueError, match=r"policy_settings differ"):  # another checkpoint
            evaluate(**args, out_dir=log.parent, resume=True, policy_settings={"checkpoint_sha256": "0" * 64})
        # without resume: refused, the finished episodes are kept
        with pytest.raises(ValueError, match=f"{log} holds 4 episodes of an earlier evaluation: resume it"):
            evaluate(**(args | dict(episodes_per_task=1)), out_dir=log.parent)
        assert len(log.read_text().splitlines()) == 1 + 4

    def test_an_interrupted_batched_evaluation_resumes_with_the_episodes_an_uninterrupted_one_gives(self, tmp_path):
        # a batch's noise depends on which episodes share it: an unfinished task runs again from its first episode
        args = dict(policy=_RandomPolicy(), tasks="point_mass-easy", episodes_per_task=6, env_kwargs=SMALL,
                    max_steps=30, envs=2, progress=False)
        whole = evaluate(**args, out_dir=tmp_path / "whole", env_factory=_coin_env)
        assert len({r["length"] for r in whole["records"]}) > 1  # the noise sets the episodes' lengths
        log = tmp_path / "resumed" / EPISODE_LOG_NAME
        with pytest.raises(KeyboardInterrupt):  # a kill during a slot's second episode
            evaluate(**args, out_dir=log.parent, env_factory=functools.partial(_coin_env, error=KeyboardInterrupt))
        assert 1 + 1 <= len(log.read_text().splitlines()) < 1 + 6
        resumed = evaluate(**args, out_dir=log.parent, env_factory=_coin_env, resume=True, workers=2)
        fields = ("task", "episode", "seed", "success", "length")
        assert [{k: r[k] for k in fields} for r in resumed["records"]] == [{k: r[k] for k in fields}
                                                                          for r in whole["records"]]
        assert len(log.read_text().splitlines()) == 1 + 6

    def test_a_shorter_sequential_evaluation_takes_its_episodes_from_a_longer_one(self, tmp_path):
        # the policy's noise sets each episode's length: the first 3 episodes of a 5-episode evaluation are
        # exactly those a 3-episode one runs, so the shorter one runs nothing
        args = dict(policy=_RandomPolicy(), tasks="point_mass-easy", env_kwargs=SMALL, max_steps=30, envs=1,
                    progress=False)
        longer = evaluate(**args, episodes_per_task=5, out_dir=tmp_path / "longer", env_factory=_coin_env)
        fresh = evaluate(**args, episodes_per_task=3, out_dir=tmp_path / "fresh", env_factory=_coin_env)
        fields = ("task", "episode", "seed", "success", "length")
        assert len({r["length"] for r in fresh["records"]}) > 1
        assert [{k: r[k] for k in fields} for r in fresh["records"]] == [{k: r[k] for k in fields}
                                                                        for r in longer["records"][:3]]
        built = []

        def counting(task, **kwargs):
            built.append(task)
            return _coin_env(task, **kwargs)

        reused = evaluate(**args, episodes_per_task=3, out_dir=tmp_path / "reused", env_factory=counting,
                          reuse=[tmp_path / "missing", tmp_path / "longer"])
        assert built == [] and reused["records"] == fresh["records"]
        # its wall time: the source's, as logged, in proportion to the env steps taken from it
        logged = max(json.loads(line)["seconds"] for line in
                     (tmp_path / "longer" / EPISODE_LOG_NAME).read_text().splitlines()[1:])
        share = logged * sum(r["length"] for r in fresh["records"]) / longer["env_steps"]
        assert share <= reused["seconds"] < share + 0.5
        assert len((tmp_path / "reused" / EPISODE_LOG_NAME).read_text().splitlines()) == 1 + 3  # logged as its own
        # a longer one than the source runs the rest; other settings or a batched source are not taken
        more = evaluate(**args, episodes_per_task=7, out_dir=tmp_path / "more", env_factory=counting,
                        reuse=[tmp_path / "longer"])
        assert built == ["point_mass-easy"] and more["records"][:5] == longer["records"]
        assert [{k: r[k] for k in fields} for r in more["records"]] == [
            {k: r[k] for k in fields} for r in evaluate(**args, episodes_per_task=7, env_factory=_coin_env)["records"]]
        for other in (dict(max_steps=29), dict(envs=2)):
            built.clear()
            evaluate(**(args | other), episodes_per_task=2, out_dir=tmp_path / f"other{len(other)}{other}",
                     env_factory=counting, reuse=[tmp_path / "longer"])
            assert built, other

    def test_a_second_evaluation_into_a_busy_out_dir_is_refused(self, tmp_path):
        from aed_rl.files import DirectoryBusy, exclusive_directory

        with exclusive_directory(tmp_path, "aed-rl eval"):  # what a running evaluation holds
            with pytest.raises(DirectoryBusy, match="is in use by another aed-rl eval"):
                evaluate(make_expert, "point_mass-easy", 1, out_dir=tmp_path, progress=False)
        assert not (tmp_path / EPISODE_LOG_NAME).exists()

    def test_a_non_finite_action_is_an_episode_error_and_never_reaches_the_simulator(self):
        executed = []

        def recording(task, **kwargs):  # the inner env: what the simulator is sent
            return TransformedEnv(make_env(task, **kwargs), _RecordActions(executed))

        with pytest.warns(RuntimeWarning, match=r"episode 0 failed: ValueError: the policy returned a non-finite"):
            out = evaluate(_NonFiniteAtCall(3), "point_mass-easy", 2, max_steps=5, env_kwargs=SMALL,
                           env_factory=recording, envs=1, progress=False)
        first, second = out["records"]
        assert first["error"] == "ValueError: the policy returned a non-finite action [nan, 0.0]"
        assert first["length"] is None and not first["success"]
        assert second["error"] is None and second["length"] == 5
        assert len(executed) == 2 + 5 and all(torch.isfinite(a).all() for a in executed)

    def test_a_policy_of_other_sizes_is_refused_before_any_episode(self):
        envs = []

        def counting(task, **kwargs):
            envs.append(TransformedEnv(make_env(task, **kwargs), _RaiseAtStep(RuntimeError, episode=-1)))
            return envs[-1]

        policy = _make_tiny_policy()  # Meta-World's 4-D actions and 7-D states
        with pytest.raises(ValueError, match=r"trained with action size 4, but the env of 'point_mass-easy' has 2"):
            evaluate(policy, "point_mass-easy", 2, max_steps=5, env_kwargs=SMALL, env_factory=counting,
                     progress=False)
        policy.state_dim = 9  # as load_policy records it
        with pytest.raises(ValueError, match=r"trained with state size 9, but the env of 'reach-v3' has 7"):
            evaluate(policy, "reach-v3", 2, max_steps=5, env_kwargs=SMALL, env_factory=counting, progress=False)
        policy.state_dim, policy.image_size, policy.cameras = 7, 16, ["corner"]
        with pytest.raises(ValueError, match=r"image shape \(3, 16, 16\), but the env of 'reach-v3' has \(3, 16, 32\)"):
            evaluate(policy, "reach-v3", 2, max_steps=5, env_kwargs=SMALL, env_factory=counting, progress=False)
        assert sum(env.transform.resets for env in envs) == 0

    def test_evaluation_seeds_differ_from_collection(self):
        seeds = {evaluation_seed(0, task, e) for task in ("reach-v3", "push-v3") for e in range(50)}
        assert len(seeds) == 100
        assert evaluation_seed(1, "reach-v3", 0) != evaluation_seed(0, "reach-v3", 0)

    @pytest.mark.parametrize("kwargs, match", [
        (dict(episodes_per_task=0), "episodes_per_task must be an int >= 1, got 0"),
        (dict(workers=0), "workers must be an int >= 1, got 0"),
        (dict(max_steps=0), "max_steps must be None or an int >= 1, got 0"),
        (dict(max_steps=-1), "max_steps must be None or an int >= 1, got -1"),
        (dict(video_episodes=-1), "video_episodes must be an int >= 0, got -1"),
        (dict(seed=-1), "seed must be an int >= 0, got -1"),
        (dict(task_set_seed=-1), "task_set_seed must be an int >= 0, got -1"),
        (dict(video_episodes=1), "out_dir"),
        (dict(resume=True), "resume=True needs the out_dir"),
    ])
    def test_argument_errors(self, kwargs, match):
        args = dict(policy=make_expert, tasks="reach-v3", episodes_per_task=1, progress=False) | kwargs
        with pytest.raises(ValueError, match=match):
            evaluate(**args)
