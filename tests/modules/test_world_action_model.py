import re

import pytest
import torch

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel, FlowMatchingSampler, tau_grid
from aed_rl.objectives import LossConfig, make_aed_loss, total_loss

# the same data-dependent sizes as conftest's factories
DIMS = dict(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, vocab_size=64, text_dim=12)


def _param_names(model, prefix):
    return {n for n, _ in model.named_parameters() if n.startswith(prefix)}


class TestTrainingForward:
    def test_contract_shapes(self, make_model, make_batch):
        model, td = make_model(), make_batch()
        cfg = get_preset("tiny")
        out = model(td)
        B, V, H = 2, cfg.intervals, cfg.horizon
        assert out[K.ACTION_VELOCITY_KEY].shape == (B, H, DIMS["action_dim"])
        assert out[K.VIDEO_VELOCITY_KEY].shape == (B, V, DIMS["latent_tokens"], DIMS["latent_channels"])
        assert out[K.ACTION_HIDDEN_KEY].shape == (B, H, cfg.model_dim)
        assert out[K.CONDITIONED_EMBEDDING_KEY].shape == (B, V, cfg.model_dim)
        assert set(model.out_keys) <= set(out.keys(include_nested=True))

    def test_everything_trainable_gets_gradient(self, make_model, make_batch):
        model = make_model()
        out = model(make_batch())
        (out[K.ACTION_VELOCITY_KEY].square().mean() + out[K.VIDEO_VELOCITY_KEY].square().mean()).backward()
        no_grad = [n for n, p in model.named_parameters()
                   if p.grad is None and not n.startswith("transition_predictor")]
        assert no_grad == []

    def test_transition_predictor_submodule(self, make_model, make_batch):
        model = make_model(transition_dim=16)
        u = model(make_batch())[K.ACTION_HIDDEN_KEY]
        h = torch.randn(2, 5, 16)
        assert model.transition_predictor(h, u, torch.ones(2, 8, dtype=torch.bool)).shape == (2, 5, 16)
        assert make_model(transition_dim=None).transition_predictor is None

    def test_set_keys(self, make_model, make_batch):
        model = make_model().set_keys(action_velocity="v_a", state=("obs", "s"))
        td = make_batch()
        td["obs", "s"] = td.pop(K.STATE_KEY)
        assert "v_a" in model(td).keys()
        with pytest.raises(ValueError, match="unknown keys"):
            model.set_keys(nope="x")


class TestAblations:
    def test_parameter_sets(self, make_model):
        full = make_model()
        assert _param_names(full, "prefix.action_encoder.table")
        assert _param_names(full, "prefix.memory.compressor") and _param_names(full, "prefix.dictionary_encoder")
        none = make_model(prefix="none")
        assert not _param_names(none, "prefix.")
        assert none.action_encoder is none.visual_memory is none.dictionary_encoder is none.vision_queries is None
        no_vc = make_model(prefix="action_only")
        assert _param_names(no_vc, "prefix.action_encoder") and not _param_names(no_vc, "prefix.memory")
        vision = make_model(prefix="vision_only")
        assert not _param_names(vision, "prefix.action_encoder") and _param_names(vision, "prefix.queries")
        assert vision.vision_queries is vision.prefix.queries and vision.action_encoder is None
        mlp = make_model(action_encoding="mlp")
        assert _param_names(mlp, "prefix.action_encoder.mlp") and not _param_names(mlp, "prefix.action_encoder.table")
        cross = make_model(injection="cross_attention")
        assert _param_names(cross, "mot.layers.0.action.injection_attn")
        assert not _param_names(full, "mot.layers.0.action.injection_attn")
        assert not _param_names(make_model(prefix="none", injection="cross_attention"), "mot.layers.0.action.injection")
        # the dictionary input is read only where an action encoder exists
        assert full.history_keys == no_vc.history_keys == [K.TOKEN_IDS_KEY, K.TOKEN_MASK_KEY]
        assert mlp.history_keys == [K.AGGREGATED_ACTION_KEY] and none.history_keys == vision.history_keys == []
        assert K.TOKEN_IDS_KEY not in none.condition_keys and K.TOKEN_IDS_KEY in full.condition_keys

    def test_memory_source(self, make_model):
        latent, video = make_model(), make_model(memory_source="video_tokens")
        assert latent.visual_memory.token_dim == DIMS["latent_channels"] and latent.memory_pos is not None
        assert video.visual_memory.token_dim == get_preset("tiny").video_dim and video.memory_pos is None

    @pytest.mark.parametrize("conditioning, reads_state", [("token", False), ("token+actions", True)])
    def test_the_action_tokens_read_the_state_only_where_asked(self, make_model, make_batch, conditioning,
                                                               reads_state):
        model = make_model(state_conditioning=conditioning)
        with torch.no_grad():
            model.state_embed.weight.zero_()  # close the context-token path: only the action-token one is left
            model.state_embed.bias.zero_()
            td = make_batch()
            moved = td.clone()
            moved[K.STATE_KEY] = td[K.STATE_KEY] + 1.0
            a, b = (model(x.clone())[K.ACTION_VELOCITY_KEY] for x in (td, moved))
        assert (model.state_to_actions is not None) == reads_state
        assert (not torch.allclose(a, b)) == reads_state

    def test_memory_query_count(self):
        cfg = get_preset("tiny", memory_queries=7)
        model = AEDWorldActionModel.from_config(cfg, **DIMS)
        assert model.visual_memory.queries.shape == (7, cfg.model_dim)

    @pytest.mark.parametrize(
        "switches",
        [dict(prefix="none"), dict(prefix="action_only"), dict(prefix="vision_only"),
         dict(injection="cross_attention"), dict(action_encoding="mlp"), dict(action_encoding="tokens_projected"),
         dict(memory_source="video_tokens"),
         dict(state_conditioning="token+actions"), dict(prefix="none", state_conditioning="token+actions")],
    )
    def test_every_ablation_runs_and_samples(self, make_model, make_batch, switches):
        model = make_model(**switches)
        td = make_batch()
        assert model(td.clone())[K.ACTION_VELOCITY_KEY].shape == (2, 8, 4)
        noise = torch.randn(2, 8, 4)
        cached = FlowMatchingSampler(model, steps=3, cached=True).sample(td, noise)
        uncached = FlowMatchingSampler(model, steps=3, cached=False).sample(td, noise)
        torch.testing.assert_close(cached, uncached, rtol=1e-4, atol=1e-5)


class TestPrefixStages:
    """``prefix_stages``: the analyses' view of the prefix, the same tensors the forward uses."""

    @pytest.mark.parametrize("switches, names", [
        (dict(), {"content", "f_star", "e_v"}), (dict(prefix="action_only"), {"content", "f_star"}),
        (dict(prefix="vision_only"), {"e_v"}), (dict(prefix="none"), set()),
        (dict(action_encoding="mlp"), {"content", "f_star", "e_v"}),
        (dict(memory_source="video_tokens"), {"content", "f_star", "e_v"}),
    ])
    def test_stages_match_the_forward_prefix(self, make_model, make_batch, switches, names):
        model, td = make_model(**switches), make_batch()
        with torch.no_grad():
            stages = model.prefix_stages(td)
            out = model(td.clone())
        assert set(stages) == names
        if names:
            prefix = stages.get("e_v", stages.get("f_star"))
            torch.testing.assert_close(prefix, out[K.CONDITIONED_EMBEDDING_KEY])
        if "content" in names:
            torch.testing.assert_close(stages["content"] + model.action_encoder.position, stages["f_star"])

    def test_content_is_the_pooled_projected_dictionary_rows(self, make_model, make_batch):
        model, td = make_model(), make_batch()
        ids, mask = td[K.TOKEN_IDS_KEY], td[K.TOKEN_MASK_KEY]
        aed = model.action_encoder
        rows = aed.table.weight[ids] * mask.unsqueeze(-1)
        expected = aed.proj(rows.sum(-2) / mask.sum(-1, keepdim=True).clamp_min(1))
        with torch.no_grad():
            torch.testing.assert_close(model.prefix_stages(td)["content"], expected, rtol=1e-5, atol=1e-6)


class TestInference:
    def test_tau_grid(self):
        grid = tau_grid(4, 5.0)
        assert grid[0] == 1 and grid[-1] == 0 and (grid[1:] < grid[:-1]).all()
        torch.testing.assert_close(grid[2], torch.tensor(5 * 0.5 / (1 + 4 * 0.5)))

    def test_cached_equals_uncached(self, make_model, make_batch):
        model, td = make_model(), make_batch(batch=3)
        noise = torch.randn(3, 8, 4)
        cached = FlowMatchingSampler(model, steps=4, cached=True).sample(td, noise)
        uncached = FlowMatchingSampler(model, steps=4, cached=False).sample(td, noise)
        torch.testing.assert_close(cached, uncached, rtol=1e-4, atol=1e-5)

    def test_compiled_equals_eager(self, make_model, make_batch):
        # opt-in torch.compile of the Euler steps after the first (tens of seconds: one test only)
        model, td = make_model(), make_batch()
        noise = torch.randn(2, 8, 4)
        eager = FlowMatchingSampler(model, steps=3).sample(td, noise)
        compiled = FlowMatchingSampler(model, steps=3, compile=True).sample(td, noise)
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-5)

    def test_cached_velocity_equals_training_forward(self, make_model, make_batch):
        # the training forward also runs the future video tokens; actions must not care
        model, td = make_model(), make_batch()
        ref = model(td.clone())[K.ACTION_VELOCITY_KEY]
        v = model.cached_action_velocity(model.prefill(td), td[K.NOISY_ACTION_KEY], td[K.ACTION_TAU_KEY])
        torch.testing.assert_close(v, ref, rtol=1e-4, atol=1e-5)

    @pytest.mark.parametrize("switches", [dict(), dict(injection="cross_attention"),
                                          dict(prefix="none", state_conditioning="token+actions")])
    @pytest.mark.parametrize("cached", [True, False])
    def test_many_chunks_per_observation_are_each_observations_own(self, make_model, make_batch, switches, cached):
        """``sample_many``: chunk ``(b, j)`` from ``noise[b, j]`` is the chunk ``sample`` gives observation ``b``
        from it (the cache repeated, not recomputed, for the ``n`` chunks)."""
        model, td = make_model(**switches), make_batch(batch=3)
        sampler = FlowMatchingSampler(model, steps=3, cached=cached)
        noise = torch.randn(3, 5, 8, 4)
        many = sampler.sample_many(td, 5, noise)
        assert many.shape == (3, 5, 8, 4)
        for j in range(5):
            torch.testing.assert_close(many[:, j], sampler.sample(td, noise[:, j].contiguous()), rtol=1e-4, atol=1e-5)
        assert not torch.allclose(many[:, 0], many[:, 1])  # different noises, different chunks
        with pytest.raises(ValueError, match="n must be a positive int, got 0"):
            sampler.sample_many(td, 0)
        with pytest.raises(ValueError, match=r"noise: expected shape \[3, 2, 8, 4\]"):
            sampler.sample_many(td, 2, noise)

    def test_sampler_module_keys(self, make_model, make_batch):
        model = make_model()
        sampler = FlowMatchingSampler(model, steps=2)
        assert K.TOKEN_IDS_KEY in sampler.in_keys and sampler.out_keys == [K.ACTION_CHUNK_KEY]
        assert sampler(make_batch())[K.ACTION_CHUNK_KEY].shape == (2, 8, 4)


def _cast(td, dtype):
    """``td`` with every float entry cast to ``dtype`` (ids and masks kept)."""
    return td.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)


def _loss_batch(td):
    """``td`` plus the targets the AED loss reads (tiny sizes: H = 8, V = 4; MT features ``[B, V+1, 5, 16]``)."""
    g = torch.Generator().manual_seed(1)
    B, V = td.batch_size[0], get_preset("tiny").intervals
    td = td.clone()
    td[K.ACTION_CHUNK_KEY] = torch.randn(B, get_preset("tiny").horizon, DIMS["action_dim"], generator=g)
    td[K.FUTURE_LATENT_KEY] = torch.randn(B, V, DIMS["latent_tokens"], DIMS["latent_channels"], generator=g)
    td[K.TRANSITION_FEATURES_KEY] = torch.randn(B, V + 1, 5, 16, generator=g)
    return td


def _relative_error(low, reference):
    return float((low.double() - reference.double()).norm() / reference.double().norm())


class TestDtypes:
    """The model after ``.double()``, ``.half()``, ``.bfloat16()``: its computations follow the parameters' dtype."""

    SWITCHES = [dict(), dict(prefix="none"), dict(injection="cross_attention"),
                dict(action_encoding="mlp", memory_source="video_tokens", state_conditioning="token+actions")]
    OUTPUTS = (K.ACTION_VELOCITY_KEY, K.VIDEO_VELOCITY_KEY, K.ACTION_HIDDEN_KEY)

    @pytest.mark.parametrize("switches", SWITCHES)
    def test_float64_gives_the_float32_results(self, make_model, make_batch, switches):
        # same weights, same inputs cast: float32's rounding (~1e-6 here) is all that may differ
        reference, model = make_model(**switches), make_model(**switches).double()
        td, noise = make_batch(), torch.randn(2, 8, 4)
        with torch.no_grad():
            expected, out = reference(td.clone()), model(_cast(td, torch.float64))
        for key in self.OUTPUTS:
            assert out[key].dtype == torch.float64
            torch.testing.assert_close(out[key].float(), expected[key], rtol=1e-5, atol=1e-5)
        chunk32 = FlowMatchingSampler(reference, steps=3).sample(td, noise)
        cached = FlowMatchingSampler(model, steps=3).sample(_cast(td, torch.float64), noise.double())
        uncached = FlowMatchingSampler(model, steps=3, cached=False).sample(_cast(td, torch.float64), noise.double())
        assert cached.dtype == uncached.dtype == torch.float64
        torch.testing.assert_close(cached.float(), chunk32, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(cached, uncached, rtol=1e-10, atol=1e-10)

    @pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
    @pytest.mark.parametrize("switches", SWITCHES)
    def test_half_precision_runs_finite_near_float32(self, make_model, make_batch, switches, dtype):
        reference, model = make_model(**switches), make_model(**switches).to(dtype)
        td, noise = make_batch(), torch.randn(2, 8, 4)
        with torch.no_grad():
            expected, out = reference(td.clone()), model(_cast(td, dtype))
        for key in self.OUTPUTS:
            assert out[key].dtype == dtype and out[key].isfinite().all()
            assert _relative_error(out[key], expected[key]) < 0.05  # 16-bit rounding, not a wrong computation
        chunk32 = FlowMatchingSampler(reference, steps=3).sample(td, noise)
        for cached in (True, False):
            chunk = FlowMatchingSampler(model, steps=3, cached=cached).sample(_cast(td, dtype), noise.to(dtype))
            assert chunk.dtype == dtype and chunk.isfinite().all()
            assert _relative_error(chunk, chunk32) < 0.05
        drawn = FlowMatchingSampler(model, steps=3).sample(_cast(td, dtype))  # the sampler's own noise
        assert drawn.dtype == dtype and drawn.isfinite().all()

    @pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16, torch.float16])
    def test_the_aed_loss_trains_in_every_dtype(self, make_model, make_batch, dtype):
        model = make_model().to(dtype)
        out = make_aed_loss(model, LossConfig())(_cast(_loss_batch(make_batch()), dtype))
        assert {"loss_action_fm", "loss_video_fm", "loss_transition"} <= set(out.keys())
        loss = total_loss(out)
        assert loss.dtype == dtype and loss.isfinite()
        loss.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert len(grads) == sum(1 for _ in model.parameters())  # G included: MT ran
        assert all(g.dtype == dtype and g.isfinite().all() for g in grads)

    def test_noise_of_another_dtype_is_refused(self, make_model, make_batch):
        model = make_model().double()
        with pytest.raises(ValueError, match=r"noise: expected shape \[2, 8, 4\] and dtype torch.float64, got "
                                             r"\[2, 8, 4\] and torch.float32"):
            FlowMatchingSampler(model, steps=2).sample(_cast(make_batch(), torch.float64), torch.randn(2, 8, 4))


class TestBadInput:
    def test_missing_key(self, make_model, make_batch):
        td = make_batch()
        del td[K.STATE_KEY]
        with pytest.raises(ValueError, match=r"missing input key \('observation', 'state'\) \(expected shape \[2, 5\]\)"):
            make_model()(td)

    def test_wrong_shapes(self, make_model, make_batch):
        model = make_model()
        td = make_batch()
        td[K.NOISY_ACTION_KEY] = torch.randn(2, 7, 4)
        with pytest.raises(ValueError, match=r"\('flow', 'noisy_action'\): expected shape \[2, 8, 4\], got \[2, 7, 4\]"):
            model(td)
        td = make_batch()
        td[K.HISTORY_LATENT_KEY] = torch.randn(2, 4, 6, 8)
        with pytest.raises(ValueError, match=r"\('history', 'latent'\): expected shape \[B, 5, 6, 8\]"):
            model(td)

    @pytest.mark.parametrize("key, dtype, expected", [
        (K.HISTORY_LATENT_KEY, torch.float64, "torch.float32"), (K.STATE_KEY, torch.int64, "torch.float32"),
        (K.INSTRUCTION_EMBEDDING_KEY, torch.float16, "torch.float32"), (K.NOISY_ACTION_KEY, torch.float64, "torch.float32"),
        (K.ACTION_TAU_KEY, torch.int64, "torch.float32"), (K.NOISY_LATENT_KEY, torch.bfloat16, "torch.float32"),
        (K.TOKEN_IDS_KEY, torch.float32, "torch.int64 or torch.int32"),
    ])
    def test_wrong_dtype_names_the_key(self, make_model, make_batch, key, dtype, expected):
        td = make_batch()
        td[key] = td[key].to(dtype)
        with pytest.raises(ValueError, match=re.escape(f"{key!r}: expected dtype {expected}, got {dtype}")):
            make_model()(td)

    def test_ids_out_of_range(self, make_model, make_batch):
        td = make_batch()
        td[K.TOKEN_IDS_KEY][0, 0, 0] = 65
        with pytest.raises(ValueError, match=r"token ids: values must lie in \[0, 64\]"):
            make_model()(td)

    def test_bad_preset_and_switches(self):
        with pytest.raises(ValueError, match="divisible by aed_heads"):
            get_preset("tiny", aed_heads=5)
        with pytest.raises(ValueError, match="prefix='oops'"):
            AEDWorldActionModel.from_config(get_preset("tiny"), prefix="oops", **DIMS)
        with pytest.raises(ValueError, match="unknown preset"):
            get_preset("huge")


def test_paper_preset_builds_on_meta():
    cfg = get_preset("paper")
    with torch.device("meta"):
        model = AEDWorldActionModel.from_config(cfg, action_dim=7, state_dim=8, latent_channels=48,
                                                latent_tokens=392, vocab_size=2048, text_dim=4096,
                                                transition_dim=1024)
    video = sum(p.numel() for n, p in model.named_parameters() if "video" in n)
    action = sum(p.numel() for n, p in model.named_parameters() if n.startswith("mot.action") or ".action." in n)
    assert 3.5e9 < video < 6e9  # Wan2.2-TI2V-5B-sized video expert
    assert 0.5e9 < action < 1.5e9  # d_a=1024 attending with 24 x 128 heads
    assert model.action_encoder.table.weight.shape == (2049, 1024)


def _legacy_name(name: str) -> str:
    """A parameter's name before the prefix was a module of its own (the model's own attributes then)."""
    for now, before in (("prefix.memory.compressor.", "visual_memory."), ("prefix.memory.positions", "memory_pos"),
                        ("prefix.queries", "vision_queries"), ("prefix.", "")):
        if name.startswith(now):
            return before + name[len(now):]
    return name


@pytest.mark.parametrize("switches", [dict(), dict(prefix="vision_only"), dict(prefix="action_only"),
                                      dict(action_encoding="mlp", memory_source="video_tokens"),
                                      dict(injection="cross_attention"), dict(prefix="none")])
def test_a_state_dict_of_the_former_names_loads(make_model, make_batch, switches):
    trained = make_model(**switches)
    legacy = {_legacy_name(name): value for name, value in trained.state_dict().items()}
    if not switches:  # the names the default model's prefix had
        assert {"action_encoder.table.weight", "action_encoder.position", "visual_memory.queries", "memory_pos",
                "dictionary_encoder.norm.weight"} <= set(legacy)
    torch.manual_seed(1)
    fresh = AEDWorldActionModel.from_config(get_preset("tiny"), transition_dim=16, **DIMS, **switches)
    wrapped = torch.nn.ModuleDict({"net": fresh})  # nested, as in an EMA's "module." or a loss's state
    wrapped.load_state_dict({f"net.{name}": value for name, value in legacy.items()})
    td = make_batch()
    with torch.no_grad():
        torch.testing.assert_close(fresh(td.clone())[K.ACTION_VELOCITY_KEY], trained(td.clone())[K.ACTION_VELOCITY_KEY],
                                   rtol=0, atol=0)
    fresh.load_state_dict(trained.state_dict())  # and the names of now
