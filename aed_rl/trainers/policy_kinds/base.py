"""The registry of policy kinds and the entry each kind registers (:class:`PolicyKind`).

A kind is everything that differs between ``TrainConfig.policy`` values: the
switches its network takes and what else of the config it reads, its own
settings, its network, its loss, the window features it trains on and how a
checkpoint's deployment dict becomes a deployed policy. Everything else (the
stages, the replay buffer, the loop, the checkpoint) is shared: adding a kind
is one file with a :class:`PolicyKind` subclass decorated by
:func:`register_kind`.

Examples:
    >>> switches = Switches({"prefix": "none"}, {"prefix": ("none", "aed"), "injection": ("prefix",)})
    >>> switches["prefix"], dict(switches) == {"prefix": "none"}
    ('none', True)
    >>> Switches({"prefix": "both"}, {"prefix": ("none", "aed")})
    Traceback (most recent call last):
        ...
    ValueError: TrainConfig.model: prefix='both'; expected one of ('none', 'aed')
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.data import DemonstrationDataset, WindowFeature
from aed_rl.modules import ChunkPolicy
from aed_rl.trainers.checkpoint import CheckpointError

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.stages import PreparedStages

__all__ = ["KINDS", "PolicyKind", "Switches", "register_kind", "rebuilding", "switch_names"]

#: ``TrainConfig.policy`` value -> its registered entry, in registration order.
KINDS: dict[str, "PolicyKind"] = {}


@dataclass(frozen=True, eq=False)  # compared as a mapping
class Switches(Mapping[str, str]):
    """The architecture switches a network is built with: name -> value, each one of ``allowed[name]``.

    A read-only mapping (``dict(switches)`` gives the keyword arguments); built by
    :meth:`PolicyKind.take_switches`.

    Attributes:
        chosen: the switches set (the others keep the network's defaults).
        allowed: name -> allowed values (the network class's ``SWITCHES``).
    """

    chosen: Mapping[str, str]
    allowed: Mapping[str, tuple[str, ...]]

    def __post_init__(self) -> None:
        for name, value in self.chosen.items():
            if value not in self.allowed[name]:
                raise ValueError(f"TrainConfig.model: {name}={value!r}; expected one of {self.allowed[name]}")

    def __getitem__(self, name: str) -> str:
        return self.chosen[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.chosen)

    def __len__(self) -> int:
        return len(self.chosen)


@contextmanager
def rebuilding(source: object) -> Iterator[None]:
    """Rebuilding the saved policy of checkpoint ``source``: a saved value that does not fit is a
    :class:`~aed_rl.trainers.CheckpointError` naming the file."""
    try:
        yield
    except (RuntimeError, TypeError, ValueError, KeyError) as err:
        raise CheckpointError(f"{source}: the saved model does not rebuild ({type(err).__name__}: {err})") from err


class PolicyKind(ABC):
    """One ``TrainConfig.policy`` value: what it reads of the config, what it builds, trains and deploys.

    Subclasses set the class attributes and implement the abstract methods; :func:`register_kind` makes one
    trainable (``TrainConfig(policy=name)``) and loadable (:func:`~aed_rl.trainers.load_policy`).

    Attributes:
        name: the ``TrainConfig.policy`` value (also ``checkpoint["deployment"]["policy"]``).
        switches: the ``[model]`` switches its network takes (name -> allowed values): its network
            class's ``SWITCHES``; a config that sets another kind's switch is refused.
        reads_history: whether it reads the action history (the dictionary input): only then may a
            config set ``ablation``, ``history_dropout`` and ``tokenizer.aggregation``.
    """

    name: ClassVar[str]
    switches: ClassVar[Mapping[str, tuple[str, ...]]] = {}
    reads_history: ClassVar[bool] = False

    def settings(self, baseline: Mapping[str, Any]) -> Any:
        """Its own typed settings, validated, from the ``[baseline]`` table (``dataclasses.asdict`` of a
        :class:`~aed_rl.trainers.BaselineConfig`, as checkpoints save it); ``None``: it has none."""
        return None

    def check(self, cfg: TrainConfig) -> None:
        """Refuse a config this kind cannot train (after the checks every kind shares)."""

    def take_switches(self, values: Mapping[str, str]) -> Switches:
        """The switches of ``values`` that its network takes, validated (a checkpoint's saved switches
        may hold others: every kind's checkpoint saves the ablation's ``prefix``)."""
        return Switches({k: v for k, v in values.items() if k in self.switches}, self.switches)

    @abstractmethod
    def network_dims(self, cfg: TrainConfig, dataset: DemonstrationDataset, prepared: PreparedStages) -> dict:
        """The data-dependent sizes of its network (saved as ``deployment["dims"]``)."""

    @abstractmethod
    def build_network(self, model_config: dict, dims: dict, switches: Switches,
                      baseline: Mapping[str, Any]) -> nn.Module:
        """Its network from the saved sizes (a :class:`~aed_rl.config.ModelConfig` dict),
        :meth:`network_dims`, its switches and the ``[baseline]`` table."""

    @abstractmethod
    def make_loss(self, cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
        """The ``LossModule`` that trains ``network``."""

    @abstractmethod
    def window_features(self, cfg: TrainConfig, prepared: PreparedStages) -> list[WindowFeature]:
        """What its training windows gather besides the instruction embedding and the normalised state
        (:func:`~aed_rl.trainers.make_window_sampler`)."""

    @abstractmethod
    def deploy(self, network: nn.Module, model_config: dict, deployment: dict, source: object, common: dict,
               overrides: dict) -> ChunkPolicy:
        """The deployed policy over the trained ``network``.

        Args:
            network: the rebuilt network, weights loaded.
            model_config: the saved :class:`~aed_rl.config.ModelConfig` dict.
            deployment: ``checkpoint["deployment"]``.
            source: the checkpoint's path (for :func:`rebuilding`).
            common: the :class:`~aed_rl.modules.ChunkPolicy` arguments every kind gets (VAE,
                instruction encoder, action bounds, state normalisation, ``execute_steps``).
            overrides: the caller's keyword arguments of :func:`~aed_rl.trainers.load_policy`.
        """


def register_kind(cls: type[PolicyKind]) -> type[PolicyKind]:
    """Class decorator: register an instance of ``cls`` under ``cls.name`` (a name may be taken once)."""
    if cls.name in KINDS:
        raise ValueError(f"register_kind: policy kind {cls.name!r} is already registered ({type(KINDS[cls.name])})")
    KINDS[cls.name] = cls()
    return cls


def switch_names() -> tuple[str, ...]:
    """Every switch a ``[model]`` table may hold: those of the registered kinds, in registration order."""
    return tuple(dict.fromkeys(name for kind in KINDS.values() for name in kind.switches))
