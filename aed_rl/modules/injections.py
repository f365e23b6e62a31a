"""How the prefix ``e_v [B, V, d_a]`` enters the action expert (the ``injection`` switch; paper Eq. 6, App. H.5).

An injection maps the prefix (``None`` without one) to what :class:`~aed_rl.modules.MixtureOfTransformers`
takes: a segment that leads the action stream, and tokens every action layer cross-attends to. Neither
injection has parameters of its own: the cross-attention's live in the action layers (``injection_dim``).
"""
from __future__ import annotations

import torch

from aed_rl.modules.experts import PREFIX, MixtureOfTransformers, Stream

__all__ = ["INJECTIONS", "CrossAttentionInjection", "Injection", "PrefixInjection"]


class Injection:
    """One ``injection`` value: the prefix -> ``(lead, injected)`` for the experts."""

    def injection_dim(self, prefix_dim: int | None) -> int | None:
        """The width of the tokens each action layer cross-attends to (``None``: no such modules)."""
        return None

    def inputs(self, prefix: torch.Tensor | None, mot: MixtureOfTransformers) -> tuple[Stream | None, torch.Tensor | None]:
        """``prefix [B, V, d_a]`` or ``None`` -> (the action stream's leading segment, the injected tokens)."""
        raise NotImplementedError


class PrefixInjection(Injection):
    """``injection="prefix"``, the paper: ``a* = [e_v ; a_n]`` (Eq. 6).

    The ``V`` prefix tokens lead the action stream as the ``PREFIX`` group, modulated at ``tau = 0`` (they
    are clean): they see the first frame and each other, the actions see them, the video does not.
    """

    def inputs(self, prefix: torch.Tensor | None, mot: MixtureOfTransformers) -> tuple[Stream | None, None]:
        if prefix is None:
            return None, None
        clean = mot.action_time.clean(prefix.shape[0])[1]
        return Stream(prefix, [(PREFIX, prefix.shape[1])], [clean]), None


class CrossAttentionInjection(Injection):
    """``injection="cross_attention"``: a residual cross-attention to the prefix in every action layer."""

    def injection_dim(self, prefix_dim: int | None) -> int | None:
        return prefix_dim

    def inputs(self, prefix: torch.Tensor | None, mot: MixtureOfTransformers) -> tuple[None, torch.Tensor | None]:
        return None, prefix


#: How the prefix enters the action expert (App. H.5, "prefix injection").
INJECTIONS: dict[str, Injection] = {"prefix": PrefixInjection(), "cross_attention": CrossAttentionInjection()}
