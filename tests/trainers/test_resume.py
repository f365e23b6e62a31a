import pytest
import torch
from torchrl.data import TensorDictReplayBuffer

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import OptimConfig, load_checkpoint, train
from aed_rl.trainers.run_logging import discard_rows_after


class Killed(Exception):
    pass


def test_resume_continues_with_the_losses_of_an_uninterrupted_run(tmp_path, tiny_dataset, monkeypatch, tiny_config):
    optim = OptimConfig(steps=6, batch_size=4, ema_decay=0.9)  # the EMA resumes too
    full = train(tiny_config(run_dir=str(tmp_path / "full"), optim=optim))

    # the same plan, killed while sampling the batch of step 5 (after the step-3 checkpoint)
    cfg = tiny_config(run_dir=str(tmp_path / "killed"), optim=optim, checkpoint_every=3)
    original, calls = TensorDictReplayBuffer.sample, []

    def dying_sample(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise Killed
        return original(self, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(TensorDictReplayBuffer, "sample", dying_sample)
        with pytest.raises(Killed):
            train(cfg)
    assert load_checkpoint(tmp_path / "killed" / "checkpoint.pt")["step"] == 3

    resumed = train(cfg, resume=True)
    assert resumed.steps == 6
    assert resumed.losses == full.losses[3:]
    # the killed run had logged step 4 past its checkpoint: the resumed log holds each step once, as the full one
    logged = [(tmp_path / run / "train" / "scalars" / "loss.csv").read_text() for run in ("full", "killed")]
    assert logged[1] == logged[0] and [int(row.split(",")[0]) for row in logged[1].splitlines()] == [2, 4, 6]
    ema = [load_checkpoint(tmp_path / run / "checkpoint.pt")["ema"] for run in ("full", "killed")]
    for name, value in ema[0].items():
        torch.testing.assert_close(ema[1][name], value, rtol=0, atol=0)


def test_resume_without_a_checkpoint_says_so(tmp_path, tiny_dataset, tiny_config):
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(tiny_config(), resume=True)


def test_resume_refuses_other_settings_or_data_but_not_a_longer_budget(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config(optim=OptimConfig(steps=2, batch_size=4))
    train(cfg)
    changed = cfg.replace(model={"layers": 1}, optim=OptimConfig(steps=2, batch_size=4, lr=1e-3))
    with pytest.raises(ValueError, match=r"trained with model.layers=None \(this run: 1\), "
                                         r"optim.lr=0.0001 \(this run: 0.001\);"):
        train(changed, resume=True)
    other = write_synthetic_dataset(tmp_path / "other", lengths=(35, 30))
    with pytest.raises(ValueError, match="other features, tokenizer, vae stage outputs .* is .*other the dataset"):
        train(cfg.replace(dataset=str(other.path)), resume=True)
    longer = train(cfg.replace(optim=OptimConfig(steps=3, batch_size=4), log_every=1), resume=True)
    assert longer.steps == 3 and len(longer.losses) == 1


def test_the_log_keeps_the_complete_rows_up_to_the_checkpoint(tmp_path):
    scalars = tmp_path / "train" / "scalars"
    scalars.mkdir(parents=True)
    (scalars / "loss.csv").write_text("2,0.5\n4,0.25\n6,0.125\n8,0.0")  # killed while writing step 8's row
    (scalars / "lr.csv").write_text("2,0.001\n4,0.0005\n")
    discard_rows_after(tmp_path, 6)
    assert (scalars / "loss.csv").read_text() == "2,0.5\n4,0.25\n6,0.125\n"
    discard_rows_after(tmp_path, 2)
    assert (scalars / "loss.csv").read_text() == "2,0.5\n" and (scalars / "lr.csv").read_text() == "2,0.001\n"
    discard_rows_after(tmp_path, 0)  # a fresh run where a killed one left no checkpoint
    assert (scalars / "loss.csv").read_text() == (scalars / "lr.csv").read_text() == ""
    assert sorted(p.name for p in scalars.iterdir()) == ["loss.csv", "lr.csv"]  # no temporary file left


def test_optimiser_moments_follow_their_parameters_by_name():
    """A saved state over ``a, b`` resumed into a network listing ``b, a``: each moment moves with its
    parameter; a state whose moments do not fit the parameters is refused, never stepped (a fused AdamW
    step over mismatched moments crashes the process)."""
    from aed_rl.trainers.parameter_order import check_state_shapes, optimizer_state_in_order, saved_parameter_names

    a, b = torch.zeros(2, 3), torch.zeros(5)
    saved = {"state": {0: {"exp_avg": torch.ones(2, 3)}, 1: {"exp_avg": torch.ones(5)}},
             "param_groups": [{"lr": 0.1, "params": [0, 1]}]}
    moved = optimizer_state_in_order(saved, ["a", "b"], ["b", "a"])
    assert moved["state"][0]["exp_avg"].shape == (5,) and moved["state"][1]["exp_avg"].shape == (2, 3)
    assert moved["param_groups"] == [{"lr": 0.1, "params": [0, 1]}]
    check_state_shapes(moved, [b, a])
    with pytest.raises(ValueError, match=r"'exp_avg' of parameter 0 is \[2, 3\], the parameter \[5\]"):
        check_state_shapes(saved, [b, a])
    # a checkpoint from before the names were kept: its model state_dict's order, former names renamed
    old = {"model": {"spatial_pos": 0, "vision_queries": 0, "step": 0, "mot.w": 0}}
    assert saved_parameter_names(old, ["spatial_pos", "mot.w", "prefix.queries"]) == [
        "spatial_pos", "prefix.queries", "mot.w"]
    assert saved_parameter_names(old, ["spatial_pos", "other"]) is None  # not the same parameters: left as saved
    # names kept from before each depth was one module (mot.layers.<i>.video / .action)
    kept = {"parameter_names": ["mot.action_layers.1.qkv.weight", "mot.video_layers.1.qkv.weight", "mot.w"]}
    assert saved_parameter_names(kept, ["mot.w", "mot.layers.1.video.qkv.weight", "mot.layers.1.action.qkv.weight"]) \
        == ["mot.layers.1.action.qkv.weight", "mot.layers.1.video.qkv.weight", "mot.w"]
