"""Skill labels of Meta-World demonstration steps, from the stored state and action alone.

The cross-task similarity analysis (paper App. F.1) compares action content
embeddings of the *same* skill across tasks with those of *different* skills.
The paper's labels come from annotated LIBERO phases; here they come from the
phases of Meta-World's scripted experts, which all follow one pattern: move
the hand to the object (above it, then down to it), optionally close the
gripper on it, then move in a straight line to where the task ends. Only
what a dataset stores is read (``DatasetWriter``'s raw per-step values):

- hand position ``p_t = state[0:3]`` and gripper opening ``g_t = state[3]``
  (Meta-World's ``gripper_distance_apart``: 1 open, lower when closed);
- the commanded hand motion ``d_t = action[0:3]`` and gripper command
  ``c_t = action[3]`` (positive closes);
- the executed hand motion ``m_t = p_{t+1} - p_t`` (the last step repeats the one before);
- the task's *family* (:func:`skill_family`, from the task name).

**The rule** (one episode of ``T`` steps; thresholds of :class:`SkillThresholds`).
A step *heads for* a point ``q`` when the hand is within ``near`` of ``q``, or
its command (``|d_t| >= min_command``) or its executed motion
(``|m_t| >= min_motion``) points at ``q`` within ``cos >= min_cosine`` (the
command turns at once but is clipped and may push into a surface; the hand
follows late but truly). The *final approach* to ``q`` within ``[lo, hi)``
starts at the earliest ``s >= lo`` such that every step of ``[s, hi)`` heads
for ``q``. A *turn* is a step whose command starts a motion (the previous one
was below ``min_command``) or changes direction by more than ``acos(turn_cosine)``.

- ``reach`` family: every step is ``reach``.
- ``push`` / ``pull`` families: ``reach`` before the final approach to the
  last hand position ``p_{T-1}``, ``push`` (``pull``) from it on.
- ``pick`` family (grasp and carry):

  * ``close``: the first step whose command rises by at least ``command_step``
    (the grasp command); without one, every step is ``reach``;
  * ``open``: the first later step whose command falls by ``command_step``
    (the release command), else ``T``;
  * ``carry``: the first turn in ``[close, open)`` (else ``open``), but not
    before ``closed``, the first step at which the fingers have closed by
    ``closed_drop`` since ``close`` or are closed anyway
    (``g_t <= g_close - closed_drop`` or ``g_t <= closed_opening``; else ``open``);
  * ``reach`` on ``[0, close)``, ``grasp`` on ``[close, carry)``,
    ``transport`` on ``[carry, open)``, ``release`` on ``[open, T)``.

Checked on one scripted episode of each MT10 task against the experts' own
phase logic (``metaworld.policies``): every switch falls on the step where the
expert starts its last move — push-v3 39, button-press-topdown 48,
drawer-close 49, window-close 58 (push); door-open 28, drawer-open 64,
window-open 61 (pull); pick-place grasp 24 / transport 32 and
peg-insert-side 30 / 57 (two-leg carry); reach-v3 all reach; also box-close
(fingers half closed from the start) 27 / 75. None of these experts opens the
gripper again, so ``release`` only appears in other data. "Open" tasks
count as pull and "close" tasks as push, also the sliding windows.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from aed_rl.data import DemonstrationDataset
from aed_rl.keys import ACTION_KEY, STATE_KEY

__all__ = ["SKILLS", "SKILL_FAMILIES", "SkillThresholds", "skill_family", "label_episode", "label_dataset",
           "majority_label", "history_skill_labels"]

#: Skill names; a label is an index into this tuple.
SKILLS = ("reach", "grasp", "transport", "release", "push", "pull")
#: Task families and the skills each can produce.
SKILL_FAMILIES = {
    "reach": ("reach",),
    "pick": ("reach", "grasp", "transport", "release"),
    "push": ("reach", "push"),
    "pull": ("reach", "pull"),
}
#: Name fragments -> family, tried in this order (first match wins).
_FAMILY_KEYWORDS = (
    ("reach", ("reach",)),
    ("pick", ("pick", "place", "basketball", "assembly", "disassemble", "hammer", "peg-insert", "peg-unplug",
              "stick", "box-close")),
    ("pull", ("open", "pull", "unlock")),
    ("push", ("push", "press", "close", "slide", "sweep", "soccer", "lock", "dial-turn", "hand-insert",
              "coffee-button")),
)


@dataclass(frozen=True)
class SkillThresholds:
    """Thresholds of the labelling rule (Meta-World units: metres, commands in [-1, 1]).

    Attributes:
        near: a hand within this distance of the target point counts as there.
        min_command: the least commanded motion ``|d_t|`` that counts as moving.
        min_motion: the least executed hand motion ``|m_t|`` (metres per step) that counts as moving.
        min_cosine: the least cosine between a motion and the direction to the target.
        turn_cosine: consecutive commands with a lower cosine make a turn.
        command_step: the least rise (fall) of the gripper command that is a grasp (release).
        closed_drop: how much the opening must fall after the grasp command before carrying ...
        closed_opening: ... unless it is this low already (fingers closed before the grasp command).
    """

    near: float = 0.01
    min_command: float = 0.1
    min_motion: float = 1e-3
    min_cosine: float = 0.7
    turn_cosine: float = 0.5
    command_step: float = 0.3
    closed_drop: float = 0.1
    closed_opening: float = 0.6


def skill_family(task: str, families: Mapping[str, str] | None = None) -> str:
    """The family (``reach``/``pick``/``push``/``pull``) of ``task``: ``families[task]``, else by name.

    Examples:
        >>> skill_family("pick-place-v3"), skill_family("drawer-open-v3"), skill_family("window-close-v3")
        ('pick', 'pull', 'push')
        >>> skill_family("task-0", {"task-0": "push"})
        'push'
    """
    if families and task in families:
        family = families[task]
        if family not in SKILL_FAMILIES:
            raise ValueError(f"skill family of {task!r} is {family!r}; expected one of {sorted(SKILL_FAMILIES)}")
        return family
    for family, words in _FAMILY_KEYWORDS:
        if any(word in task for word in words):
            return family
    raise ValueError(f"no skill family for task {task!r}: not a Meta-World task name; give one of "
                     f"{sorted(SKILL_FAMILIES)} for it (e.g. --skill-families {task}=push)")


def _final_approach(hand: torch.Tensor, motions: tuple[torch.Tensor, torch.Tensor], target: torch.Tensor,
                    lo: int, hi: int, th: SkillThresholds) -> int:
    """Start of the final approach to ``target`` in ``[lo, hi)``: the earliest ``s`` whose steps all head for it."""
    to_target = target - hand[lo:hi]
    distance = to_target.norm(dim=-1)
    ok = distance < th.near
    for motion, least in zip(motions, (th.min_command, th.min_motion)):
        speed = motion[lo:hi].norm(dim=-1)
        cosine = (motion[lo:hi] * to_target).sum(-1) / (speed * distance).clamp_min(1e-12)
        ok |= (speed >= least) & (cosine >= th.min_cosine)
    failing = (~ok).nonzero()
    return lo if failing.numel() == 0 else lo + int(failing[-1]) + 1


def _first_turn(command: torch.Tensor, lo: int, hi: int, th: SkillThresholds) -> int:
    """First ``s`` in ``[lo, hi)`` whose command starts a motion or turns sharply (``hi`` when none)."""
    for s in range(max(lo, 1), hi):
        before, now = command[s - 1], command[s]
        if now.norm() < th.min_command:
            continue
        if before.norm() < th.min_command or torch.dot(before, now) < th.turn_cosine * before.norm() * now.norm():
            return s
    return hi


def label_episode(states: torch.Tensor, actions: torch.Tensor, family: str,
                  thresholds: SkillThresholds = SkillThresholds()) -> torch.Tensor:
    """Per-step skill labels of one episode (the rule of the module docstring).

    Args:
        states: raw proprio ``[T, d_s]`` with hand xyz at ``[0:3]`` and the gripper opening at ``[3]``.
        actions: raw actions ``[T, 4]`` (hand motion xyz, gripper command).
        family: one of :data:`SKILL_FAMILIES`.
        thresholds: the rule's :class:`SkillThresholds`.

    Returns:
        ``long [T]`` indices into :data:`SKILLS`.

    Examples:
        >>> import torch
        >>> hand = torch.tensor([[0.0, 0, 0.2], [0, 0, 0.1], [0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
        >>> states = torch.cat([hand, torch.ones(6, 1)], -1)  # down to the object, then along x
        >>> [SKILLS[i] for i in label_episode(states, torch.zeros(6, 4), "push")]
        ['reach', 'reach', 'push', 'push', 'push', 'push']
    """
    if family not in SKILL_FAMILIES:
        raise ValueError(f"label_episode: family={family!r}; expected one of {sorted(SKILL_FAMILIES)}")
    if states.ndim != 2 or states.shape[-1] < 4 or actions.ndim != 2 or actions.shape[-1] != 4 \
            or states.shape[0] != actions.shape[0] or states.shape[0] < 1:
        raise ValueError(f"label_episode: expected states [T, d_s >= 4] (hand xyz, gripper opening) and "
                         f"actions [T, 4] (xyz, gripper) with T >= 1, got {list(states.shape)} and "
                         f"{list(actions.shape)}")
    states, actions = states.double(), actions.double()
    T, th = states.shape[0], thresholds
    hand, opening, command, grip = states[:, :3], states[:, 3], actions[:, :3], actions[:, 3]
    motion = torch.cat([hand[1:] - hand[:-1], hand[-1:] - hand[-2:-1]]) if T > 1 else torch.zeros_like(hand)
    labels = torch.full((T,), SKILLS.index("reach"), dtype=torch.long)
    if family in ("push", "pull"):
        labels[_final_approach(hand, (command, motion), hand[-1], 0, T, th):] = SKILLS.index(family)
    elif family == "pick":
        change = grip[1:] - grip[:-1]
        rises = (change >= th.command_step).nonzero()
        if rises.numel():
            close = int(rises[0]) + 1
            falls = (change[close:] <= -th.command_step).nonzero()
            release = close + int(falls[0]) + 1 if falls.numel() else T
            fingers = opening[close:release]
            closed = ((fingers <= opening[close] - th.closed_drop) | (fingers <= th.closed_opening)).nonzero()
            closed = close + int(closed[0]) if closed.numel() else release
            carry = max(_first_turn(command, close, release, th), closed)
            labels[close:carry] = SKILLS.index("grasp")
            labels[carry:release] = SKILLS.index("transport")
            labels[release:] = SKILLS.index("release")
    return labels


def majority_label(labels: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Most frequent label over the last dim (ties: the latest step's label among the tied); -1 where none is valid.

    Args:
        labels: ``long [..., n]``. valid: ``bool [..., n]`` (default all valid).

    Examples:
        >>> import torch
        >>> majority_label(torch.tensor([[0, 4, 4, 0], [1, 1, 2, 2], [3, 3, 3, 3]]),
        ...                torch.tensor([[True] * 4, [True] * 4, [False] * 4]))
        tensor([ 0,  2, -1])
    """
    valid = torch.ones_like(labels, dtype=torch.bool) if valid is None else valid & (labels >= 0)
    labels = labels.masked_fill(~valid, 0)
    counts = torch.zeros(*labels.shape[:-1], len(SKILLS), dtype=torch.long)
    counts.scatter_add_(-1, labels, valid.long())
    # break ties towards the latest valid step: add its position as a fraction below one count
    n = labels.shape[-1]
    last = torch.full_like(counts, -1).scatter_reduce_(
        -1, labels, torch.where(valid, torch.arange(n).expand_as(labels), -1), reduce="amax")
    score = counts.double() + (last.double() + 1) / (n + 1)
    return torch.where(valid.any(-1), score.argmax(-1), -1)


def label_dataset(dataset: DemonstrationDataset, families: Mapping[str, str] | None = None,
                  thresholds: SkillThresholds = SkillThresholds()) -> torch.Tensor:
    """:func:`label_episode` of every episode of ``dataset`` (raw stored state and action): ``long [N]``.

    Raises:
        ValueError: a task without a family (see :func:`skill_family`), or not Meta-World-shaped steps.
    """
    states = dataset.steps.get(STATE_KEY)
    actions = dataset.steps.get(ACTION_KEY)
    tasks = dataset.manifest.tasks
    labels = torch.empty(len(dataset), dtype=torch.long)
    for episode in dataset.manifest.episodes:
        rows = slice(episode["start"], episode["start"] + episode["length"])
        family = skill_family(tasks[episode["task_id"]], families)
        labels[rows] = label_episode(states[rows], actions[rows], family, thresholds)
    return labels


def history_skill_labels(step_labels: torch.Tensor, rows: torch.Tensor, episode_start: torch.Tensor, history: int,
                         intervals: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Skill labels of the history of the windows at ``rows``: per interval and per window.

    The window at row ``t`` aggregated the actions of rows ``t - H_h .. t - 1`` into ``V`` intervals of
    ``k = H_h / V``; an interval's label is the majority of its ``k`` steps' labels, a window's the majority
    of all its history steps'. Steps before the episode start do not vote (-1 where none does).

    Args:
        step_labels: ``long [N]`` per dataset row. rows: ``long [n]`` the windows.
        episode_start: ``long [n]`` first row of each window's episode. history: ``H_h``. intervals: ``V``.

    Returns:
        ``(interval_labels long [n, V], window_labels long [n])``.

    Examples:
        >>> import torch
        >>> steps = torch.tensor([0, 0, 0, 4, 4, 4, 4, 4])
        >>> history_skill_labels(steps, torch.tensor([5, 2]), torch.tensor([0, 0]), history=4, intervals=2)
        (tensor([[ 0,  4],
                [-1,  0]]), tensor([4, 0]))
    """
    if history % intervals:
        raise ValueError(f"history_skill_labels: history={history} is not a multiple of intervals={intervals}")
    past = rows[:, None] + torch.arange(-history, 0)
    valid = past >= episode_start[:, None]
    labels = step_labels[past.clamp_min(0)]
    k = history // intervals
    per_interval = majority_label(labels.view(-1, intervals, k), valid.view(-1, intervals, k))
    return per_interval, majority_label(labels, valid)
