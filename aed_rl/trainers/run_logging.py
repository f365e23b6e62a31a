"""Training logs through ``torchrl.record.loggers`` and the loss-curve PNG."""
from __future__ import annotations

import csv
import os
from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

__all__ = ["make_logger", "plot_loss_curve", "discard_rows_after"]

EXPERIMENT = "train"


def make_logger(kind: str, run_dir: str | Path) -> Logger | None:
    """``CSVLogger`` (``kind="csv"``), ``TensorboardLogger`` (``"tensorboard"``, needs the package) or ``None``."""
    if kind == "none":
        return None
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401  (TorchRL's logger imports it lazily and fails late)
        except ImportError as err:
            raise ValueError("logger='tensorboard' needs the tensorboard package; install it or use 'csv'") from err
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(EXPERIMENT, log_dir=str(run_dir))
    return CSVLogger(EXPERIMENT, log_dir=str(run_dir))


def _read_scalar(path: Path) -> tuple[list[int], list[float]]:
    steps, values = [], []
    with path.open() as f:
        for row in csv.reader(f):
            if len(row) == 2:
                steps.append(int(float(row[0])))
                values.append(float(row[1]))
    return steps, values


def plot_loss_curve(run_dir: str | Path, out: str | Path, names: tuple[str, ...] = ("loss",)) -> Path | None:
    """Plot the CSV logger's ``names`` scalars (a resumed run's rows included) to ``out`` (PNG).

    Returns ``None`` when no CSV scalars were logged (e.g. TensorBoard or no logger).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = Path(run_dir) / EXPERIMENT / "scalars"
    series = {n: _read_scalar(scalars / f"{n}.csv") for n in names if (scalars / f"{n}.csv").is_file()}
    if not series:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, (steps, values) in series.items():
        ax.plot(steps, values, label=name, linewidth=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def discard_rows_after(run_dir: str | Path, step: int) -> None:
    """Drop the CSV logger's rows past ``step`` (and an unfinished last line) from every scalar file of ``run_dir``,
    each rewritten atomically: a run killed after its last checkpoint logged them, and resuming from the
    checkpoint at ``step`` (0: starting afresh) logs them again."""
    for path in sorted((Path(run_dir) / EXPERIMENT / "scalars").glob("*.csv")):
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if line.endswith("\n") and int(line.split(",", 1)[0]) <= step]
        if kept != lines:
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text("".join(kept))
            os.replace(tmp, path)
