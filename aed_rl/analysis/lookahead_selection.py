"""How much choosing among the flow policy's own chunks can gain, judged by the simulator itself.

Best of N (:class:`~aed_rl.modules.BestOfNPlanner`) can only be as good as the best of the ``N`` chunks the
policy samples, and its critic's ranking of them. :class:`LookaheadPlanner` replaces the critic by the
simulator: at each replanning it samples the same ``N`` candidates, saves the simulator
(:meth:`~aed_rl.collectors.MetaWorldEnv.save_state`), runs each candidate's executed steps from there without
rendering, scores it by the env's reward summed over those steps, restores the simulator and executes the
best. That one-chunk oracle's success rate is what selection among these candidates gains with a perfect
view of the next chunk. Given critics, every decision also records how each ranks the same candidates against
their true returns (Spearman's rank correlation, and the true return of its pick). The critics do not act and
draw no random numbers, so runs with other critics replay the same decisions.

:func:`lookahead_evaluation` runs it on :func:`~aed_rl.collectors.evaluate`'s episodes (sequentially: one
env, ``envs=1``), so the result is an evaluation directory that ``aed-rl compare`` pairs with any other
evaluation of the same seed, plus ``lookahead.json`` with the decisions' statistics.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from aed_rl.collectors.evaluation import EVAL_TASK_SET_SEED, evaluate
from aed_rl.collectors.registry import make_env
from aed_rl.files import write_text_atomic
from aed_rl.keys import ACTION_KEY, FRAME_REQUEST_KEY
from aed_rl.modules import ChunkCritic, FlowMatchingSampler
from aed_rl.modules._checks import check_positive_int
from aed_rl.modules.best_of_n import check_selection, ensemble_score, sample_candidates
from aed_rl.modules.sampler_planner import SamplerPlanner

__all__ = ["LookaheadPlanner", "LOOKAHEAD_NAME", "lookahead_evaluation", "lookahead_summary"]

#: The decisions' statistics, written beside the evaluation's results.
LOOKAHEAD_NAME = "lookahead.json"


class LookaheadPlanner(SamplerPlanner):
    """A chunk planner that executes, of ``n`` chunks sampled from ``sampler``, the one whose executed steps
    collect the most reward in the simulator (one observation per call: a sequential env).

    Args:
        sampler: the flow policy's sampler.

    Keyword Args:
        n: candidates per replanning (candidate 0 is the chunk ``n = 1`` would run).
        steps: the actions of a chunk that run (the policy's ``execute_steps``): what each candidate is
            scored on.
        env_actions: normalised actions ``[..., d_f]`` -> the env's, as the policy maps them (its
            :meth:`~aed_rl.modules.ChunkPolicy.env_actions`).
        critics: named critics whose ranking of the same candidates is recorded (not acted on).
        reduction: how a critic's ensemble values become a score, as :class:`~aed_rl.modules.BestOfNPlanner`'s.
        noise_scale: the candidates' initial noise scale but candidate 0's
            (:func:`~aed_rl.modules.best_of_n.sample_candidates`).

    Attributes:
        env: the unbatched env the policy acts in (set it before each episode; it must have ``save_state``
            and ``load_state``, as :class:`~aed_rl.collectors.MetaWorldEnv` has).
        decisions: one dict per replanning: ``task``, ``returns [n]`` (the candidates' summed rewards),
            ``choice``, ``spread`` (how far apart the candidates' executed actions are: their standard
            deviation over the candidates, normalised units, averaged over steps and dimensions), and
            ``scores``: ``{critic name: [n]}``.
    """

    def __init__(self, sampler: FlowMatchingSampler, *, n: int, steps: int,
                 env_actions: Callable[[torch.Tensor], torch.Tensor], critics: Mapping[str, ChunkCritic] | None = None,
                 reduction: str = "min", noise_scale: float = 1.0) -> None:
        super().__init__(sampler)
        check_positive_int("LookaheadPlanner", "n", n)
        if not 1 <= steps <= sampler.horizon:
            raise ValueError(f"LookaheadPlanner: steps={steps} must lie in [1, horizon={sampler.horizon}]")
        critics = dict(critics or {})
        for name, critic in critics.items():
            if critic.action_dim != sampler.action_dim or critic.chunk_steps != steps:
                raise ValueError(f"LookaheadPlanner: critic {name!r} scores {critic.chunk_steps} actions of "
                                 f"{critic.action_dim} dimensions; the policy executes {steps} of {sampler.action_dim}")
        check_selection("LookaheadPlanner", reduction, noise_scale)
        self.n, self.steps, self.critics, self.reduction = n, steps, nn.ModuleDict(critics), reduction
        self.noise_scale = float(noise_scale)
        self.env_actions = env_actions
        self.env = None
        self.decisions: list[dict] = []

    def returns(self, chunks: torch.Tensor) -> torch.Tensor:
        """``float64 [n]``: the reward each of ``chunks [n, H, d_f]`` (normalised) collects over its first
        ``steps`` actions from the env's current state (fewer where the episode ends); the env is left as
        it was."""
        env = self.env
        if env is None:
            raise ValueError("LookaheadPlanner: no env to look ahead in; set planner.env to the episode's env")
        if not (hasattr(env, "save_state") and hasattr(env, "load_state")):
            raise ValueError(f"LookaheadPlanner: {type(env).__name__} cannot save and restore its simulator "
                             "state (save_state/load_state); the lookahead needs it")
        actions = self.env_actions(chunks[:, : self.steps].float())
        saved = env.save_state()
        totals = torch.zeros(len(chunks), dtype=torch.float64)
        try:
            for i, chunk in enumerate(actions):
                env.load_state(saved)
                for action in chunk:
                    out = env.step(TensorDict({ACTION_KEY: action, FRAME_REQUEST_KEY: torch.tensor(False)})).get("next")
                    totals[i] += float(out.get("reward"))
                    if out.get("done").any():
                        break
        finally:
            env.load_state(saved)
        return totals

    @torch.inference_mode()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The executed chunk ``[1, H, d_f]`` (normalised) of the one observation in ``tensordict``."""
        batch = tensordict.batch_size[0] if tensordict.batch_dims else 1
        if batch != 1:
            raise ValueError(f"LookaheadPlanner: {batch} observations at once; it looks ahead in one env "
                             "(evaluate sequentially, envs=1)")
        candidates = sample_candidates(self.sampler, tensordict, self.n, self.noise_scale)  # [1, n, H, d_f]
        returns = self.returns(candidates[0])
        choice = int(returns.argmax())  # the first of equal ones: the policy's own chunk where none is better
        executed = candidates[0, :, : self.steps]  # [n, steps, d_f]
        decision = {"task": getattr(self.env, "task", ""), "returns": returns.tolist(), "choice": choice,
                    "spread": float(executed.std(0, unbiased=False).mean())}
        if self.critics:
            decision["scores"] = {}
            for name, critic in self.critics.items():
                values = critic.value(critic.read_observation(tensordict)[:, None], candidates)[0]  # [n, E]
                decision["scores"][name] = ensemble_score(values, self.reduction).tolist()
        self.decisions.append(decision)
        return candidates[:, choice]


def _rank_correlation(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rho of ``a`` and ``b`` (NaN where either is constant)."""
    from scipy.stats import spearmanr

    if len(set(a)) < 2 or len(set(b)) < 2:
        return math.nan
    return float(spearmanr(a, b).statistic)


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if not math.isnan(v)]
    return sum(values) / len(values) if values else None


def lookahead_summary(decisions: Sequence[dict]) -> dict:
    """Means over ``decisions`` (:attr:`LookaheadPlanner.decisions`), in the env's reward units per chunk:

    - ``changed``: the share where the oracle's choice is not candidate 0 (what ``N = 1`` runs);
    - ``gain``: the best candidate's return minus candidate 0's; ``candidate_range``: best minus worst;
    - ``action_spread``: the decisions' ``spread`` (the candidates' actions apart, in ``[-1, 1]`` units);
    - ``critics``: for each critic, ``gain``, the true return of its choice minus candidate 0's; ``hits``,
      the share where it chose the oracle's candidate (``1 / n`` by chance); ``rank_correlation``,
      Spearman's rho of its scores and the returns (over the decisions where neither is constant;
      ``rank_defined`` counts them).
    """
    out = {"decisions": len(decisions), "candidates": len(decisions[0]["returns"]) if decisions else 0}
    if not decisions:
        return out
    out |= {"changed": _mean([float(d["choice"] != 0) for d in decisions]),
            "gain": _mean([d["returns"][d["choice"]] - d["returns"][0] for d in decisions]),
            "candidate_range": _mean([max(d["returns"]) - min(d["returns"]) for d in decisions]),
            "action_spread": _mean([d["spread"] for d in decisions])}
    critics = {}
    for name in decisions[0].get("scores", {}):
        picks = [max(range(len(d["returns"])), key=d["scores"][name].__getitem__) for d in decisions]
        rho = [_rank_correlation(d["scores"][name], d["returns"]) for d in decisions]
        critics[name] = {"gain": _mean([d["returns"][k] - d["returns"][0] for d, k in zip(decisions, picks)]),
                         "hits": _mean([float(k == d["choice"]) for d, k in zip(decisions, picks)]),
                         "rank_correlation": _mean(rho), "rank_defined": sum(not math.isnan(r) for r in rho)}
    if critics:
        out["critics"] = critics
    return out


def lookahead_evaluation(policy, tasks: Sequence[str], episodes_per_task: int, out_dir: str | Path, *, n: int = 16,
                         noise_scale: float = 1.0, critics: Mapping[str, ChunkCritic] | None = None, seed: int = 0,
                         task_set_seed: int = EVAL_TASK_SET_SEED, max_steps: int | None = None,
                         progress: bool = True) -> dict:
    """Evaluate ``policy`` (an :class:`~aed_rl.modules.AEDPolicy` or ``ChunkPolicy`` from
    :func:`~aed_rl.trainers.load_policy`) with a :class:`LookaheadPlanner` of ``n`` candidates (``noise_scale``,
    ``critics``) over its own planner, on the episodes :func:`~aed_rl.collectors.evaluate` runs for ``seed``
    (one env, ``envs=1``).

    Writes the evaluation into ``out_dir`` (which must hold no earlier episodes: the decisions' statistics
    cover one uninterrupted run) and :data:`LOOKAHEAD_NAME` there: :func:`lookahead_summary` of all decisions
    and of each task's. Returns the evaluation's summary with ``"lookahead"`` added.
    """
    planner = LookaheadPlanner(policy.planner, n=n, steps=policy.execute_steps, env_actions=policy.env_actions,
                               critics=critics, noise_scale=noise_scale)
    policy.planner = planner

    def env_factory(task: str, **kwargs):
        planner.env = make_env(task, **kwargs)  # one env at a time in this process (workers=1, envs=1)
        return planner.env

    settings = {"planner": "lookahead", "n": n} | ({"noise_scale": noise_scale} if noise_scale != 1 else {})
    summary = evaluate(policy, list(tasks), episodes_per_task, out_dir=out_dir, seed=seed, task_set_seed=task_set_seed,
                       max_steps=max_steps, workers=1, envs=1, progress=progress, env_factory=env_factory,
                       env_kwargs={"image_size": policy.image_size}, policy_settings=settings)
    tasks_seen = list(dict.fromkeys(d["task"] for d in planner.decisions))
    stats = {**lookahead_summary(planner.decisions),
             "tasks": {t: lookahead_summary([d for d in planner.decisions if d["task"] == t]) for t in tasks_seen}}
    write_text_atomic(Path(out_dir) / LOOKAHEAD_NAME, json.dumps(stats, indent=1))
    return {**summary, "lookahead": stats}
