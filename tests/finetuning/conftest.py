"""The fine-tuning tests' start: one tiny AED run on Meta-World, trained once for the session."""
import pytest

from aed_rl.collectors import collect_demonstrations
from aed_rl.trainers import train
from tests.tiny_runs import make_tiny_config

@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    """A tiny AED run on 2 expert episodes (with their rewards) of reach-v3 and button-press-topdown-v3."""
    root = tmp_path_factory.mktemp("metaworld")
    collect_demonstrations(["reach-v3", "button-press-topdown-v3"], 2, root / "ds", image_size=16, max_steps=100, workers=1, progress=False)
    return train(make_tiny_config(root)).checkpoint
