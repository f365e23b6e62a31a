import argparse
import random
import resource
import signal
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from aed_rl.files import DiskFull
from aed_rl.trainers import (
    CheckpointError,
    get_rng_state,
    load_checkpoint,
    make_optimizer,
    save_checkpoint,
    set_rng_state,
    warmup_cosine_schedule,
)


def _make(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    opt = make_optimizer(net.parameters(), lr=1e-2)
    sched = warmup_cosine_schedule(opt, total_steps=20)
    return net, opt, sched


def _step(net, opt, sched):
    # Randomness from all three generators, so a missed RNG state changes the loss.
    x = torch.randn(16, 3) + float(np.random.rand()) + random.random()
    loss = (net(x) - x.sum(-1, keepdim=True)).pow(2).mean()
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
    opt.step()
    sched.step()
    return loss.item()


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    random.seed(1); np.random.seed(1)
    net, opt, sched = _make()
    reference = [_step(net, opt, sched) for _ in range(10)]

    random.seed(1); np.random.seed(1)
    net, opt, sched = _make()
    first = [_step(net, opt, sched) for _ in range(5)]
    save_checkpoint(tmp_path / "ckpt.pt", step=5, model=net.state_dict(), optimizer=opt.state_dict(),
                    scheduler=sched.state_dict(), rng=get_rng_state())
    [_step(net, opt, sched) for _ in range(3)]  # the killed run went on a bit; must not matter

    state = load_checkpoint(tmp_path / "ckpt.pt")
    net, opt, sched = _make(seed=123)  # fresh process: different init and RNG
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"])
    resumed = first + [_step(net, opt, sched) for _ in range(5)]
    assert state["step"] == 5
    assert resumed == reference


def test_interrupted_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    target = tmp_path / "ckpt.pt"
    save_checkpoint(target, step=1, model={"w": torch.ones(2)})

    def crash(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(target, step=2, model={"w": torch.zeros(2)})
    monkeypatch.undo()
    assert load_checkpoint(target)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_truncated_foreign_and_pickled_files_are_refused(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", step=0, model={"w": torch.randn(100)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated.pt is not a loadable"):
        load_checkpoint(truncated)

    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="no 'aed_rl.checkpoint' format marker"):
        load_checkpoint(foreign)

    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "aed_rl.checkpoint", "format_version": 1, "step": 0, "model": argparse.Namespace()},
               pickled)  # an arbitrary object needs pickle: weights_only refuses it
    with pytest.raises(CheckpointError, match="pickled.pt is not a loadable"):
        load_checkpoint(pickled)

    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_schedule_warms_up_then_decays_to_the_final_lr():
    net = torch.nn.Linear(1, 1)
    opt = make_optimizer(net.parameters(), lr=1e-3)
    sched = warmup_cosine_schedule(opt, total_steps=100, warmup_fraction=0.1, final_lr=1e-6)
    lrs = []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a < b for a, b in zip(lrs[:9], lrs[1:10]))          # rising warm-up
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))         # monotone decay
    assert lrs[-1] == pytest.approx(1e-6) and lrs[55] == pytest.approx((1e-3 + 1e-6) / 2, rel=0.05)
    defaults = opt.defaults
    assert defaults["betas"] == (0.9, 0.95) and defaults["weight_decay"] == 0.01



@contextmanager
def _file_size_limit(nbytes: int):
    """A disk that takes no file past ``nbytes``, for this process: writes past it fail with EFBIG."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel kills the process
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


def test_a_save_on_a_full_disk_says_so_and_keeps_the_previous_checkpoint(tmp_path):
    target = save_checkpoint(tmp_path / "ckpt.pt", step=1, model={"w": torch.ones(2)})
    with _file_size_limit(64 * 1024), pytest.raises(DiskFull, match=rf"^disk full .*{target}: .*File too large"):
        save_checkpoint(target, step=2, model={"w": torch.zeros(1 << 16)})  # 256 kB of weights
    assert load_checkpoint(target)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temporary file left behind
