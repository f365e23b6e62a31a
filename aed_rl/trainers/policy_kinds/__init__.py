"""The policy kinds: one registry entry (:class:`PolicyKind`) per ``TrainConfig.policy`` value.

- ``aed`` (:mod:`~aed_rl.trainers.policy_kinds.aed`): ``AEDWorldActionModel``, trained by ``make_aed_loss``
  (flow matching of video and actions + MT), deployed as an ``AEDPolicy``;
- ``flow_matching`` (:mod:`~aed_rl.trainers.policy_kinds.flow_matching`):
  :class:`~aed_rl.modules.FlowMatchingActionModel`, trained by ``FlowMatchingLoss(video=False)`` (AED's
  action term alone), deployed as a ``ChunkPolicy`` over a ``FlowMatchingSampler`` (Euler steps);
- ``act`` (:mod:`~aed_rl.trainers.policy_kinds.act`): TorchRL's ``ACTModel`` + ``ACTLoss``, deployed as a
  ``ChunkPolicy`` over an :class:`~aed_rl.modules.ACTPlanner`;
- ``diffusion`` (:mod:`~aed_rl.trainers.policy_kinds.diffusion`): TorchRL's ``DiffusionActor`` +
  ``DiffusionBCLoss``, deployed as a ``ChunkPolicy`` over a :class:`~aed_rl.modules.DiffusionPlanner`.

A kind is one file: a :class:`PolicyKind` subclass (its switches, what it reads, its own settings, network,
loss, window features and deployment) decorated by :func:`register_kind`; no code outside it tests its name.

Same data, same budget: every kind trains in the same :func:`~aed_rl.trainers.train`
loop (optimiser, schedule, steps, batch size, seed) from the same replay buffer
and windows; the frozen stages (VAE, features) are the same cached ones. What
the baselines see (the present only) is :mod:`~aed_rl.trainers.policy_kinds.baseline`'s.

Sizes come from the same :class:`~aed_rl.config.ModelConfig`: width
``model_dim`` (``d_a``), ``layers``, ``heads``, ``head_dim``, ``mlp_ratio``,
horizon ``H`` and ``execute_steps``; the flow-matching baseline samples with
the same ``euler_steps`` and ``tau_shift``. Trainable parameters at the
``cpu`` preset (Meta-World: ``d_f=4``, ``d_s=39``; ``R=32`` latent tokens of
``c_z=16``; hashing instructions ``T_c=16, d_c=64``), printed by ``aed-rl train``:

=================  ==========  ===================================================
kind               parameters
=================  ==========  ===================================================
``aed``            5.17 M      4.36 M without the MT predictor (training only)
``flow_matching``  1.25 M      the action expert's 4 layers alone are 1.06 M
``act``            2.07 M      0.79 M encoder, 1.06 M decoder, 0.20 M ``obs_proj``
``diffusion``      1.25 M      the flow-matching network
=================  ==========  ===================================================

The baselines are smaller by what they lack (the video expert, the
dictionary, the visual memory). For a parameter-matched comparison widen
them: ``model.model_dim=256 model.head_dim=64`` gives 4.85 M (flow
matching, diffusion) and 7.81 M (ACT).

Examples:
    >>> POLICY_KINDS
    ('aed', 'flow_matching', 'act', 'diffusion')
    >>> KINDS["act"].switches, sorted(KINDS["diffusion"].switches), KINDS["aed"].reads_history
    ({}, ['state_conditioning'], True)
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.data import DemonstrationDataset
from aed_rl.modules import ChunkPlanner
from aed_rl.trainers.policy_kinds.base import KINDS, PolicyKind, Switches, rebuilding, register_kind, switch_names
from aed_rl.trainers.policy_kinds.baseline import BaselineKind

# the built-in kinds register on import, in this order (the order error messages list them in)
from aed_rl.trainers.policy_kinds.aed import AED
from aed_rl.trainers.policy_kinds.flow_matching import FlowMatching
from aed_rl.trainers.policy_kinds.act import ACT, ACTSettings
from aed_rl.trainers.policy_kinds.diffusion import Diffusion, DiffusionSettings

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.stages import PreparedStages

__all__ = ["KINDS", "POLICY_KINDS", "PolicyKind", "BaselineKind", "Switches", "register_kind", "rebuilding",
           "switch_names",
           "AED", "FlowMatching", "ACT", "ACTSettings", "Diffusion", "DiffusionSettings",
           "network_dims", "build_network", "make_policy_loss", "make_planner"]

#: The built-in kinds (:data:`KINDS` also holds any registered after them).
POLICY_KINDS = tuple(KINDS)


def _kind(name: str) -> PolicyKind:
    if name not in KINDS:
        raise ValueError(f"unknown policy kind {name!r}; expected one of {tuple(KINDS)}")
    return KINDS[name]


def network_dims(cfg: TrainConfig, dataset: DemonstrationDataset, prepared: PreparedStages) -> dict:
    """The data-dependent sizes of ``cfg.policy``'s network (saved in the checkpoint)."""
    return _kind(cfg.policy).network_dims(cfg, dataset, prepared)


def build_network(kind: str, model_config: dict, dims: dict, *, switches: dict, baseline: dict) -> nn.Module:
    """The network of ``kind`` from the saved sizes (a :class:`~aed_rl.config.ModelConfig` dict), saved
    switches (those its network takes are used), :func:`network_dims` and a
    :class:`~aed_rl.trainers.BaselineConfig` dict."""
    entry = _kind(kind)
    return entry.build_network(model_config, dims, entry.take_switches(switches), baseline)


def make_policy_loss(cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
    """The loss that trains ``cfg.policy``'s ``network``."""
    return _kind(cfg.policy).make_loss(cfg, network, dims)


def make_planner(kind: str, network: nn.Module, model_config: dict, dims: dict, **options) -> ChunkPlanner:
    """A baseline's trained ``network`` as the :class:`~aed_rl.modules.ChunkPlanner` of its
    :class:`~aed_rl.modules.ChunkPolicy`; ``options`` (flow matching only): ``steps``, ``shift``."""
    entry = _kind(kind)
    if not isinstance(entry, BaselineKind):
        raise ValueError(f"make_planner: policy={kind!r} deploys no ChunkPlanner (see load_policy)")
    entry.check_planner_options(options)
    return entry.planner(network, model_config, dims, **options)
