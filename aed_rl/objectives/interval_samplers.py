"""Interval samplers of the motion-aware transition loss (paper Sec. 3.2, App. H.2-H.3).

An interval is a start offset ``r`` and a span ``Delta`` in visual intervals:
the MT loss predicts the feature change from frame ``t + r k`` to frame
``t + (r + Delta) k``. Each sampler draws one interval per sample (the reference code's
:class:`CurrentFrameStartSpanSampler`: one per batch), among the
``n`` future frames that sample actually has (``n = V`` unless the window
runs past the episode end), and states its exact distribution ``P(r, Delta)``
for ``n = V`` so that tests and analyses never re-derive it by hand.

Every sampler is a deterministic map of two uniforms (:meth:`~IntervalSampler.from_uniform`);
:meth:`~IntervalSampler.sample` only draws the uniforms. A span of 0 means
"no interval" (the sample has too few frames, or the sampler is ``none``).
"""
from __future__ import annotations

from fractions import Fraction

import torch

__all__ = [
    "IntervalSampler",
    "StartSpanSampler",
    "CurrentFrameStartSpanSampler",
    "SpanStartSampler",
    "FixedWindowSampler",
    "NoIntervalSampler",
    "interval_distribution",
    "make_interval_sampler",
    "INTERVAL_SAMPLERS",
]

Interval = tuple[int, int]


def _uniform_index(u: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``1 + floor(u * count)``: uniform on ``{1, ..., count}`` for ``u ~ U[0, 1)``."""
    return 1 + torch.floor(u * count.to(u.dtype)).long()


class IntervalSampler:
    """Base class: draws ``(start, span)`` per sample.

    Subclasses implement :meth:`from_uniform` and :meth:`distribution`.

    Examples:
        >>> import torch
        >>> from aed_rl.objectives import StartSpanSampler
        >>> sampler = StartSpanSampler()  # r = 1 + floor(u1 (n - 1)), Delta = 1 + floor(u2 (n - r))
        >>> sampler.from_uniform(torch.tensor([0.0, 0.99]), torch.tensor([0.99, 0.0]), torch.tensor([8, 8]))
        (tensor([1, 7]), tensor([7, 1]))
    """

    def from_uniform(
        self, u_first: torch.Tensor, u_second: torch.Tensor, num_frames: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The interval chosen by uniforms ``u_first, u_second in [0, 1)``.

        Args:
            u_first, u_second: ``[N]`` uniforms, one pair per sample.
            num_frames: ``long [N]``, usable future frames ``n`` per sample.

        Returns:
            ``(start, span)``, each ``long [N]``; ``span == 0`` means no interval.
        """
        raise NotImplementedError

    def distribution(self, intervals: int) -> dict[Interval, Fraction]:
        """Exact ``P(r, Delta)`` when all ``V = intervals`` future frames are usable."""
        raise NotImplementedError

    def sample(
        self, num_frames: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one interval per sample; see :meth:`from_uniform`."""
        if num_frames.dtype not in (torch.int32, torch.int64) or num_frames.ndim != 1:
            raise TypeError(
                f"{type(self).__name__}.sample: num_frames must be a 1-D integer tensor, "
                f"got {num_frames.dtype} of shape {tuple(num_frames.shape)}"
            )
        # float64 so that floor(u * n) never rounds up to n
        u = torch.rand((2, num_frames.numel()), dtype=torch.float64, generator=generator)
        return self.from_uniform(u[0].to(num_frames.device), u[1].to(num_frames.device), num_frames)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _where_valid(start: torch.Tensor, span: torch.Tensor, valid: torch.Tensor):
    """``(start, span)`` where ``valid``, ``(0, 0)`` (no interval) elsewhere."""
    zero = torch.zeros_like(start)
    return torch.where(valid, start, zero), torch.where(valid, span, zero)


class StartSpanSampler(IntervalSampler):
    """Start->Span (the paper's default): ``r ~ U{1..V-1}``, then ``Delta ~ U{1..V-r}``.

    ``P(r, Delta) = 1 / ((V - 1)(V - r))`` (App. H.3, Eq. 12);
    short spans dominate: for ``V = 8``, ``P(Delta = 1) = 37.04 %`` and
    ``P(Delta = 7) = 2.04 %``. The support ``r >= 1`` is the paper's (docs/design.md,
    "Motion-aware transition loss").

    Examples:
        >>> from aed_rl.objectives import StartSpanSampler, interval_distribution
        >>> joint, marginal = interval_distribution(StartSpanSampler(), 8)
        >>> round(float(marginal[1]) * 100, 2), round(float(marginal[7]) * 100, 2)
        (37.04, 2.04)
    """

    def from_uniform(self, u_first, u_second, num_frames):
        start = _uniform_index(u_first, num_frames - 1)
        span = _uniform_index(u_second, num_frames - start)
        return _where_valid(start, span, num_frames >= 2)

    def distribution(self, intervals):
        _check_intervals(intervals)
        return {
            (r, d): Fraction(1, intervals - 1) * Fraction(1, intervals - r)
            for r in range(1, intervals)
            for d in range(1, intervals - r + 1)
        }


class CurrentFrameStartSpanSampler(IntervalSampler):
    """Start->Span from the current frame, as the reference code samples: ``r ~ U{0..V-1}`` (``r = 0`` is the
    current frame ``t``), then ``Delta ~ U{1..V-r}``.

    ``P(r, Delta) = 1 / (V (V - r))``; for ``V = 8``: 36 intervals (the paper's support ``r >= 1`` has 28),
    ``P(Delta = 1) = H_8 / 8 = 33.97 %`` (paper: 37.04 %).

    Args:
        per_batch: one interval for the whole batch, drawn over the batch's most usable frames, as the
            reference draws it (samples without its frames get none); ``False``: one per sample.

    Examples:
        >>> import torch
        >>> from aed_rl.objectives import CurrentFrameStartSpanSampler, interval_distribution
        >>> joint, marginal = interval_distribution(CurrentFrameStartSpanSampler(), 8)
        >>> len(joint), round(float(marginal[1]) * 100, 2)
        (36, 33.97)
        >>> CurrentFrameStartSpanSampler().from_uniform(torch.tensor([0.0, 0.9]), torch.tensor([0.99, 0.0]),
        ...                                             torch.tensor([8, 5]))
        (tensor([0, 0]), tensor([8, 0]))
    """

    def __init__(self, per_batch: bool = True) -> None:
        self.per_batch = bool(per_batch)

    def from_uniform(self, u_first, u_second, num_frames):
        if self.per_batch and len(num_frames):
            frames = num_frames.max()
            start = torch.floor(u_first[:1] * frames.to(u_first.dtype)).long().expand_as(num_frames)
            span = _uniform_index(u_second[:1], frames - start[:1]).expand_as(num_frames)
            return _where_valid(start, span, start + span <= num_frames)
        start = torch.floor(u_first * num_frames.to(u_first.dtype)).long()
        span = _uniform_index(u_second, num_frames - start)
        return _where_valid(start, span, num_frames >= 1)

    def distribution(self, intervals):
        _check_intervals(intervals)
        return {
            (r, d): Fraction(1, intervals) * Fraction(1, intervals - r)
            for r in range(intervals)
            for d in range(1, intervals - r + 1)
        }

    def __repr__(self) -> str:
        return f"CurrentFrameStartSpanSampler(per_batch={self.per_batch})"


class SpanStartSampler(IntervalSampler):
    """Span->Start: ``Delta ~ U{1..V-1}``, then ``r ~ U{1..V-Delta}``.

    ``P(r, Delta) = 1 / ((V - 1)(V - Delta))``: every span length is equally
    likely (the App. H.2 ablation).

    Examples:
        >>> from aed_rl.objectives import SpanStartSampler, interval_distribution
        >>> _, marginal = interval_distribution(SpanStartSampler(), 8)
        >>> set(marginal.values())
        {Fraction(1, 7)}
    """

    def from_uniform(self, u_first, u_second, num_frames):
        span = _uniform_index(u_first, num_frames - 1)
        start = _uniform_index(u_second, num_frames - span)
        return _where_valid(start, span, num_frames >= 2)

    def distribution(self, intervals):
        _check_intervals(intervals)
        return {
            (r, d): Fraction(1, intervals - 1) * Fraction(1, intervals - d)
            for d in range(1, intervals)
            for r in range(1, intervals - d + 1)
        }


class FixedWindowSampler(IntervalSampler):
    """A fixed window: always ``r = start`` and ``Delta = span`` (App. H.2 ablation).

    The paper does not say which window its ablation fixed; the default is
    the whole future window after the first step, ``t + k -> t + V k``.
    Samples with fewer usable frames than the window needs get no interval.

    Args:
        start: ``r >= 0``.
        span: ``Delta >= 1``; ``None`` runs to the last usable frame of each
            sample (``Delta = n - r``).

    Examples:
        >>> import torch
        >>> from aed_rl.objectives import FixedWindowSampler
        >>> FixedWindowSampler(start=2, span=3).sample(torch.tensor([8, 4]))
        (tensor([2, 0]), tensor([3, 0]))
    """

    def __init__(self, start: int = 1, span: int | None = None) -> None:
        if not isinstance(start, int) or start < 0:
            raise ValueError(f"FixedWindowSampler: start must be an int >= 0, got {start!r}")
        if span is not None and (not isinstance(span, int) or span < 1):
            raise ValueError(f"FixedWindowSampler: span must be an int >= 1 or None, got {span!r}")
        self.start = start
        self.span = span

    def from_uniform(self, u_first, u_second, num_frames):
        start = torch.full_like(num_frames, self.start)
        span = num_frames - start if self.span is None else torch.full_like(num_frames, self.span)
        return _where_valid(start, span, (span >= 1) & (start + span <= num_frames))

    def distribution(self, intervals):
        _check_intervals(intervals)
        span = intervals - self.start if self.span is None else self.span
        if span < 1 or self.start + span > intervals:
            return {}
        return {(self.start, span): Fraction(1)}

    def __repr__(self) -> str:
        return f"FixedWindowSampler(start={self.start}, span={self.span})"


class NoIntervalSampler(IntervalSampler):
    """No interval sampling: the MT loss is off (the paper's "none", 96.8 % = -MT).

    Examples:
        >>> import torch
        >>> from aed_rl.objectives import NoIntervalSampler
        >>> NoIntervalSampler().sample(torch.tensor([8]))[1]
        tensor([0])
    """

    def from_uniform(self, u_first, u_second, num_frames):
        zero = torch.zeros_like(num_frames)
        return zero, zero

    def distribution(self, intervals):
        _check_intervals(intervals)
        return {}


def _check_intervals(intervals: int) -> None:
    if not isinstance(intervals, int) or intervals < 2:
        raise ValueError(f"intervals V must be an int >= 2, got {intervals!r}")


def interval_distribution(
    sampler: IntervalSampler, intervals: int
) -> tuple[dict[Interval, Fraction], dict[int, Fraction]]:
    """Exact joint ``P(r, Delta)`` and marginal ``P(Delta)`` of ``sampler`` for ``V = intervals``.

    Returns:
        ``(joint, marginal)`` as dicts of :class:`fractions.Fraction`; intervals
        with probability 0 are absent. Both sum to 1 (or are empty for ``none``).

    Examples:
        >>> from aed_rl.objectives import StartSpanSampler, interval_distribution
        >>> joint, marginal = interval_distribution(StartSpanSampler(), 3)
        >>> joint
        {(1, 1): Fraction(1, 4), (1, 2): Fraction(1, 4), (2, 1): Fraction(1, 2)}
        >>> marginal
        {1: Fraction(3, 4), 2: Fraction(1, 4)}
    """
    joint = sampler.distribution(intervals)
    marginal: dict[int, Fraction] = {}
    for (_, span), p in sorted(joint.items(), key=lambda item: item[0][1]):
        marginal[span] = marginal.get(span, Fraction(0)) + p
    return joint, marginal


#: Sampler names accepted by :func:`make_interval_sampler` and the loss config.
INTERVAL_SAMPLERS: dict[str, type[IntervalSampler]] = {
    "start_span": StartSpanSampler,
    "start_span_from_current": CurrentFrameStartSpanSampler,
    "span_start": SpanStartSampler,
    "fixed": FixedWindowSampler,
    "none": NoIntervalSampler,
}


def make_interval_sampler(name: str, **kwargs) -> IntervalSampler:
    """Build a sampler by name (``start_span``, ``start_span_from_current``, ``span_start``, ``fixed``, ``none``).

    ``kwargs`` go to the sampler (``fixed`` takes ``start``, ``span``; ``start_span_from_current``
    ``per_batch``).

    Examples:
        >>> make_interval_sampler("fixed", start=2, span=3)
        FixedWindowSampler(start=2, span=3)
    """
    if name not in INTERVAL_SAMPLERS:
        raise ValueError(f"unknown interval sampler {name!r}; expected one of {sorted(INTERVAL_SAMPLERS)}")
    return INTERVAL_SAMPLERS[name](**kwargs)
