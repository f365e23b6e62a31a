"""``device``: names resolved and refused before any work, a run that moves device resumes, the GPUs' RNG
states carried by checkpoints and skipped where there are no such GPUs (what this CPU machine can test; a
GPU runs the rest in ``benchmarks/gpu_check.sh``)."""
import pytest
import torch
from tensordict import TensorDict

from aed_rl.cli import main
from aed_rl.devices import resolve_device, to_device
from aed_rl.trainers import RunRefused, TrainConfig, load_checkpoint, load_policy, train
from aed_rl.trainers.checkpoint import get_rng_state, set_rng_state

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusals of a machine without a GPU")


def test_device_names_resolve_or_are_refused_naming_them():
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    for name, message in (("gpu", "expected 'auto', 'cpu', 'cuda' or 'cuda:N'"), ("cuda:x", "expected"),
                          ("cpu:1", "expected"), ("cuda", "torch sees no CUDA GPU"),
                          ("cuda:3", "torch sees no CUDA GPU")):
        with pytest.raises(ValueError, match=rf"device='{name}': {message}"):
            resolve_device(name)
    with pytest.raises(ValueError, match="device='tpu'"):
        TrainConfig(device="tpu")


def test_a_missing_gpu_is_refused_before_any_stage_runs(tiny_config, tiny_dataset):
    with pytest.raises(RunRefused, match="device='cuda': torch sees no CUDA GPU"):
        train(tiny_config(device="cuda"))
    assert not (tiny_dataset.path / "cache").exists()


def test_the_commands_refuse_a_bad_device_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):  # argparse: a misspelt device is a usage error
        main(["train", "--device", "tpu"])
    assert "device='tpu'" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "checkpoint.pt"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err  # refused before the (missing) checkpoint is opened
    assert err.startswith("aed-rl eval: device='cuda': torch sees no CUDA GPU") and "Traceback" not in err
    assert main(["experiment", "ablation", "--out", str(tmp_path / "exp"), "--device", "cuda"]) == 2
    assert "device='cuda': torch sees no CUDA GPU" in capsys.readouterr().err
    assert not list((tmp_path / "exp").glob("data-*"))  # nothing collected


def test_a_device_less_cpu_batch_is_not_copied():
    batch = TensorDict({"x": torch.zeros(2, 3)}, batch_size=[2])
    assert to_device(batch, torch.device("cpu")) is batch


def test_a_run_resumes_on_another_device_setting(tiny_config, tiny_dataset):
    train(tiny_config("optim.steps=3"))
    result = train(tiny_config("optim.steps=5", device="cpu"), resume=True)  # device is a runtime setting
    assert result.steps == 5
    policy = load_policy(result.checkpoint, device="cpu")
    assert {p.device for p in policy.parameters()} == {torch.device("cpu")}
    assert "cuda" not in load_checkpoint(result.checkpoint)["rng"]  # CUDA never ran here


def test_a_gpu_runs_rng_state_restores_on_a_machine_without_its_gpus():
    state = get_rng_state()
    expected = torch.rand(3)
    set_rng_state({**state, "cuda": [torch.zeros(16, dtype=torch.uint8)] * 2})  # written on 2 GPUs
    assert torch.equal(torch.rand(3), expected)
