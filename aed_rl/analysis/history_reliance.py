"""How much a checkpoint's action chunk leans on its action history, open loop.

The chunk is sampled (K Euler steps, fixed noise) for demonstration windows
three times: with the window's own history ids, with another window's of the
same task, and with another task's; everything else (frames, state,
instruction) stays the window's own. The error is the per-step MSE against
the demonstrated chunk ``[B, H, d_f]`` (normalised actions, padding left
out). A history-free model (``prefix="none"``) gives the same error in all
three. A model whose error is much lower with its own history than with
another's, yet does worse in closed loop, shows the copycat signature of
imitation from action history: on demonstrations the past actions predict the
next ones, and in closed loop the history is the policy's own.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from aed_rl import keys as K
from aed_rl.analysis.checkpoint_windows import CheckpointWindows
from aed_rl.modules import FlowMatchingSampler

__all__ = ["HISTORIES", "history_reliance"]

#: Whose history each window is sampled with.
HISTORIES = ("own", "same_task", "other_task")


def _chunk_error(prediction: torch.Tensor, td: TensorDictBase) -> torch.Tensor:
    """``[B]`` mean over the unpadded steps of the per-step MSE."""
    per_step = ((prediction - td.get(K.ACTION_CHUNK_KEY)) ** 2).mean(-1)
    valid = ~td.get(K.ACTION_IS_PAD_KEY).reshape(per_step.shape)
    return (per_step * valid).sum(-1) / valid.sum(-1).clamp(min=1)


def _donors(tasks: torch.Tensor, same: bool, generator: torch.Generator) -> torch.Tensor:
    """``long [B]``: for each window, another window of the same task (``same``) or of another one;
    itself when the batch has none."""
    donors = torch.arange(len(tasks))
    for i in range(len(tasks)):
        candidates = ((tasks == tasks[i]) == same).nonzero().squeeze(-1)
        candidates = candidates[candidates != i]
        if len(candidates):
            donors[i] = candidates[torch.randint(len(candidates), (1,), generator=generator)]
    return donors


def history_reliance(windows: CheckpointWindows, rows: torch.Tensor, *, steps: int = 10, seed: int = 0,
                     batch_size: int = 64) -> dict:
    """Mean open-loop chunk error of ``rows``' windows with each history of :data:`HISTORIES`.

    Returns ``{"windows": n, "euler_steps": K, "mse": {history: float}, "ratio": {history: mse / own}}``;
    ratios near 1 mean the chunk hardly depends on the history.
    """
    model = windows.model
    sampler = FlowMatchingSampler(model, steps=steps)
    generator = torch.Generator().manual_seed(seed)
    errors: dict[str, list[torch.Tensor]] = {name: [] for name in HISTORIES}
    for td in windows.windows(rows, batch_size):
        B = td.batch_size[0]
        noise = torch.randn(B, model.horizon, model.action_dim, generator=generator)
        tasks = td.get(K.TASK_ID_KEY).as_subclass(torch.Tensor).reshape(B)
        donors = {"own": torch.arange(B), "same_task": _donors(tasks, True, generator),
                  "other_task": _donors(tasks, False, generator)}
        for name, donor in donors.items():
            swapped = td.clone(False)
            for key in model.history_keys:
                swapped.set(key, td.get(key)[donor])
            errors[name].append(_chunk_error(sampler.sample(swapped, noise=noise), td))
    mse = {name: torch.cat(e).mean().item() for name, e in errors.items()}
    return {"windows": len(rows), "euler_steps": steps, "mse": mse,
            "ratio": {name: value / mse["own"] if mse["own"] > 0 else float("nan") for name, value in mse.items()}}
