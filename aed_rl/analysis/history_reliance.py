"""How much a checkpoint's action chunk leans on its action history, and on each other input, open loop.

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

:func:`input_reliance` asks the same of the state, the instruction and the
frames: a ratio near 1 for the state means the model ignores the proprio (in
Meta-World, the goal position that reach, push and pick-place need).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from aed_rl import keys as K
from aed_rl.analysis.checkpoint_windows import CheckpointWindows
from aed_rl.modules import FlowMatchingSampler

__all__ = ["HISTORIES", "INPUTS", "history_reliance", "input_reliance"]

#: Whose history each window is sampled with.
HISTORIES = ("own", "same_task", "other_task")
#: The other conditioning inputs :func:`input_reliance` swaps, one at a time.
INPUTS = ("state", "instruction", "frames")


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


def _swap_errors(windows: CheckpointWindows, rows: torch.Tensor, inputs: dict[str, list], *, steps: int, seed: int,
                 batch_size: int) -> dict[str, float]:
    """Mean chunk error with nothing swapped (``"own"``) and with each input's keys taken from another window
    of the same task (``"<input>/same_task"``) or of another task (``"<input>/other_task"``)."""
    model = windows.model
    sampler = FlowMatchingSampler(model, steps=steps)
    generator = torch.Generator().manual_seed(seed)
    errors: dict[str, list[torch.Tensor]] = {}
    for td in windows.windows(rows, batch_size):
        B = td.batch_size[0]
        noise = torch.randn(B, model.horizon, model.action_dim, generator=generator)
        tasks = td.get(K.TASK_ID_KEY).as_subclass(torch.Tensor).reshape(B)
        donors = {"same_task": _donors(tasks, True, generator), "other_task": _donors(tasks, False, generator)}
        errors.setdefault("own", []).append(_chunk_error(sampler.sample(td, noise=noise), td))
        for name, keys in inputs.items():
            for whose, donor in donors.items():
                swapped = td.clone(False)
                for key in keys:
                    swapped.set(key, td.get(key)[donor])
                errors.setdefault(f"{name}/{whose}", []).append(_chunk_error(sampler.sample(swapped, noise=noise), td))
    return {name: torch.cat(e).mean().item() for name, e in errors.items()}


def _ratio(value: float, own: float) -> float:
    return value / own if own > 0 else float("nan")


def history_reliance(windows: CheckpointWindows, rows: torch.Tensor, *, steps: int = 10, seed: int = 0,
                     batch_size: int = 64) -> dict:
    """Mean open-loop chunk error of ``rows``' windows with each history of :data:`HISTORIES`.

    Returns ``{"windows": n, "euler_steps": K, "mse": {history: float}, "ratio": {history: mse / own}}``;
    ratios near 1 mean the chunk hardly depends on the history.
    """
    found = _swap_errors(windows, rows, {"history": list(windows.model.history_keys)}, steps=steps, seed=seed,
                         batch_size=batch_size)
    mse = {"own": found["own"], "same_task": found["history/same_task"], "other_task": found["history/other_task"]}
    return {"windows": len(rows), "euler_steps": steps, "mse": mse,
            "ratio": {name: _ratio(value, mse["own"]) for name, value in mse.items()}}


def input_reliance(windows: CheckpointWindows, rows: torch.Tensor, *, inputs: tuple[str, ...] = INPUTS,
                   steps: int = 10, seed: int = 0, batch_size: int = 64) -> dict:
    """Mean open-loop chunk error of ``rows``' windows with one input at a time taken from another window.

    ``inputs`` name the model's conditioning inputs (:data:`INPUTS`): ``"state"`` (the proprio
    ``[B, d_s]``), ``"instruction"`` (its embedding ``[B, T_c, d_c]``) and ``"frames"`` (the current
    and past latents ``[B, V + 1, R, c_z]``, which also feed the visual memory). A model that reads
    an input has a ratio well above 1 for it; one that ignores it, a ratio near 1. Returns
    ``{"windows": n, "euler_steps": K, "own": mse, "mse": {input: {"same_task": float, "other_task": float}},
    "ratio": {input: {...: mse / own}}}``.
    """
    k = windows.model.keys
    known = {"state": [k.state], "instruction": [k.instruction_embedding], "frames": [k.history_latent]}
    unknown = [name for name in inputs if name not in known]
    if unknown:
        raise ValueError(f"input_reliance: unknown inputs {unknown}; expected some of {INPUTS}")
    found = _swap_errors(windows, rows, {name: known[name] for name in inputs}, steps=steps, seed=seed,
                         batch_size=batch_size)
    own = found["own"]
    mse = {name: {whose: found[f"{name}/{whose}"] for whose in ("same_task", "other_task")} for name in inputs}
    return {"windows": len(rows), "euler_steps": steps, "own": own, "mse": mse,
            "ratio": {name: {whose: _ratio(v, own) for whose, v in row.items()} for name, row in mse.items()}}
