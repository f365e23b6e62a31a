"""Every TensorDict key aed_rl reads or writes, in one place.

The observation/action keys are TorchRL's VLA schema (``torchrl.data.vla``),
so datasets, envs and policies from TorchRL and from aed_rl agree. Everything
else AED-specific lives under a few sub-tensordicts:

- ``"history"``: what the policy has seen and done before time ``t``;
- ``"future"``: training targets after ``t`` (video, transition features);
- ``"aed"``: intermediate products of the Action Experience Dictionary;
- ``"flow"``: flow-matching inputs and predictions;
- ``"expert"``: the scripted expert's labels and who acted (interactive imitation);
- ``"critic"``: a chunk critic's values (fine-tuning from reward);
- ``"baseline"``: the flat inputs of TorchRL's ACT and diffusion baselines.

Shape symbols used across the package (documented once here):

- ``B``: batch; ``H_h``: history length in actions (32 in the paper);
- ``H``: predicted action chunk length (32); ``V``: history intervals / future
  frames (8); ``k = H_h / V`` actions per interval (4);
- ``d_f``: action degrees of freedom; ``d_s``: proprio state size;
- ``M``: max FAST tokens per interval (32); ``N``: dictionary entries;
- ``d_a`` / ``d_v``: action / video expert width; ``L``: memory queries;
- ``R``: visual patch tokens per frame, ``c_z`` their latent channels (the
  frozen video VAE's output; the video expert embeds them to ``d_v``);
  ``B_z, d_z``: frozen-feature tokens
  and their width (the MT targets).

Every module and loss takes its keys as arguments (or ``set_keys``); these
constants are only the defaults.
"""
from __future__ import annotations

from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

__all__ = [
    # TorchRL VLA schema
    "ACTION_KEY",
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "STATE_KEY",
    # dataset / env bookkeeping
    "TASK_ID_KEY",
    "EPISODE_ID_KEY",
    "STEP_KEY",
    "SUCCESS_KEY",
    "INSTRUCTION_EMBEDDING_KEY",
    "SIMULATOR_STATE_KEY",
    "CURRENT_LATENT_KEY",
    # history
    "HISTORY_ACTION_KEY",
    "HISTORY_ACTION_VALID_KEY",
    "HISTORY_IMAGE_KEY",
    "HISTORY_LATENT_KEY",
    # future targets
    "FUTURE_IMAGE_KEY",
    "FUTURE_LATENT_KEY",
    "TRANSITION_FEATURES_KEY",
    "FUTURE_IS_PAD_KEY",
    # AED intermediates
    "AGGREGATED_ACTION_KEY",
    "TOKEN_IDS_KEY",
    "TOKEN_MASK_KEY",
    "ACTION_EMBEDDING_KEY",
    "VISUAL_MEMORY_KEY",
    "CONDITIONED_EMBEDDING_KEY",
    # flow matching
    "NOISY_ACTION_KEY",
    "ACTION_TAU_KEY",
    "ACTION_VELOCITY_KEY",
    "NOISY_LATENT_KEY",
    "VIDEO_TAU_KEY",
    "VIDEO_VELOCITY_KEY",
    "ACTION_HIDDEN_KEY",
    # policy bookkeeping
    "PLAN_STEP_KEY",
    "FRAME_REQUEST_KEY",
    "FRAME_RENDERED_KEY",
    # interactive imitation (expert labels, the gate)
    "EXPERT_CHUNK_KEY",
    "EXPERT_CHUNK_VALID_KEY",
    "EXPERT_LABEL_STEPS_KEY",
    "EXPERT_LABEL_SECONDS_KEY",
    "DISAGREEMENT_KEY",
    "EXPERT_ACTED_KEY",
    "LEARNER_ACTION_KEY",
    # flat inputs of TorchRL's ACT / diffusion baselines
    "FLAT_OBSERVATION_KEY",
    "FLAT_ACTION_CHUNK_KEY",
    "CHUNK_VALUE_KEY",
    "CHUNK_DISCOUNT_KEY",
]

# -- dataset / env bookkeeping ------------------------------------------------
#: Integer task index ``[*B]`` (into the dataset manifest's task list).
TASK_ID_KEY = "task_id"
#: Integer episode index ``[*B]``.
EPISODE_ID_KEY = "episode_id"
#: Step index within the episode ``[*B]``.
STEP_KEY = "step"
#: Whether the task is solved at this step ``bool [*B]``.
SUCCESS_KEY = "success"
#: The env's reward for the action taken at this step, ``float [*B]`` (a dataset's row ``t``: TorchRL's
#: ``("next", "reward")`` of step ``t``; Meta-World's dense shaped reward).
REWARD_KEY = "reward"
#: Whether the action taken at this step solved the task: the success of the observation after it,
#: ``bool [*B]`` (TorchRL's ``("next", "success")``; an episode's last row, whose next observation is not
#: stored, keeps it).
NEXT_SUCCESS_KEY = ("next", SUCCESS_KEY)
#: Precomputed instruction embedding ``float [*B, T_c, d_c]`` (text tokens).
INSTRUCTION_EMBEDDING_KEY = ("observation", "instruction_embedding")
#: Frozen video latents of the current frame ``float [*B, R, c_z]`` (what the baselines see of the image).
CURRENT_LATENT_KEY = ("observation", "latent")

# -- history (inputs of the AED) ------------------------------------------------
#: Past executed actions, normalised ``float [*B, H_h, d_f]`` (oldest first).
HISTORY_ACTION_KEY = ("history", "action")
#: Which past actions exist ``bool [*B, H_h]`` (False before the episode start).
HISTORY_ACTION_VALID_KEY = ("history", "action_valid")
#: History frames at ``t - V*k, ..., t`` ``uint8 [*B, V+1, C, H_img, W_img]``.
HISTORY_IMAGE_KEY = ("history", "image")
#: Frozen video latents of the history frames ``float [*B, V+1, R, c_z]``
#: (index ``V`` is the current frame ``t``).
HISTORY_LATENT_KEY = ("history", "latent")

# -- future (training targets) --------------------------------------------------
#: Future frames at ``t + k, ..., t + V*k`` ``uint8 [*B, V, C, H_img, W_img]``.
FUTURE_IMAGE_KEY = ("future", "image")
#: Frozen video latents of the future frames ``float [*B, V, R, c_z]``.
FUTURE_LATENT_KEY = ("future", "latent")
#: Frozen target-encoder features of frames ``t, t+k, ..., t+V*k``
#: ``float [*B, V+1, B_z, d_z]`` (the MT loss's ``h``).
TRANSITION_FEATURES_KEY = ("future", "transition_features")

# -- future padding (added with the losses) -------------------------------------
#: Which future frames ``t + k, ..., t + V*k`` lie past the episode end
#: ``bool [*B, V]`` (True = padded). The flow-matching loss drops padded
#: frames from the video term; the MT loss samples intervals only among the
#: leading unpadded frames. Absent = no frame is padded.
FUTURE_IS_PAD_KEY = ("future", "is_pad")

# -- AED intermediates (paper Sec. 3.2) ----------------------------------------
#: Aggregated history endpoints (Eq. 2) ``float [*B, V, d_f]``;
#: ``[*B, V, k, d_f]`` intervals in the Tok->Agg ablation.
AGGREGATED_ACTION_KEY = ("aed", "aggregated_action")
#: FAST ids per interval ``long [*B, V, M]`` (PAD where masked out).
TOKEN_IDS_KEY = ("aed", "token_ids")
#: Which ids are real ``bool [*B, V, M]``.
TOKEN_MASK_KEY = ("aed", "token_mask")
#: Pooled dictionary embeddings with positions, ``f_star`` ``[*B, V, d_a]``.
ACTION_EMBEDDING_KEY = ("aed", "f_star")
#: Compressed visual memory ``[*B, L, d_a]``.
VISUAL_MEMORY_KEY = ("aed", "visual_memory")
#: Visually conditioned embeddings ``e_v`` ``[*B, V, d_a]`` (the prefix).
CONDITIONED_EMBEDDING_KEY = ("aed", "e_v")

# -- flow matching (x^tau = (1 - tau) x + tau eps; tau=0 data, tau=1 noise) --
#: Noisy action chunk ``x_a^tau`` ``[*B, H, d_f]``.
NOISY_ACTION_KEY = ("flow", "noisy_action")
#: Flow time of the action expert ``[*B]``.
ACTION_TAU_KEY = ("flow", "action_tau")
#: Predicted action velocity ``eps - x_a`` ``[*B, H, d_f]``.
ACTION_VELOCITY_KEY = ("flow", "action_velocity")
#: Noisy future latents ``x_v^tau`` ``[*B, V, R, c_z]``.
NOISY_LATENT_KEY = ("flow", "noisy_latent")
#: Flow time of the video expert ``[*B]``.
VIDEO_TAU_KEY = ("flow", "video_tau")
#: Predicted video velocity ``[*B, V, R, c_z]``.
VIDEO_VELOCITY_KEY = ("flow", "video_velocity")
#: Action expert's final hidden states of the action tokens ``[*B, H, d_a]``
#: (the MT loss's ``u``).
ACTION_HIDDEN_KEY = ("flow", "action_hidden")

# -- simulator access (collectors only; never stored in datasets) -------------
#: The simulator's full observation vector ``float [*B, d_sim]`` that the
#: scripted experts read (Meta-World's 39-D observation; dm_control's
#: concatenated proprio for its controllers).
SIMULATOR_STATE_KEY = ("observation", "simulator_state")

# -- policy bookkeeping (written by AEDPolicy and ChunkPolicy into rollouts) -------
#: Index of the executed action within the current chunk ``long [*B]``
#: (0 = the chunk was just (re)planned).
PLAN_STEP_KEY = ("aed", "plan_step")
#: The policy's request ``bool [*B]``: render the camera frames of the next step (``False``: the env may
#: skip them, the policy will not read them). Written into the action tensordict; absent: every frame.
FRAME_REQUEST_KEY = ("aed", "frame_request")
#: Whether the env rendered this step's ``IMAGE_KEY`` ``bool [*B]`` (False: the image is all zeros, not a
#: frame). Written by the project's envs, read by the policies; absent: every image is a real frame.
FRAME_RENDERED_KEY = ("observation", "frame_rendered")

# -- interactive imitation (written by the expert labeller and the gate; labelled datasets store the first
#    three) ----------------------------------------------------------------------------------------------
#: The scripted expert's next ``H`` actions from this observation's state, env units ``float [*B, H, d_f]``
#: (zeros where not valid). Written by :class:`~aed_rl.collectors.ExpertLabeller` every ``n`` steps.
EXPERT_CHUNK_KEY = ("expert", "chunk")
#: Which steps of ``EXPERT_CHUNK_KEY`` exist ``bool [*B, H]``: all False on an unlabelled step; the
#: leading ones only where the expert's episode ended (success or the step limit) within ``H`` steps.
EXPERT_CHUNK_VALID_KEY = ("expert", "chunk_valid")
#: Physics steps the labeller spent on this observation's label ``long [*B]`` (0 when unlabelled).
EXPERT_LABEL_STEPS_KEY = ("expert", "label_steps")
#: Wall time of that label ``float [*B]`` (seconds).
EXPERT_LABEL_SECONDS_KEY = ("expert", "label_seconds")
#: Whether the executed action came from the expert's chunk ``bool [*B]`` (:class:`~aed_rl.collectors.ExpertGate`).
EXPERT_ACTED_KEY = ("expert", "acted")
#: The learner's own action at this step, env units ``float [*B, d_f]``, executed or not.
LEARNER_ACTION_KEY = ("expert", "learner_action")
#: ``||a_learner - a_expert||_2`` at this step ``float [*B]``, against the expert chunk of the step's plan
#: (NaN where that chunk ended before this step).
DISAGREEMENT_KEY = ("expert", "disagreement")

# -- flat inputs of TorchRL's ACT / diffusion baselines (aed_rl.modules.FlatObservation) ---------
#: Current latents, state and instruction embedding, flattened and concatenated
#: ``float [*B, R c_z + d_s + T_c d_c]`` (TorchRL's ``ACTModel`` / ``DiffusionActor`` observation).
FLAT_OBSERVATION_KEY = ("baseline", "observation")
#: The normalised action chunk flattened ``float [*B, H d_f]`` (``DiffusionBCLoss``'s clean action).
FLAT_ACTION_CHUNK_KEY = ("baseline", "action_chunk")

# -- fine-tuning from reward ---------------------------------------------------------------------
#: A chunk critic's value of executing the chunk from this observation, per ensemble member
#: ``float [*B, E]`` (:class:`~aed_rl.modules.ChunkCritic`); for the chunk a best-of-N planner chose, the
#: value it was chosen by ``float [*B]``.
CHUNK_VALUE_KEY = ("critic", "chunk_value")
#: The bootstrap factor of a chunk transition ``float [*B]``: ``gamma^L`` for a chunk of ``L`` executed actions,
#: 0 where the episode terminated within it (:func:`~aed_rl.data.chunk_transitions.chunk_transitions`).
CHUNK_DISCOUNT_KEY = ("critic", "discount")
