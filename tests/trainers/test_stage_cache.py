import json

import pytest
import torch

from aed_rl.data import DemonstrationDataset
from aed_rl.trainers import StageCache, VAEConfig, prepare_stages
from aed_rl.trainers import stages as stages_module


def test_second_run_skips_every_stage_and_a_changed_config_recomputes(tmp_path, tiny_dataset, monkeypatch, tiny_config):
    cfg = tiny_config()
    first = prepare_stages(tiny_dataset, cfg)
    N = len(tiny_dataset)
    mc = cfg.model_config()
    assert first.latents.shape[0] == N and first.targets.shape[:1] == (N,)
    assert first.token_ids.shape == (N, mc.intervals, mc.max_tokens) == first.token_mask.shape
    assert first.instructions.shape[0] == 2

    def fail(*args, **kwargs):
        raise AssertionError("a cached stage was recomputed")

    with monkeypatch.context() as patch:
        patch.setattr(stages_module.FASTActionTokenizer, "fit", fail)
        patch.setattr(stages_module.ConvVideoVAE, "loss", fail)
        again = prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)
    assert again.fingerprints == first.fingerprints
    assert torch.equal(again.latents, first.latents) and torch.equal(again.token_ids, first.token_ids)

    changed = prepare_stages(tiny_dataset, cfg.replace(vae=VAEConfig(latent_channels=4, width=16, stages=2, steps=2)))
    assert changed.fingerprints["tokenizer"] == first.fingerprints["tokenizer"]
    assert changed.fingerprints["vae"] != first.fingerprints["vae"]
    assert changed.fingerprints["features"] != first.fingerprints["features"]  # downstream of the VAE
    assert changed.latents.shape[-1] == 4


def test_a_foreign_cache_directory_is_refused(tmp_path):
    cache = StageCache(tmp_path)
    cache.get_or_build("vae", "abc", lambda d: None)
    meta = tmp_path / "vae-abc" / "stage.json"
    meta.write_text(json.dumps({"stage": "vae", "fingerprint": "other"}))
    with pytest.raises(ValueError, match="fingerprint 'other'"):
        cache.lookup("vae", "abc")


def test_a_failed_build_leaves_no_artefact(tmp_path):
    cache = StageCache(tmp_path)

    def boom(directory):
        (directory / "half.bin").write_bytes(b"x")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        cache.get_or_build("features", "k", boom)
    assert cache.lookup("features", "k") is None and list(tmp_path.iterdir()) == []


def test_a_stage_built_meanwhile_by_another_run_wins_and_the_late_build_is_dropped(tmp_path):
    cache = StageCache(tmp_path)

    def late(directory):
        (directory / "value.txt").write_text("late")
        # a run beside this one finishes the same stage first
        cache.get_or_build("vae", "k", lambda d: (d / "value.txt").write_text("first"))

    path = cache.get_or_build("vae", "k", late)
    assert (path / "value.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vae-k"]  # no temporary directory left
