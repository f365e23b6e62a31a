import pytest
import torch

from aed_rl.modules.experts import (
    ACTION,
    FIRST_FRAME,
    FUTURE_VIDEO,
    PREFIX,
    MixtureOfTransformers,
    Stream,
    TimeEmbedding,
    current_layer_name,
    joint_mask,
)

R, FU, P, H = 3, 6, 2, 4


def _make_mot():
    torch.manual_seed(0)
    return MixtureOfTransformers(24, 16, layers=2, heads=2, head_dim=8, context_dim=12)


def _run(mot, video_x, action_x):
    B = video_x.shape[0]
    tv = mot.video_time(torch.full((B,), 0.3))[1]
    ta = mot.action_time(torch.full((B,), 0.7))[1]
    v0, a0 = mot.video_time(torch.zeros(B))[1], mot.action_time(torch.zeros(B))[1]
    video = Stream(video_x, [(FIRST_FRAME, R), (FUTURE_VIDEO, FU)], [v0, tv])
    action = Stream(action_x, [(PREFIX, P), (ACTION, H)], [a0, ta])
    context = torch.ones(B, 2, 12)
    xv, xa, _ = mot(video, action, context)
    return xv, xa


# Perturbations are random, not constant: a per-token LayerNorm erases a constant shift.
def _inputs():
    g = torch.Generator().manual_seed(1)
    return torch.randn(2, R + FU, 24, generator=g), torch.randn(2, P + H, 16, generator=g)


def test_visibility_table():
    groups = torch.tensor([FIRST_FRAME, FUTURE_VIDEO, PREFIX, ACTION])
    m = joint_mask(groups, groups)
    assert m.tolist() == [
        [True, False, False, False],
        [True, True, False, False],
        [True, False, True, False],
        [True, False, True, True],
    ]


def test_video_never_sees_actions():
    mot = _make_mot()
    xv, xa = _inputs()
    ref_v, ref_a = _run(mot, xv, xa)
    bumped = xa.clone()
    bumped[:, P:] += torch.randn_like(bumped[:, :1]) * 3.0  # perturb the noisy action tokens
    out_v, out_a = _run(mot, xv, bumped)
    torch.testing.assert_close(out_v, ref_v)
    torch.testing.assert_close(out_a[:, :P], ref_a[:, :P])  # the prefix does not see actions either
    assert not torch.allclose(out_a[:, P:], ref_a[:, P:])


def test_first_frame_does_not_see_future_and_actions_do_not_see_future():
    mot = _make_mot()
    xv, xa = _inputs()
    ref_v, ref_a = _run(mot, xv, xa)
    bumped = xv.clone()
    bumped[:, R:] += torch.randn_like(bumped[:, :1]) * 3.0  # perturb the future (noisy) video tokens
    out_v, out_a = _run(mot, bumped, xa)
    torch.testing.assert_close(out_v[:, :R], ref_v[:, :R])
    torch.testing.assert_close(out_a, ref_a)
    assert not torch.allclose(out_v[:, R:], ref_v[:, R:])


def test_first_frame_reaches_everyone():
    mot = _make_mot()
    xv, xa = _inputs()
    ref_v, ref_a = _run(mot, xv, xa)
    bumped = xv.clone()
    bumped[:, :R] += torch.randn_like(bumped[:, :1]) * 3.0
    out_v, out_a = _run(mot, bumped, xa)
    assert not torch.allclose(out_v[:, R:], ref_v[:, R:])
    assert not torch.allclose(out_a[:, :P], ref_a[:, :P])
    assert not torch.allclose(out_a[:, P:], ref_a[:, P:])


def test_prefix_does_not_reach_video():
    mot = _make_mot()
    xv, xa = _inputs()
    ref_v, ref_a = _run(mot, xv, xa)
    bumped = xa.clone()
    bumped[:, :P] += torch.randn_like(bumped[:, :1]) * 3.0
    out_v, out_a = _run(mot, xv, bumped)
    torch.testing.assert_close(out_v, ref_v)
    assert not torch.allclose(out_a[:, P:], ref_a[:, P:])


def test_cached_action_step_equals_general_path():
    mot = _make_mot()
    g = torch.Generator().manual_seed(2)
    B = 2
    first, prefix, actions = torch.randn(B, R, 24, generator=g), torch.randn(B, P, 16, generator=g), torch.randn(B, H, 16, generator=g)
    context = torch.randn(B, 2, 12, generator=g)
    v0, a0 = mot.video_time(torch.zeros(B))[1], mot.action_time(torch.zeros(B))[1]
    ta = mot.action_time(torch.full((B,), 0.7))[1]
    _, _, past = mot(Stream(first, [(FIRST_FRAME, R)], [v0]), None, context, return_cache=True)
    _, _, with_prefix = mot(None, Stream(prefix, [(PREFIX, P)], [a0]), context, past=past, return_cache=True)
    past.keys = [torch.cat(kv, 2) for kv in zip(past.keys, with_prefix.keys)]
    past.values = [torch.cat(kv, 2) for kv in zip(past.values, with_prefix.values)]
    past.groups = torch.cat([past.groups, with_prefix.groups])
    _, ref, _ = mot(None, Stream(actions, [(ACTION, H)], [ta]), context, past=past)
    fast, _ = mot.cached_action_step(actions, mot.step_modulations(ta), past)
    torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_time_embedding_in_half_precision_keeps_the_float32_sinusoids(dtype):
    # 1000 tau reaches 1000 rad, where bf16 steps by 4 and fp16 by 0.5: sinusoids computed in the
    # parameters' dtype are off by ~27 % (bf16) and ~5 % (fp16) here; in float32, only the MLP's rounding is left
    torch.manual_seed(0)
    reference = TimeEmbedding(32)
    low = TimeEmbedding(32)
    low.load_state_dict(reference.state_dict())
    low.to(dtype)
    tau = torch.rand(64)
    for expected, got in zip(reference(tau), low(tau)):
        assert got.dtype == dtype
        assert float((got.double() - expected.double()).norm() / expected.double().norm()) < 0.02


def test_a_state_dict_from_before_the_joint_layers_loads_and_gives_the_same_outputs():
    """``video_layers.<i>.*`` / ``action_layers.<i>.*`` (each expert's layers in a list of their own) load as
    ``layers.<i>.video.*`` / ``.action.*``; one depth's two layers are one module now."""
    mot = _make_mot()
    former = {key.replace("layers.0.video.", "video_layers.0.").replace("layers.1.video.", "video_layers.1.")
              .replace("layers.0.action.", "action_layers.0.").replace("layers.1.action.", "action_layers.1."): value
              for key, value in mot.state_dict().items()}
    assert "video_layers.1.qkv.weight" in former and not any(key.startswith("layers.") for key in former)
    assert {current_layer_name(key) for key in former} == set(mot.state_dict())
    torch.manual_seed(5)
    fresh = MixtureOfTransformers(24, 16, layers=2, heads=2, head_dim=8, context_dim=12)
    fresh.load_state_dict(former)
    for got, want in zip(_run(fresh, *_inputs()), _run(mot, *_inputs())):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
