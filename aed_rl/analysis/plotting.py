"""Matplotlib helpers shared by the analysis figures (headless: the Agg backend, PNG files)."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["subplots", "save_figure", "annotated_heatmap"]


def subplots(*args, **kwargs):
    """``matplotlib.pyplot.subplots`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write ``fig`` to ``path`` (PNG; parent directories created) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not fig.get_constrained_layout():
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def annotated_heatmap(ax, values, row_labels: Sequence, col_labels: Sequence, *, fmt: str = "{:.0f}",
                      cmap: str = "viridis", annotate: bool = True, **imshow):
    """``values [rows, cols]`` as an image with labelled axes and (optionally) a number per cell.

    NaN cells stay blank (e.g. invalid windows). Returns the image for a colour bar.

    Examples:
        >>> fig, ax = subplots()
        >>> image = annotated_heatmap(ax, [[1.0, float("nan")], [3.0, 4.0]], ["a", "b"], ["x", "y"])
        >>> [t.get_text() for t in ax.texts]
        ['1', '3', '4']
    """
    values = np.asarray(values, dtype=float)
    image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, aspect="auto", **imshow)
    ax.set_xticks(range(len(col_labels)), [str(c) for c in col_labels])
    ax.set_yticks(range(len(row_labels)), [str(r) for r in row_labels])
    if annotate:
        for (i, j), value in np.ndenumerate(values):
            if np.isfinite(value):  # dark text on the bright end of the colour map
                ax.text(j, i, fmt.format(value), ha="center", va="center", fontsize=7,
                        color="black" if image.norm(value) > 0.5 else "white")
    return image
