"""``--device``, shared by the commands that run a model (``train``, ``eval``, ``finetune``, ``experiment``, ``demo``)."""
from __future__ import annotations

import argparse
from typing import Sequence

__all__ = ["add_device_argument", "with_device"]


def _device_name(text: str) -> str:
    from aed_rl.devices import check_device_name  # imports torch: only once a flag is parsed

    try:
        check_device_name(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_device_argument(parser: argparse.ArgumentParser, *, default: str | None = None) -> None:
    """``--device auto|cpu|cuda|cuda:N`` (``default`` ``None``: the config's ``device``, itself ``auto``)."""
    parser.add_argument("--device", type=_device_name, default=default, metavar="DEVICE",
                        help="auto (a CUDA GPU when torch sees one, else the CPU), cpu, cuda or cuda:N (default: "
                             + (default if default is not None else "the config's device, itself auto") + ")")


def with_device(overrides: Sequence[str], device: str | None) -> list[str]:
    """``overrides`` plus ``device=<device>`` when ``--device`` was given (it wins over a ``device=`` override)."""
    return [*overrides, f"device={device}"] if device is not None else list(overrides)
