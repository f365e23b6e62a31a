"""Fixtures shared by every test folder: the tiny training run (:mod:`tests.tiny_runs`) and its dataset."""
import functools

import pytest

from aed_rl.data import write_synthetic_dataset
from tests.tiny_runs import make_tiny_config


@pytest.fixture
def tiny_config(tmp_path):
    """``tiny_config(*overrides, **changes)``: :func:`~tests.tiny_runs.make_tiny_config` rooted at ``tmp_path``
    (its dataset: :func:`tiny_dataset`)."""
    return functools.partial(make_tiny_config, tmp_path)


@pytest.fixture
def tiny_dataset(tmp_path):
    """The synthetic dataset of :func:`tiny_config` (115 steps in 4 episodes of 2 tasks)."""
    return write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25, 40, 20))
