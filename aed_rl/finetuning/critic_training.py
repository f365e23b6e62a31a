"""The chunk critic of fine-tuning from reward (``method="critic"``): sized to the run's observation layout,
trained with IQL's TD losses (:class:`~aed_rl.objectives.ChunkCriticLoss`) on chunk transitions, saved and
loaded as a weights-only checkpoint.

The critic reads the observation as the run's frozen stages cache it (the VAE latents of the current frame,
the normalised state, the instruction embedding) and the ``n`` actions a chunk executes. A critic saved
under another layout (another VAE, state, instruction encoder, action size, ``n``, width or ensemble) is
refused by :func:`load_critic`, naming what differs.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import ReplayBuffer
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from aed_rl.data import DemonstrationDataset
from aed_rl.finetuning.config import CriticConfig
from aed_rl.modules import ChunkCritic, ObservationValue
from aed_rl.objectives import ChunkCriticLoss
from aed_rl.trainers import PreparedStages, get_rng_state, load_checkpoint, save_checkpoint, set_rng_state

__all__ = ["CRITIC_NAME", "CriticMismatch", "acting_critic", "critic_layout", "critic_loss", "load_critic",
           "train_critic"]

#: A round's critic checkpoint (its ``model``: the loss module's state, critic, target critic and value).
CRITIC_NAME = "critic.pt"
#: Steps the reported training metrics average over (the last ones of the round).
METRIC_WINDOW = 100


class CriticMismatch(ValueError):
    """A critic checkpoint of another observation layout than the run's."""


def critic_layout(prepared: PreparedStages, demos: DemonstrationDataset, chunk_steps: int,
                  cfg: CriticConfig) -> dict[str, int]:
    """:class:`~aed_rl.modules.ChunkCritic`'s sizes for a run's stages (``prepared``, of ``demos``) executing
    ``chunk_steps`` actions per chunk."""
    _, tokens, channels = prepared.latents.shape
    _, text_tokens, text_dim = prepared.instructions.shape
    return dict(latent_tokens=tokens, latent_channels=channels, state_dim=demos.manifest.state_dim,
                text_tokens=text_tokens, text_dim=text_dim, action_dim=demos.manifest.action_dim,
                chunk_steps=chunk_steps, hidden=cfg.hidden, ensemble=cfg.ensemble)


def critic_loss(layout: dict[str, int], expectile: float, seed: int | None = None) -> ChunkCriticLoss:
    """A fresh critic, value and their loss for ``layout``, initialised from ``seed`` (the caller's torch RNG
    left as it was; ``None``: from the caller's RNG); the trained critic is ``loss.critic``."""
    with torch.random.fork_rng(devices=[], enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed)
        critic = ChunkCritic(**layout)
        return ChunkCriticLoss(critic, ObservationValue(critic.observation_dim, hidden=layout["hidden"]),
                               expectile=expectile)


def load_critic(path: str | Path, layout: dict[str, int] | None) -> dict:
    """The critic checkpoint at ``path`` (``weights_only``), checked against the run's ``layout`` (``None``:
    whatever layout it was saved with).

    Raises:
        CheckpointError: not a checkpoint (corrupted, truncated, foreign).
        CriticMismatch: saved for another observation layout, or not a critic's.
    """
    state = load_checkpoint(path)
    saved = state.get("layout")
    if not isinstance(saved, dict):
        raise CriticMismatch(f"{path}: not a chunk critic's checkpoint (no 'layout')")
    layout = saved if layout is None else layout
    differ = sorted(k for k in set(saved) | set(layout) if saved.get(k) != layout.get(k))
    if differ:
        raise CriticMismatch(f"{path}: a critic of another observation layout: "
                             + ", ".join(f"{k} {saved.get(k)} (this run: {layout.get(k)})" for k in differ))
    return state


def acting_critic(path: str | Path, layout: dict[str, int] | None = None) -> ChunkCritic:
    """The critic saved at ``path``, in eval mode, as best of N acts with it (:func:`load_critic`'s checks)."""
    state = load_critic(path, layout)
    loss = critic_loss(state["layout"], expectile=0.5)  # the expectile shapes training only
    loss.load_state_dict(state["model"])
    return loss.critic.eval()


def train_critic(loss: ChunkCriticLoss, buffer: ReplayBuffer, path: Path, *, layout: dict[str, int],
                 cfg: CriticConfig, seed: int, start: Path | None = None, progress: bool = False,
                 desc: str = "critic") -> dict:
    """``cfg.steps`` AdamW steps of ``loss`` on ``buffer``'s batches, the target critic soft-updated after each
    (TorchRL's ``SoftUpdate``), checkpointed to ``path`` every ``cfg.checkpoint_every`` steps and at the end.

    A checkpoint at ``path`` is resumed (weights, optimiser, step, RNG: the same next batches and losses);
    else the weights start from ``start``'s (the previous round's critic), or fresh, and the batches are
    drawn from ``seed``. The caller's torch RNG is left as it was.

    Returns:
        the means over the last :data:`METRIC_WINDOW` steps of ``loss_value``, ``loss_q``, ``q_mean``,
        ``value_mean``, ``td_error``, and ``q_min`` / ``q_max``, the extremes of the batches' values there.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _train(loss, buffer, path, layout, cfg, start, progress, desc)


def _train(loss: ChunkCriticLoss, buffer: ReplayBuffer, path: Path, layout: dict[str, int], cfg: CriticConfig,
           start: Path | None, progress: bool, desc: str) -> dict:
    optimizer = torch.optim.AdamW(loss.parameters(), lr=cfg.lr)
    updater = SoftUpdate(loss, tau=cfg.tau)
    step, history = 0, []
    if path.exists():
        state = load_critic(path, layout)
        loss.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        set_rng_state(state["rng"])
        step, history = state["step"], [dict(h) for h in state["history"]]
    elif start is not None:
        loss.load_state_dict(load_critic(start, layout)["model"])
    bar = tqdm(total=cfg.steps, initial=step, desc=desc, unit="step", disable=not progress, leave=False)
    while step < cfg.steps:
        out = loss(buffer.sample())
        optimizer.zero_grad()
        (out["loss_value"] + out["loss_q"]).backward()
        optimizer.step()
        updater.step()
        step += 1
        history = [*history, {k: float(v.detach()) for k, v in out.items()}][-METRIC_WINDOW:]
        if step == cfg.steps or (cfg.checkpoint_every and step % cfg.checkpoint_every == 0):
            save_checkpoint(path, step=step, model=loss.state_dict(), layout=layout, optimizer=optimizer.state_dict(),
                            rng=get_rng_state(), history=history)
        bar.update()
    bar.close()
    metrics = {k: sum(h[k] for h in history) / len(history) for k in history[0] if k not in ("q_min", "q_max")}
    return {**metrics, "q_min": min(h["q_min"] for h in history), "q_max": max(h["q_max"] for h in history),
            "steps": step}
