"""aed_rl: the Action Experience Dictionary for World Action Models, on TorchRL."""

__version__ = "0.1.0"
