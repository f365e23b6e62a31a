"""Typed settings of online fine-tuning rounds (``aed-rl finetune --config F [key=value ...]``).

The shipped files are ``aed_rl/configs/finetune/``; tables mirror the dataclass nesting.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from aed_rl.collectors.evaluation import EVAL_TASK_SET_SEED
from aed_rl.collectors.expert_gate import GATE_MODES
from aed_rl.data import REWARDS, check_absorbing_success
from aed_rl.devices import check_device_name
from aed_rl.trainers.checks import fraction, non_negative, positive

__all__ = ["CriticConfig", "FinetuneConfig", "GateConfig", "NoiseActorConfig", "RolloutConfig", "RoundTrainConfig", "RoundEvalConfig",
           "METHODS"]

#: ``"dagger"``: roll the learner out, label with the expert, aggregate, retrain. ``"demos"``: the control,
#: the same expert env steps spent on fresh demonstrations instead (plain BC on more demos). ``"critic"``:
#: from reward alone, a chunk critic choosing the best of N sampled chunks, distilled back into the policy.
METHODS = ("dagger", "demos", "critic")


@dataclass(frozen=True)
class GateConfig:
    """Who executes the rollouts' chunks (:class:`~aed_rl.collectors.ExpertGate`).

    Attributes:
        mode: one of :data:`~aed_rl.collectors.GATE_MODES`.
        beta: the expert's share of chunks per round (``"dagger"``; round ``r`` takes ``beta[r-1]``, the
            last repeated; empty: 0).
        threshold, stall_chunks, stall_distance: ``"hg"``'s takeover rule.
    """

    mode: str = "learner"
    beta: tuple[float, ...] = ()
    threshold: float = 0.5
    stall_chunks: int = 0
    stall_distance: float = 1e-3

    def __post_init__(self) -> None:
        if self.mode not in GATE_MODES:
            raise ValueError(f"GateConfig: mode={self.mode!r}; expected one of {GATE_MODES}")
        for i, beta in enumerate(self.beta):
            if not 0 <= beta <= 1:
                raise ValueError(f"GateConfig: beta[{i}]={beta} must lie in [0, 1]")
        non_negative("GateConfig", threshold=self.threshold, stall_chunks=self.stall_chunks,
                     stall_distance=self.stall_distance)

    def settings(self, round_index: int) -> dict:
        """:class:`~aed_rl.collectors.ExpertGate` keyword arguments of round ``round_index`` (1-based)."""
        beta = self.beta[min(round_index, len(self.beta)) - 1] if self.beta else 0.0
        return dict(mode=self.mode, beta=float(beta), threshold=self.threshold, stall_chunks=self.stall_chunks,
                    stall_distance=self.stall_distance)


@dataclass(frozen=True)
class RolloutConfig:
    """Each round's learner episodes (the expert's demonstrations, for ``method="demos"``).

    Attributes:
        episodes_per_task: learner episodes per task and round.
        max_steps: their step limit.
        task_set_seed: Meta-World's variation set (0: the demonstrations').
        seed: rollout seed (:func:`~aed_rl.collectors.labelled_rollouts.rollout_seed` with the round).
        workers, envs: processes, and envs per process stepped in lockstep.
    """

    episodes_per_task: int = 10
    max_steps: int = 250
    task_set_seed: int = 0
    seed: int = 0
    workers: int = 2
    envs: int = 4

    def __post_init__(self) -> None:
        positive("RolloutConfig", episodes_per_task=self.episodes_per_task, max_steps=self.max_steps,
                 workers=self.workers, envs=self.envs)
        non_negative("RolloutConfig", task_set_seed=self.task_set_seed, seed=self.seed)


@dataclass(frozen=True)
class RoundTrainConfig:
    """Each round's training: from the previous round's weights, on the demonstrations and all extra data so far.

    Attributes:
        steps: optimiser steps per round (a fresh AdamW, warm-up then cosine to ``final_lr``).
        lr, warmup_fraction, final_lr: its schedule.
        demo_fraction: share of each batch drawn from the demonstrations (the rest from the extra data).
        slices: a batch is drawn as this many slices, each from one buffer (``batch`` must divide by it).
        checkpoint_every: steps between the round's checkpoints (resume within a round).
    """

    steps: int = 1000
    lr: float = 1e-4
    warmup_fraction: float = 0.05
    final_lr: float = 1e-6
    demo_fraction: float = 0.5
    slices: int = 8
    checkpoint_every: int = 250

    def __post_init__(self) -> None:
        positive("RoundTrainConfig", steps=self.steps, lr=self.lr, slices=self.slices)
        fraction("RoundTrainConfig", warmup_fraction=self.warmup_fraction, demo_fraction=self.demo_fraction)
        non_negative("RoundTrainConfig", final_lr=self.final_lr, checkpoint_every=self.checkpoint_every)


@dataclass(frozen=True)
class RoundEvalConfig:
    """The fixed evaluation episodes after every round (round 0: the starting checkpoint).

    Attributes:
        episodes_per_task, max_steps, seed, task_set_seed: as ``aed-rl eval``'s (default: unseen variations).
        workers, envs: as ``aed-rl eval``'s.
    """

    episodes_per_task: int = 20
    max_steps: int = 250
    seed: int = 0
    task_set_seed: int = EVAL_TASK_SET_SEED
    workers: int = 2
    envs: int = 4

    def __post_init__(self) -> None:
        positive("RoundEvalConfig", episodes_per_task=self.episodes_per_task, max_steps=self.max_steps,
                 workers=self.workers, envs=self.envs)
        non_negative("RoundEvalConfig", seed=self.seed, task_set_seed=self.task_set_seed)


@dataclass(frozen=True)
class CriticConfig:
    """``method="critic"``: the chunk critic, how it acts, and when the policy is distilled.

    Attributes:
        reward: one of :data:`~aed_rl.data.REWARDS` (``"dense"`` needs datasets that keep rewards).
        reward_scale: multiplies the rewards the critic learns from (the dense reward sums to hundreds an
            episode: 0.01 brings its values to the order of the success reward's).
        absorbing_success: under the dense reward, the success is an absorbing state that keeps paying what
            the solving action earned (Meta-World: 10 a step, its most), so the chunk reaching it bootstraps
            with ``r / (1 - gamma)``. False (the default): the return ends at the success, and a shaped reward
            that pays progress short of it (a grasped object carried near its goal) is worth more than
            finishing. Off by default because it measured worse: best of 16 on MT10 fell from 74.5 to 69.0 %
            (reach from 19 to 8 of 20) for 3 more grasp-task successes in 60 (docs/results.md 13.5).
        demos: the demonstrations the critic learns from (default: the checkpoint's training data), e.g. the
            same collection recorded again with its rewards; of the checkpoint's tasks, cameras and sizes.
            The distillation keeps the checkpoint's.
        gamma: the per-step discount (a chunk of ``n`` actions bootstraps with ``gamma^n``).
        expectile: IQL's value expectile.
        ensemble, hidden: the critic's members and their width.
        steps: critic optimiser steps per round (round 0: on the demonstrations alone), from the previous
            round's critic. lr, batch_size: its AdamW and batches. tau: the target critic's soft update.
        online_fraction: share of each critic batch drawn from the rollouts (rounds >= 1).
        n: chunks sampled per replan by the best-of-N rollouts and evaluations (1: the policy's own chunk, so
            with ``distill_solved_only`` the rounds are filtered behaviour cloning, the critic's control; the
            best-of-N evaluation is then the ``N = 1`` one). temperature: the rollouts'
            softmax over the critic's scores (0: the best; evaluation always takes the best). margin: above 0,
            the chosen chunk runs only where the critic scores it more than ``margin`` above the policy's own
            chunk (:class:`~aed_rl.modules.BestOfNPlanner`), in the rollouts and the evaluations. noise_scale: the
            initial noise of the candidates but the policy's own is drawn this much wider (1: the policy's own
            samples; above, more varied chunks for a policy whose noises map to nearly one chunk).
        distill_every: train the policy on its own rollouts (PA-RL) after every this many rounds (0: never;
            the weights then stay the starting checkpoint's).
        distill_solved_only: distill only the rollouts' solved episodes (filtered behaviour cloning of the
            chosen chunks); False: every executed chunk, as PA-RL.
        checkpoint: start from this critic (``critic.pt`` of another run over the same observation layout)
            instead of training round 0's.
        checkpoint_every: critic steps between its checkpoints (resume within a round).
        selection_observations: observations of the critic's data (demonstrations and rollouts, as its batches
            mix them) on which each round's best-of-``N`` choice is inspected
            (:func:`~aed_rl.modules.selection_statistics`: what the critic expects to gain against
            how much its members disagree), kept in the round's record; 0: none.
    """

    reward: str = "success"
    reward_scale: float = 1.0
    absorbing_success: bool = False
    demos: str = ""
    gamma: float = 0.99
    expectile: float = 0.7
    ensemble: int = 2
    hidden: int = 256
    steps: int = 2000
    lr: float = 3e-4
    batch_size: int = 256
    tau: float = 0.005
    online_fraction: float = 0.5
    n: int = 16
    temperature: float = 0.0
    margin: float = 0.0
    noise_scale: float = 1.0
    distill_every: int = 1
    distill_solved_only: bool = False
    checkpoint: str = ""
    checkpoint_every: int = 500
    selection_observations: int = 512

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"CriticConfig: reward={self.reward!r}; expected one of {REWARDS}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"CriticConfig: gamma={self.gamma} must lie in (0, 1]")
        check_absorbing_success("CriticConfig", self.absorbing_success, self.reward, self.gamma)
        if not 0 < self.expectile < 1:
            raise ValueError(f"CriticConfig: expectile={self.expectile} must lie in (0, 1)")
        positive("CriticConfig", reward_scale=self.reward_scale, ensemble=self.ensemble, hidden=self.hidden, steps=self.steps, lr=self.lr,
                 batch_size=self.batch_size, tau=self.tau, n=self.n, noise_scale=self.noise_scale)
        fraction("CriticConfig", online_fraction=self.online_fraction, tau=self.tau)
        non_negative("CriticConfig", temperature=self.temperature, margin=self.margin, distill_every=self.distill_every,
                     checkpoint_every=self.checkpoint_every, selection_observations=self.selection_observations)


@dataclass(frozen=True)
class NoiseActorConfig:
    """``method="critic"``'s DSRL ablation (:mod:`aed_rl.finetuning.noise_space`): on every round's critic, a
    SAC actor choosing the frozen flow policy's initial noise, evaluated on the fixed episodes.

    Attributes:
        evaluate: train and evaluate it (it only adds products: it may be turned on over a finished run).
        passes: tables of transitions drawn (the first from ``N(0, I)``, the others from the actor so far),
            ``steps`` SAC steps after each.
        observations: observations of the critic's data per pass, each with ``noises`` noises.
        bound: the noise's range ``[-bound, bound]`` per value (the actor's tanh squashing).
        hidden: width of the actor and of each noise-space critic. steps: SAC steps per pass. lr, batch_size,
        tau: their AdamW, batches and target soft update. alpha_init: SAC's initial entropy temperature
            (tuned from there towards the entropy ``-H d_f``). At 0.1 the entropy term (88 nats for
            ``H d_f = 64`` noise values at the start, so about 9) outweighs the critic's values (of order 1
            on MT10), and 3000 steps left the actor near uniform.
    """

    evaluate: bool = False
    passes: int = 3
    observations: int = 1024
    noises: int = 8
    bound: float = 2.0
    hidden: int = 256
    steps: int = 1000
    lr: float = 3e-4
    batch_size: int = 256
    tau: float = 0.005
    alpha_init: float = 0.001

    def __post_init__(self) -> None:
        positive("NoiseActorConfig", passes=self.passes, observations=self.observations, noises=self.noises, bound=self.bound,
                 hidden=self.hidden, steps=self.steps, lr=self.lr, batch_size=self.batch_size, tau=self.tau,
                 alpha_init=self.alpha_init)
        fraction("NoiseActorConfig", tau=self.tau)


@dataclass(frozen=True)
class FinetuneConfig:
    """Online fine-tuning of a trained checkpoint, in rounds.

    Attributes:
        checkpoint: the trained run's ``checkpoint.pt`` (its demonstrations, stages and config are reused).
        out_dir: where the rounds go (default ``<checkpoint's run>/finetune-<method>``).
        method: one of :data:`METHODS`.
        budget_from: ``method="demos"``: a finished ``"dagger"`` out dir whose expert env steps, per round and
            task, the fresh demonstrations spend.
        rounds: rounds of roll out (or collect), train, evaluate. ``method="critic"`` also takes 0: round 0
            alone (the start evaluated, the critic trained on the demonstrations, the best of ``N`` by it).
        critic: ``method="critic"``'s critic, acting and distillation.
        noise_actor: ``method="critic"``'s DSRL ablation.
        tasks: the tasks (default: the checkpoint's training tasks).
        label_horizon: ``H`` of the expert labels (0: the model's horizon).
        final_rollouts: after the last round, roll the final policy out once more (labelled, not trained
            on) to measure its disagreement with the expert.
        threads: torch threads of this process (training).
        progress: tqdm bars.
        device: where the rounds train, roll out and evaluate (:func:`~aed_rl.devices.resolve_device`; the
            envs stay on the CPU).
    """

    checkpoint: str = ""
    out_dir: str = ""
    method: str = "dagger"
    budget_from: str = ""
    rounds: int = 3
    tasks: tuple[str, ...] = ()
    label_horizon: int = 0
    final_rollouts: bool = True
    gate: GateConfig = field(default_factory=GateConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    train: RoundTrainConfig = field(default_factory=RoundTrainConfig)
    eval: RoundEvalConfig = field(default_factory=RoundEvalConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    noise_actor: NoiseActorConfig = field(default_factory=NoiseActorConfig)
    threads: int = 1
    progress: bool = True
    device: str = "auto"

    def __post_init__(self) -> None:
        check_device_name(self.device)
        if self.method not in METHODS:
            raise ValueError(f"FinetuneConfig: method={self.method!r}; expected one of {METHODS}")
        positive("FinetuneConfig", threads=self.threads)
        (non_negative if self.method == "critic" else positive)("FinetuneConfig", rounds=self.rounds)
        non_negative("FinetuneConfig", label_horizon=self.label_horizon)
