"""Direct versus composed transition predictions (paper Sec. 4.5, App. G.1, Theorem 1).

For interval endpoints ``a < b < c`` among the future frames ``t + k, ..., t + V k``
(indices ``1..V`` of ``TRANSITION_FEATURES_KEY``, the frames the MT loss
samples from), the transition predictor ``G`` gives a *direct* change
``Delta h_hat_{a:c}`` and a *composed* one ``Delta h_hat_{a:b} + Delta h_hat_{b:c}``;
both estimate the true change ``Delta h_{a:c} = h_c - h_a`` of the frozen
target features. Per window and triple this module measures, each as
``||.||_F^2 / (B_z d_z)`` (the MT loss's normalisation):

- ``composition``: ``||Delta h_hat_{a:c} - (Delta h_hat_{a:b} + Delta h_hat_{b:c})||^2``
  (Theorem 1's ``r_{a:b:c}``);
- ``direct``: ``||Delta h_hat_{a:c} - Delta h_{a:c}||^2``;
- ``composed``: ``||Delta h_hat_{a:b} + Delta h_hat_{b:c} - Delta h_{a:c}||^2``;
- ``truth``: ``||Delta h_{a:c}||^2``, the error of predicting no change (a scale).

Theorem 1, pointwise (Eq. 9): with the Start->Span
probabilities ``p_{a:b}`` and ``l_bar = sum_{a<b} p_{a:b} l_{a:b}`` (the
sampling-weighted MT loss of the window),
``composition_{a:b:c} <= kappa_{a:b:c} l_bar <= (V - 1)(3V - 4) l_bar``
with ``kappa_{a:b:c} = (V - 1)(3V - 2a - b)``: it holds for *any* predictor
(weighted Cauchy-Schwarz), so it is a check of the bookkeeping, and the
ratio ``composition / l_bar`` shows how far below the bound a model stays.

The action hidden states ``u`` come from the training forward of the
checkpoint's own loss (:class:`~aed_rl.objectives.FlowMatchingLoss`: noisy
actions and latents at the training schedule's flow times, seeded), exactly
what ``G`` was trained on. A checkpoint trained without MT (the ``-MT``,
``-VC``, ``-AED`` ablations or ``interval_sampler="none"``) has no ``G``
(nothing to analyse); a ``G`` whose loss never ran would be untrained, and is
refused for the same reason (:func:`transition_status`).
"""
from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from aed_rl.analysis.plotting import save_figure, subplots
from aed_rl.objectives import MotionAwareTransitionLoss, StartSpanSampler, interval_distribution, make_aed_loss

if TYPE_CHECKING:  # the trainers stand above the analyses' pure parts
    from aed_rl.analysis.checkpoint_windows import CheckpointWindows

__all__ = ["CompositionErrors", "composition_errors", "transition_status", "composition_analysis",
           "plot_composition"]

METRICS = ("composition", "direct", "composed", "truth")


@dataclass
class CompositionErrors:
    """Errors of ``n`` windows over the ``C(V, 3)`` triples and ``C(V, 2)`` intervals of endpoints ``1..V``.

    Attributes:
        intervals: ``V``.
        triples: ``long [n_t, 3]`` endpoints ``(a, b, c)``.
        errors: metric (``composition``, ``direct``, ``composed``, ``truth``) -> ``float [n, n_t]``.
        valid: ``bool [n, n_t]``: all three intervals lie in the window's unpadded frames.
        pairs: ``long [n_p, 2]`` endpoints ``(a, b)``.
        interval_losses: ``float [n, n_p]`` ``l_{a:b} = ||Delta h_hat_{a:b} - Delta h_{a:b}||^2 / (B_z d_z)``.
        interval_valid: ``bool [n, n_p]``.
    """

    intervals: int
    triples: torch.Tensor
    errors: dict[str, torch.Tensor]
    valid: torch.Tensor
    pairs: torch.Tensor
    interval_losses: torch.Tensor
    interval_valid: torch.Tensor

    @staticmethod
    def cat(parts: list["CompositionErrors"]) -> "CompositionErrors":
        """Concatenate the windows of several batches."""
        first = parts[0]
        return CompositionErrors(
            first.intervals, first.triples, {m: torch.cat([p.errors[m] for p in parts]) for m in METRICS},
            torch.cat([p.valid for p in parts]), first.pairs, torch.cat([p.interval_losses for p in parts]),
            torch.cat([p.interval_valid for p in parts]))

    def weighted_loss(self) -> torch.Tensor:
        """``l_bar [n]``: the Start->Span-weighted MT loss of each window (NaN unless all intervals are valid)."""
        joint, _ = interval_distribution(StartSpanSampler(), self.intervals)
        p = torch.tensor([float(joint[(a, b - a)]) for a, b in self.pairs.tolist()], dtype=torch.float64)
        l_bar = (self.interval_losses.double() * p).sum(-1)
        return torch.where(self.interval_valid.all(-1), l_bar, torch.nan)

    def bound_ratios(self) -> torch.Tensor:
        """``composition_{a:b:c} / (kappa_{a:b:c} l_bar)`` ``[n, n_t]``: at most 1 by Theorem 1 (NaN: undefined)."""
        V = self.intervals
        a, b = self.triples[:, 0].double(), self.triples[:, 1].double()
        kappa = (V - 1) * (3 * V - 2 * a - b)
        return self.errors["composition"].double() / (kappa * self.weighted_loss()[:, None])

    def summary(self) -> dict:
        """JSON-ready means over the valid (window, triple) pairs, per total span ``c - a``, and the bound check."""
        valid = self.valid
        span = self.triples[:, 2] - self.triples[:, 0]
        spans = span.expand_as(valid)

        def means(select: torch.Tensor) -> dict:
            return {m: float(self.errors[m][select].double().mean()) if select.any() else None for m in METRICS}

        V = self.intervals
        full = self.interval_valid.all(-1)
        l_bar = self.weighted_loss()[full]
        worst = self.errors["composition"][full].double().amax(-1) if full.any() else torch.zeros(0)
        ratios = self.bound_ratios()[full]
        return {
            "windows": int(valid.any(-1).sum()), "triples": int(valid.sum()), "normalisation": "||.||_F^2 / (B_z d_z)",
            "mean": means(valid),
            "by_span": {str(int(s)): means(valid & (spans == s)) for s in span.unique()},
            "theorem1": {
                "windows": int(full.sum()), "constant": (V - 1) * (3 * V - 4),
                "weighted_mt_loss_mean": float(l_bar.mean()) if full.any() else None,
                "max_composition_over_weighted_loss_mean": float((worst / l_bar).mean()) if full.any() else None,
                "max_pointwise_ratio": float(ratios.max()) if full.any() else None,
                "holds": not bool((ratios > 1 + 1e-6).any()),  # NaN (l_bar = 0 = composition) holds too
            },
        }


def _mse(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x - y).pow(2).mean((-2, -1))


@torch.no_grad()
def composition_errors(transition: MotionAwareTransitionLoss, tensordict: TensorDictBase) -> CompositionErrors:
    """Every triple's errors on one batch of windows.

    Args:
        transition: an MT loss over the predictor ``G`` (its ``predict_change`` does the indexing and masking).
        tensordict: ``B`` windows holding ``TRANSITION_FEATURES_KEY [B, V+1, B_z, d_z]`` and the action hidden
            states ``ACTION_HIDDEN_KEY [B, H, d_a]`` (keys as set on ``transition``).
    """
    features = tensordict.get(transition.tensor_keys.transition_features)
    batch, V = features.shape[0], features.shape[1] - 1
    pairs = torch.tensor(list(itertools.combinations(range(1, V + 1), 2)), dtype=torch.long)
    predicted = features.new_zeros(batch, V + 1, V + 1, *features.shape[2:])
    truth = torch.zeros_like(predicted)
    ok = torch.zeros(batch, V + 1, V + 1, dtype=torch.bool)
    for a, b in pairs.tolist():
        prediction, target, valid = transition.predict_change(tensordict, torch.full((batch,), a),
                                                              torch.full((batch,), b - a))
        predicted[valid, a, b], truth[valid, a, b], ok[:, a, b] = prediction, target, valid
    triples = torch.tensor(list(itertools.combinations(range(1, V + 1), 3)), dtype=torch.long)
    a, b, c = triples.unbind(-1)
    direct, composed, target = predicted[:, a, c], predicted[:, a, b] + predicted[:, b, c], truth[:, a, c]
    errors = {"composition": _mse(direct, composed), "direct": _mse(direct, target),
              "composed": _mse(composed, target), "truth": target.pow(2).mean((-2, -1))}
    pa, pb = pairs.unbind(-1)
    return CompositionErrors(V, triples, errors, ok[:, a, b] & ok[:, b, c] & ok[:, a, c], pairs,
                             _mse(predicted[:, pa, pb], truth[:, pa, pb]), ok[:, pa, pb])


def transition_status(windows: CheckpointWindows) -> str | None:
    """Why the transition analysis cannot run on this checkpoint (``None``: it can)."""
    if windows.model.transition_predictor is None:
        return (f"{windows.path} was trained without the MT loss (ablation {windows.config.ablation!r}, "
                f"interval_sampler {windows.config.loss.interval_sampler!r}), so it has no transition "
                "predictor G: there are no direct or composed predictions to compare")
    if not windows.trained_with_mt:
        return (f"{windows.path} has a transition predictor G but its run did not train the MT loss "
                f"(ablation {windows.config.ablation!r}): G is untrained, its predictions are meaningless")
    return None


def composition_analysis(windows: CheckpointWindows, rows: torch.Tensor, *, seed: int = 0,
                         batch_size: int = 64) -> CompositionErrors:
    """:func:`composition_errors` over the windows at ``rows``, with the checkpoint's training loss forward.

    Batch ``i`` draws its flow times and noise from ``seed + i``: the same ``rows``, ``seed`` and
    ``batch_size`` give the same numbers.

    Raises:
        ValueError: the checkpoint has no trained transition predictor (see :func:`transition_status`).
    """
    reason = transition_status(windows)
    if reason is not None:
        raise ValueError(reason)
    loss = make_aed_loss(windows.model, windows.config.loss_config()).eval()
    parts = []
    for i, batch in enumerate(windows.windows(rows, batch_size)):
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + i)
            loss.flow_matching(batch)  # writes the action hidden states, as in training
        parts.append(composition_errors(loss.transition, batch))
    return CompositionErrors.cat(parts)


def plot_composition(errors: CompositionErrors, path: str | os.PathLike) -> Path:
    """Mean errors per total span ``c - a``: direct, composed, their disagreement, and no-change."""
    by_span = errors.summary()["by_span"]
    spans = [int(s) for s in by_span]
    fig, ax = subplots(figsize=(6, 3.6))
    labels = {"direct": "direct a->c vs truth", "composed": "composed a->b->c vs truth",
              "composition": "direct vs composed", "truth": "no change (||Delta h||^2)"}
    for metric, label in labels.items():
        ax.plot(spans, [by_span[str(s)][metric] for s in spans], marker="o", label=label,
                linestyle="--" if metric == "truth" else "-")
    ax.set_xticks(spans)
    ax.set_xlabel("span c - a (visual intervals)")
    ax.set_ylabel("||.||^2 / (B_z d_z)")
    ax.set_title("Direct vs composed transition predictions (App. G.1)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)
