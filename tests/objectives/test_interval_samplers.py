"""Interval samplers of the MT loss: exact distributions (App. H.3) against their code."""
from __future__ import annotations

import math
from collections import Counter
from fractions import Fraction

import pytest
import torch

from aed_rl.objectives import (
    CurrentFrameStartSpanSampler,
    FixedWindowSampler,
    NoIntervalSampler,
    SpanStartSampler,
    StartSpanSampler,
    interval_distribution,
    make_interval_sampler,
)


def _grid_distribution(sampler, num_frames: int) -> dict[tuple[int, int], Fraction]:
    """Push an exact midpoint grid of uniforms through the sampler's own map.

    With ``n - 1`` cells for the first uniform and ``lcm(1..n-1)`` for the
    second (``n = num_frames``), every two-stage uniform choice gets exactly its share of cells, so
    the counts are the sampler's exact distribution, not an estimate.
    """
    n1, n2 = num_frames - 1, math.lcm(*range(1, num_frames))
    u1 = ((torch.arange(n1, dtype=torch.float64) + 0.5) / n1).repeat_interleave(n2)
    u2 = ((torch.arange(n2, dtype=torch.float64) + 0.5) / n2).repeat(n1)
    start, span = sampler.from_uniform(u1, u2, torch.full((n1 * n2,), num_frames))
    counts = Counter((int(r), int(d)) for r, d in zip(start, span) if d > 0)
    return {interval: Fraction(c, n1 * n2) for interval, c in counts.items()}


class TestStartSpanSampler:
    V = 8

    def test_paper_marginal_percentages(self):
        _, marginal = interval_distribution(StartSpanSampler(), self.V)
        assert round(float(marginal[1]) * 100, 2) == 37.04
        assert round(float(marginal[7]) * 100, 2) == 2.04

    def test_closed_forms_of_app_h3(self):
        V = self.V
        joint, marginal = interval_distribution(StartSpanSampler(), V)
        expected_joint = {
            (r, d): Fraction(1, (V - 1) * (V - r)) for r in range(1, V) for d in range(1, V - r + 1)
        }
        assert joint == expected_joint
        assert marginal == {
            d: Fraction(1, V - 1) * sum(Fraction(1, V - r) for r in range(1, V - d + 1)) for d in range(1, V)
        }
        assert sum(joint.values()) == 1

    def test_sampling_code_matches_by_enumeration(self):
        joint, _ = interval_distribution(StartSpanSampler(), self.V)
        assert _grid_distribution(StartSpanSampler(), self.V) == joint

    def test_draws_match_within_sampling_error(self):
        n = 100_000
        start, span = StartSpanSampler().sample(
            torch.full((n,), self.V), generator=torch.Generator().manual_seed(0)
        )
        joint, marginal = interval_distribution(StartSpanSampler(), self.V)
        for d, p in marginal.items():
            freq = (span == d).double().mean().item()
            assert abs(freq - float(p)) < 4 * math.sqrt(float(p) * (1 - float(p)) / n), d
        observed = set(zip(start.tolist(), span.tolist()))
        assert observed == set(joint)  # no draw outside the support, every cell reached

    def test_draws_respect_each_samples_usable_frames(self):
        num_frames = torch.tensor([8, 5, 2, 1, 0]).repeat(2000)
        start, span = StartSpanSampler().sample(num_frames, generator=torch.Generator().manual_seed(1))
        has_interval = span > 0
        assert torch.equal(has_interval, num_frames >= 2)
        assert bool((start[has_interval] >= 1).all())
        assert bool((start + span <= num_frames)[has_interval].all())
        # a sample with n usable frames is sampled as if V = n
        assert _grid_distribution(StartSpanSampler(), 5) == interval_distribution(StartSpanSampler(), 5)[0]


class TestCurrentFrameStartSpanSampler:
    """The reference code's support: starts from the current frame, one interval per batch."""

    def test_36_intervals_and_the_reference_marginal(self):
        V = 8
        joint, marginal = interval_distribution(CurrentFrameStartSpanSampler(), V)
        assert joint == {(r, d): Fraction(1, V * (V - r)) for r in range(V) for d in range(1, V - r + 1)}
        assert len(joint) == 36 and sum(joint.values()) == 1
        assert marginal[1] == Fraction(761, 2240) and round(float(marginal[1]) * 100, 2) == 33.97  # H_8 / 8

    def test_per_sample_draws_are_the_distribution_by_enumeration(self):
        V = 8
        n1, n2 = V, math.lcm(*range(1, V + 1))  # a start among V, then a span among V - r
        u1 = ((torch.arange(n1, dtype=torch.float64) + 0.5) / n1).repeat_interleave(n2)
        u2 = ((torch.arange(n2, dtype=torch.float64) + 0.5) / n2).repeat(n1)
        start, span = CurrentFrameStartSpanSampler(per_batch=False).from_uniform(u1, u2, torch.full((n1 * n2,), V))
        counts = Counter(zip(start.tolist(), span.tolist()))
        assert {k: Fraction(c, n1 * n2) for k, c in counts.items()} == interval_distribution(
            CurrentFrameStartSpanSampler(), V)[0]

    def test_one_interval_per_batch_and_none_for_samples_without_its_frames(self):
        sampler = CurrentFrameStartSpanSampler()
        draws = set()
        generator = torch.Generator().manual_seed(0)
        for _ in range(400):
            start, span = sampler.sample(torch.tensor([8, 8, 8, 3]), generator=generator)
            assert len(set(zip(start[:3].tolist(), span[:3].tolist()))) == 1  # the batch shares it
            r, d = int(start[0]), int(span[0])
            draws.add((r, d))
            assert (int(start[3]), int(span[3])) == ((r, d) if r + d <= 3 else (0, 0))
        assert draws == set(interval_distribution(sampler, 8)[0])  # every interval of the support is drawn
        start, span = CurrentFrameStartSpanSampler(per_batch=False).sample(torch.tensor([0, 1]))
        assert span.tolist()[0] == 0 and (start.tolist()[1], span.tolist()[1]) == (0, 1)


class TestSpanStartSampler:
    def test_enumeration_and_uniform_spans(self):
        V = 8
        joint, marginal = interval_distribution(SpanStartSampler(), V)
        assert _grid_distribution(SpanStartSampler(), V) == joint
        assert joint == {
            (r, d): Fraction(1, (V - 1) * (V - d)) for d in range(1, V) for r in range(1, V - d + 1)
        }
        assert marginal == {d: Fraction(1, V - 1) for d in range(1, V)}


class TestFixedAndNone:
    def test_fixed_window(self):
        assert interval_distribution(FixedWindowSampler(), 8)[0] == {(1, 7): 1}
        assert interval_distribution(FixedWindowSampler(start=2, span=3), 8)[0] == {(2, 3): 1}
        start, span = FixedWindowSampler().sample(torch.tensor([8, 4, 1]))
        assert start.tolist() == [1, 1, 0] and span.tolist() == [7, 3, 0]

    def test_none_draws_nothing(self):
        assert interval_distribution(NoIntervalSampler(), 8) == ({}, {})
        assert NoIntervalSampler().sample(torch.full((5,), 8))[1].eq(0).all()

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="start"):
            FixedWindowSampler(start=-1)
        with pytest.raises(ValueError, match="span"):
            FixedWindowSampler(span=0)
        with pytest.raises(ValueError, match="intervals"):
            interval_distribution(StartSpanSampler(), 1)
        with pytest.raises(ValueError, match="unknown interval sampler"):
            make_interval_sampler("random")
        with pytest.raises(TypeError, match="num_frames"):
            StartSpanSampler().sample(torch.full((3,), 8.0))
