"""Golden outputs of the tiny model: any change to the architecture or its init shows up here.

After an intended change, regenerate with ``AED_REGEN_GOLDEN=1 pytest tests/modules/test_golden.py``.
"""
import os
from pathlib import Path

import torch

from aed_rl import keys as K
from aed_rl.modules import FlowMatchingSampler

GOLDEN = Path(__file__).parent / "golden" / "world_action_model_tiny.pt"


def _outputs(make_model, make_batch):
    model, td = make_model(), make_batch()
    out = model(td.clone())
    noise = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(1))
    return {
        "action_velocity": out[K.ACTION_VELOCITY_KEY].detach(),
        "video_velocity": out[K.VIDEO_VELOCITY_KEY].detach(),
        "action_hidden": out[K.ACTION_HIDDEN_KEY].detach(),
        "chunk": FlowMatchingSampler(model, steps=4).sample(td, noise),
    }


def test_golden_outputs(make_model, make_batch):
    outputs = _outputs(make_model, make_batch)
    if os.environ.get("AED_REGEN_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        torch.save(outputs, GOLDEN)
    golden = torch.load(GOLDEN)
    assert golden.keys() == outputs.keys()
    for name, value in outputs.items():
        torch.testing.assert_close(value, golden[name], rtol=1e-4, atol=1e-5, msg=lambda m: f"{name}: {m}")
