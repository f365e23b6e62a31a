"""Golden training numbers at the tiny size: every policy kind, every AED ablation and design switch.

For each case of :data:`CASES` (a tiny run, :mod:`tests.tiny_runs`), on fixed training windows of the
synthetic dataset and fixed noise: each loss term, the gradient norms after one backward (the total over
the trained parameters, per top-level part of the network, and every parameter's, sorted: that list does
not depend on where a parameter lives in the module tree), and each loss term again after one AdamW step
(gradients clipped as training clips them). Any change to a network, its init, a loss or the windows shows
up here; moving code does not.

After an intended change, regenerate with ``AED_REGEN_GOLDEN=1 pytest tests/test_golden_training.py``.
"""
import json
import math
import os
import re
from pathlib import Path

import pytest
import torch

from aed_rl.data import write_synthetic_dataset
from aed_rl.modules.world_action_model import LEGACY_PARAMETER_NAMES
from aed_rl.objectives import total_loss
from aed_rl.trainers import make_optimizer
from tests.tiny_runs import make_tiny_config, training_parts

GOLDEN = Path(__file__).parent / "golden" / "training_tiny.json"
#: dataset rows whose windows form the batch: episode starts, middles and ends (padded futures and chunks)
WINDOWS = [0, 7, 28, 29, 30, 54, 70, 94, 95, 114]
#: case -> overrides of the tiny run
CASES = {
    "aed": (),
    "aed -MT": ("ablation=-MT",),
    "aed -VC": ("ablation=-VC",),
    "aed -AED": ("ablation=-AED",),
    "aed prefix=vision_only": ("model.prefix=vision_only",),
    "aed injection=cross_attention": ("model.injection=cross_attention",),
    "aed action_encoding=mlp": ("model.action_encoding=mlp",),
    "aed memory_source=video_tokens": ("model.memory_source=video_tokens",),
    "aed state_conditioning=token+actions": ("model.state_conditioning=token+actions",),
    "aed tokenizer.aggregation=tok_agg": ("tokenizer.aggregation=tok_agg",),
    "flow_matching": ("policy=flow_matching",),
    "flow_matching state_conditioning=token+actions": ("policy=flow_matching", "model.state_conditioning=token+actions"),
    "act": ("policy=act",),
    "diffusion": ("policy=diffusion",),
}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """One synthetic dataset (its stage caches shared by the cases)."""
    root = tmp_path_factory.mktemp("golden_training")
    write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20))
    return root


def _terms(out) -> dict[str, float]:
    return {key: float(value.detach()) for key, value in out.items() if isinstance(key, str) and key.startswith("loss")}


def _norm(grads: list[torch.Tensor]) -> float:
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))) if grads else 0.0


def _former_name(name: str) -> str:
    """A parameter's name before the AED prefix became a module of its own (the parts keep their names)."""
    for before, now in LEGACY_PARAMETER_NAMES:
        if name.startswith(now):
            return before + name[len(now):]
    return name


def _numbers(cfg) -> dict:
    batch, network, loss = training_parts(cfg, WINDOWS)
    params = [p for p in loss.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    loss.train()
    torch.manual_seed(1)
    out = loss(batch.clone())
    total_loss(out).backward()
    named = {name: p.grad if p.grad is not None else torch.zeros_like(p)
             for name, p in network.named_parameters() if p.requires_grad}
    parts: dict[str, list] = {}
    for name, grad in named.items():
        parts.setdefault(_former_name(name).split(".")[0], []).append(grad)
    numbers = {
        "parameters": sum(p.numel() for p in params),
        "loss": _terms(out),
        "grad_norm": _norm([p.grad for p in params if p.grad is not None]),
        "grad_norm_by_part": {part: _norm(grads) for part, grads in sorted(parts.items())},
        "grad_norms_sorted": sorted(float(torch.linalg.vector_norm(g)) for g in named.values()),
    }
    torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
    optimizer.step()
    torch.manual_seed(1)  # the same flow times, noise and intervals as the first forward
    with torch.no_grad():
        numbers["loss_after_step"] = _terms(loss(batch.clone()))
    return numbers


def _rounded(value):
    """``value`` with its floats to 7 significant digits (the golden file's precision; the test's is 1e-4)."""
    if isinstance(value, dict):
        return {key: _rounded(v) for key, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return float(f"{value:.7g}") if isinstance(value, float) else value


def _assert_close(actual, expected, where: str) -> None:
    if isinstance(expected, dict):
        assert sorted(actual) == sorted(expected), f"{where}: keys {sorted(actual)} != {sorted(expected)}"
        for key in expected:
            _assert_close(actual[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, list):
        assert len(actual) == len(expected), f"{where}: {len(actual)} values, golden {len(expected)}"
        torch.testing.assert_close(torch.tensor(actual, dtype=torch.float64), torch.tensor(expected, dtype=torch.float64),
                                   rtol=1e-4, atol=1e-6, msg=lambda m: f"{where}: {m}")
    else:
        assert math.isclose(actual, expected, rel_tol=1e-4, abs_tol=1e-6), f"{where}: {actual} != golden {expected}"


@pytest.fixture(scope="module")
def golden():
    return {} if os.environ.get("AED_REGEN_GOLDEN") else json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("case", list(CASES))
def test_golden_training_numbers(root, golden, case):
    cfg = make_tiny_config(root, "optim.lr=1e-3", "baseline.diffusion_steps=10", *CASES[case],
                           run_dir=str(root / "run"))
    numbers = _numbers(cfg)
    assert all(math.isfinite(v) for v in [*numbers["loss"].values(), numbers["grad_norm"]]), numbers
    if os.environ.get("AED_REGEN_GOLDEN"):
        stored = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
        stored[case] = _rounded(numbers)
        text = json.dumps({name: stored[name] for name in CASES if name in stored}, indent=1)
        GOLDEN.write_text(re.sub(r"\[[^\]\[{}]*\]", lambda m: " ".join(m.group().split()), text) + "\n")
        return
    assert case in golden, f"{case}: no golden numbers in {GOLDEN.name}; regenerate (AED_REGEN_GOLDEN=1)"
    _assert_close(numbers, golden[case], case)
