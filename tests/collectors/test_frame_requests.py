"""Frames on request: real Meta-World / dm_control envs render only the requested frames, and a policy that
requests its frames acts bit for bit as it does when every frame is rendered."""
import functools

import pytest
import torch
from torchrl.envs import ExplorationType, InitTracker, ParallelEnv, SerialEnv, TransformedEnv, set_exploration_type
from torchrl.envs.utils import check_env_specs

from aed_rl import keys as K
from aed_rl.collectors import DMControlTaskEnv, MetaWorldEnv
from aed_rl.collectors.frame_requests import RenderEveryFrame
from aed_rl.config import get_preset
from aed_rl.modules import (
    AEDPolicy,
    AEDWorldActionModel,
    ChunkPolicy,
    ConvVideoVAE,
    FASTActionTokenizer,
    FlowMatchingActionModel,
    FlowMatchingSampler,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)

pytestmark = pytest.mark.render
S = 16


def _count_renders(env):
    """Wraps the env's camera rig: returns the list that collects one entry per render."""
    calls, render = [], env._rig.render
    env._rig.render = lambda data: (calls.append(1), render(data))[1]
    return calls


def _request(td, flag):
    return td.set(K.FRAME_REQUEST_KEY, torch.tensor(flag))


@pytest.mark.parametrize("make", [lambda: MetaWorldEnv("reach-v3", image_size=S, max_steps=20, seed=3),
                                  lambda: DMControlTaskEnv("point_mass-easy", image_size=S, max_steps=20, seed=3)],
                         ids=["metaworld", "dm_control"])
def test_a_step_renders_only_when_asked_and_a_reset_always_renders(make):
    env, reference = make(), make()  # reference: the same episode, every frame rendered
    calls = _count_renders(env)
    td, ref = env.reset(), reference.reset()
    assert len(calls) == 1 and td[K.FRAME_RENDERED_KEY] and torch.equal(td[K.IMAGE_KEY], ref[K.IMAGE_KEY])
    assert td[K.FRAME_REQUEST_KEY]  # the default request for the next step
    action = 0.5 * torch.ones(env.action_spec.shape)
    for flag in (False, True, False, None, True):
        td = td.set("action", action)
        if flag is None:
            td = td.exclude(K.FRAME_REQUEST_KEY)  # absent: render
        else:
            _request(td, flag)
        before = len(calls)
        td = env.step(td)["next"]
        ref = reference.step(ref.set("action", action))["next"]
        rendered = flag is not False
        assert len(calls) - before == rendered and bool(td[K.FRAME_RENDERED_KEY]) is rendered
        if rendered:
            assert torch.equal(td[K.IMAGE_KEY], ref[K.IMAGE_KEY]) and td[K.IMAGE_KEY].float().mean() > 10
        else:
            assert td[K.IMAGE_KEY].shape == ref[K.IMAGE_KEY].shape and not td[K.IMAGE_KEY].any()
        assert torch.equal(td[K.STATE_KEY], ref[K.STATE_KEY]) and td[K.FRAME_REQUEST_KEY]
    before = len(calls)
    _request(td, False)
    env.reset(td)
    assert len(calls) - before == 1  # whatever the request
    env.close()
    reference.close()


def test_render_every_frame_overrides_the_requests():
    env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=S, max_steps=5, seed=0), RenderEveryFrame())
    rollout = env.rollout(4, lambda td: _request(td.set("action", torch.zeros(4)), False))
    assert rollout["next", K.FRAME_RENDERED_KEY].all() and not rollout[K.FRAME_REQUEST_KEY].any()
    env.close()


def _every_other(td):
    """A batched policy: env b asks for the next frame at steps t with t % 2 == b."""
    count = td["step_count"].squeeze(-1)
    td.set("action", torch.zeros(*td.batch_size, 4))
    return td.set(K.FRAME_REQUEST_KEY, count % 2 == torch.arange(td.batch_size[0]))


def _requests_reach_each_worker(batched):
    from torchrl.envs import StepCounter

    env = TransformedEnv(batched, StepCounter())
    check_env_specs(env)
    rollout = env.rollout(4, _every_other)
    rendered = rollout["next", K.FRAME_RENDERED_KEY]
    assert torch.equal(rendered, rollout[K.FRAME_REQUEST_KEY])
    assert rendered.tolist() == [[True, False, True, False], [False, True, False, True]]
    assert torch.equal(rollout["next", K.IMAGE_KEY].flatten(2).amax(-1) > 0, rendered)
    env.close()


_small_env = functools.partial(MetaWorldEnv, "reach-v3", image_size=S, max_steps=10, seed=0)  # picklable (spawn)


def test_specs_hold_and_requests_reach_the_workers_of_a_serial_env():
    check_env_specs(TransformedEnv(_small_env(), InitTracker()))
    _requests_reach_each_worker(SerialEnv(2, _small_env))


@pytest.mark.slow
def test_requests_reach_the_workers_of_a_parallel_env():
    _requests_reach_each_worker(ParallelEnv(2, _small_env, mp_start_method="spawn"))


# -- exactness: the same episode, frames on request vs every frame -----------------------------------------
def _aed_policy(request_frames, execute_steps):
    torch.manual_seed(0)
    cfg = get_preset("tiny")  # H_h = 8, V = 4: k = 2
    vae = ConvVideoVAE(S, latent_channels=8, width=16, stages=2).freeze()
    tok = FASTActionTokenizer.fit(torch.rand(300, 4) * 2 - 1, vocab_size=64, max_tokens=cfg.max_tokens)
    model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=7, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=16)
    return AEDPolicy(model, vae=vae, tokenizer=tok, aggregator=HistoryActionAggregator([True] * 3 + [False], cfg.intervals),
                     instruction_encoder=HashingInstructionEncoder(embed_dim=16), history=cfg.history,
                     execute_steps=execute_steps, steps=2, action_low=-torch.ones(4), action_high=torch.ones(4),
                     request_frames=request_frames)


def _chunk_policy(request_frames, execute_steps):
    torch.manual_seed(0)
    vae = ConvVideoVAE(S, latent_channels=8, width=16, stages=2).freeze()
    model = FlowMatchingActionModel(action_dim=4, state_dim=7, latent_channels=8, latent_tokens=vae.latent_tokens(),
                                    text_dim=16, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)
    return ChunkPolicy(FlowMatchingSampler(model, steps=2, cached=False), vae=vae,
                       instruction_encoder=HashingInstructionEncoder(embed_dim=16), execute_steps=execute_steps,
                       action_low=-torch.ones(4), action_high=torch.ones(4), request_frames=request_frames)


def _episode(make_policy, request_frames, execute_steps, mode, steps=40):
    """One seeded episode (two, the env auto-resetting after 25 steps) of reach-v3 at 16 px."""
    policy = make_policy(request_frames, execute_steps)
    env = TransformedEnv(MetaWorldEnv("reach-v3", image_size=S, max_steps=25, seed=7), InitTracker())
    env.set_seed(7)
    torch.manual_seed(11)
    with set_exploration_type(mode):
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    env.close()
    return rollout


@pytest.mark.slow
@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM], ids=["deterministic", "seeded"])
@pytest.mark.parametrize("kind, execute_steps, rendered_share", [("aed", 4, 1 / 2), ("aed", 3, 1.0), ("chunk", 4, 1 / 4)])
def test_frames_on_request_give_the_actions_and_results_of_every_frame(kind, execute_steps, rendered_share, mode):
    make = _aed_policy if kind == "aed" else _chunk_policy
    on = _episode(make, True, execute_steps, mode)
    every = _episode(make, False, execute_steps, mode)
    assert torch.equal(on["action"], every["action"])
    for key in (("next", "reward"), ("next", K.SUCCESS_KEY), ("next", "done"), ("next", K.STATE_KEY)):
        assert torch.equal(on[key], every[key]), key
    assert every["next", K.FRAME_RENDERED_KEY].all()
    # the observations the policy saw: a reset (is_init) always renders, other steps as requested
    seen = torch.cat([on[K.FRAME_RENDERED_KEY]])
    assert seen[on["is_init"].squeeze(-1)].all()
    share = seen[~on["is_init"].squeeze(-1)].float().mean().item()
    assert abs(share - rendered_share) < 0.1, share
    assert torch.equal(on[K.IMAGE_KEY][seen], every[K.IMAGE_KEY][seen]) and not on[K.IMAGE_KEY][~seen].any()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # TorchRL's own weight-updater deprecations
def test_a_torchrl_collector_renders_only_the_requested_frames_across_auto_resets():
    from torchrl.collectors import Collector

    policy = _chunk_policy(True, execute_steps=4)
    collector = Collector(lambda: TransformedEnv(MetaWorldEnv("reach-v3", image_size=S, max_steps=6, seed=0),
                                                 InitTracker()), policy, frames_per_batch=10, total_frames=20)
    try:
        batch = torch.cat(list(collector))  # 20 steps: episodes of 6 steps, 3 auto-resets, across 2 batches
        is_init = batch["is_init"].squeeze(-1)
        assert is_init.nonzero().flatten().tolist() == [0, 6, 12, 18]
        steps = torch.arange(20) % 6  # episode step of each observation
        assert torch.equal(batch[K.FRAME_RENDERED_KEY], steps % 4 == 0)
    finally:
        collector.shutdown()


@pytest.mark.slow
def test_a_batched_evaluation_with_frame_requests_is_that_of_every_frame_and_its_videos_have_every_frame(tmp_path):
    """Requests and batching together: ``evaluate(envs=2)`` of a requesting AED policy gives the records of
    the same policy rendering every frame, and the recorded episode's video has no unrendered (black) frame."""
    import imageio.v3 as iio

    from aed_rl.collectors import evaluate

    def run(request_frames, out):
        policy = _aed_policy(request_frames, execute_steps=4)
        # 11 steps: an episode's last frame is not read (odd t), and the slot that idles after it starts
        # no episode, so the policy must not ask it for a frame
        return evaluate(policy, "reach-v3", 3, out_dir=out, max_steps=11, envs=2, video_episodes=1, progress=False,
                        env_kwargs={"image_size": S})["records"]

    on, every = run(True, tmp_path / "on"), run(False, tmp_path / "every")
    strip = lambda records: [{k: v for k, v in r.items() if k != "video"} for r in records]  # noqa: E731
    assert strip(on) == strip(every) and all(r["error"] is None for r in on)
    (video,) = [tmp_path / "on" / "videos" / r["video"].split("/")[-1] for r in on if r["video"]]
    frames = iio.imread(video, index=None)  # [F, H, W, 3]: MP4 with the [video] extra, else a GIF
    assert len(frames) >= 11 and all(frame.mean() > 10 for frame in frames)
