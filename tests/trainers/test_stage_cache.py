import json
import re
import struct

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


def _patch(file, offset, data: bytes):
    with open(file, "r+b") as f:
        f.seek(offset)
        f.write(data)


@pytest.mark.parametrize("pattern", ["tokenizer-*/ids/ids.memmap", "features-*/steps/latents.memmap",
                                     "features-*/tasks/instructions.memmap", "vae-*/vae.pt"])
def test_a_truncated_cache_file_is_refused_and_left_as_it_is(tiny_dataset, tiny_config, pattern):
    cfg = tiny_config()
    prepare_stages(tiny_dataset, cfg)
    (file,) = (tiny_dataset.path / "cache").glob(pattern)
    artefact = next(p for p in file.parents if p.parent.name == "cache")
    cut = file.read_bytes()[:-3]
    file.write_bytes(cut)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}[ :].*; delete {re.escape(str(artefact))} "
                                         "to rebuild this stage$"):
        prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)
    assert file.read_bytes() == cut


def test_a_non_finite_cached_latent_is_refused_naming_file_and_row(tiny_dataset, tiny_config):
    cfg = tiny_config()
    first = prepare_stages(tiny_dataset, cfg)
    (file,) = (tiny_dataset.path / "cache").glob("features-*/steps/latents.memmap")
    _patch(file, 13 * first.latents[0].numel() * 4 + 8, struct.pack("<f", float("nan")))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: row 13 holds NaN or infinity"):
        prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)


def test_step_data_changed_under_an_unchanged_manifest_is_refused_naming_the_file(tiny_dataset, tiny_config):
    cfg = tiny_config()
    prepare_stages(tiny_dataset, cfg)
    file = tiny_dataset.path / "steps" / "action.memmap"
    _patch(file, 7 * 16, struct.pack("<f", 0.25))  # a finite action: loads, but is not the data collected
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: content differs from the SHA-256"):
        prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)


def test_an_older_dataset_is_hashed_and_its_changed_step_data_rebuilds_every_stage(tiny_dataset, tiny_config):
    manifest = tiny_dataset.path / "manifest.json"
    manifest.write_text(json.dumps({k: v for k, v in json.loads(manifest.read_text()).items() if k != "step_hashes"}))
    cfg = tiny_config()
    first = prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)
    assert prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg).fingerprints == first.fingerprints
    _patch(tiny_dataset.path / "steps" / "observation" / "image.memmap", 5000, bytes([200]))
    again = prepare_stages(DemonstrationDataset(tiny_dataset.path), cfg)
    assert all(again.fingerprints[stage] != first.fingerprints[stage] for stage in first.fingerprints)
