"""TensorDictModules of the AED world action model and of its baselines (flow matching, ACT, diffusion)."""
from aed_rl.modules.act_policy import ACTPlanner, make_act_actor
from aed_rl.modules.action_tokenizer import ActionTokenizerModule
from aed_rl.modules.aggregation import AggregationMode, HistoryActionAggregator, aggregate_history, split_intervals
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.pretrained_fast_tokenizer import PretrainedFASTTokenizer, action_tokenizer_from_state, load_action_tokenizer
from aed_rl.modules._init import reinitialize
from aed_rl.modules.attention import Attention, FeedForward, QueryBlock
from aed_rl.modules.best_of_n import BestOfNPlanner, selection_statistics
from aed_rl.modules.noise_actor import NoisePlanner, noise_actor, noise_qvalue
from aed_rl.modules.chunk_critic import ChunkCritic, ObservationValue
from aed_rl.modules.chunk_policy import ChunkPlanner, ChunkPolicy
from aed_rl.modules.diffusion_policy import ChunkDenoiser, DiffusionPlanner, make_diffusion_actor
from aed_rl.modules.dictionary import ActionExperienceDictionary
from aed_rl.modules.dictionary_encoder import DictionaryEncoder
from aed_rl.modules.instruction import (
    HashingInstructionEncoder,
    InstructionEncoder,
    SentenceTransformerInstructionEncoder,
)
from aed_rl.modules.experts import KVCache, MixtureOfTransformers, Stream, joint_mask
from aed_rl.modules.flat_observation import FlatObservation
from aed_rl.modules.flow_matching_policy import ActionTransformer, FlowMatchingActionModel
from aed_rl.modules.mlp_action_encoder import MLPActionEncoder
from aed_rl.modules.policy import AEDPolicy
from aed_rl.modules.sampler import FlowMatchingSampler, shift_tau, tau_grid
from aed_rl.modules.target_encoder import ConvTargetEncoder, FrozenImageEncoder, VAETargetEncoder
from aed_rl.modules.transition import TransitionPredictor
from aed_rl.modules.video_vae import ConvVideoVAE
from aed_rl.modules.visual_memory import VisualMemoryCompressor
from aed_rl.modules.world_action_model import AEDWorldActionModel, InferenceCache, ModelKeys

__all__ = [
    "ACTPlanner",
    "BestOfNPlanner",
    "selection_statistics",
    "NoisePlanner",
    "noise_actor",
    "noise_qvalue",
    "ChunkCritic",
    "ObservationValue",
    "ActionTransformer",
    "ChunkDenoiser",
    "ChunkPlanner",
    "ChunkPolicy",
    "DiffusionPlanner",
    "FlatObservation",
    "FlowMatchingActionModel",
    "make_act_actor",
    "make_diffusion_actor",
    "AggregationMode",
    "HistoryActionAggregator",
    "aggregate_history",
    "split_intervals",
    "FASTActionTokenizer",
    "PretrainedFASTTokenizer",
    "action_tokenizer_from_state",
    "load_action_tokenizer",
    "ActionTokenizerModule",
    "AEDPolicy",
    "ActionExperienceDictionary",
    "ConvTargetEncoder",
    "ConvVideoVAE",
    "FrozenImageEncoder",
    "HashingInstructionEncoder",
    "InstructionEncoder",
    "SentenceTransformerInstructionEncoder",
    "VAETargetEncoder",
    "AEDWorldActionModel",
    "Attention",
    "DictionaryEncoder",
    "FeedForward",
    "FlowMatchingSampler",
    "InferenceCache",
    "KVCache",
    "MLPActionEncoder",
    "MixtureOfTransformers",
    "ModelKeys",
    "QueryBlock",
    "Stream",
    "TransitionPredictor",
    "VisualMemoryCompressor",
    "joint_mask",
    "reinitialize",
    # HFVisionEncoder lives in aed_rl.modules.hf_vision (needs the [hf] extra).
    "shift_tau",
    "tau_grid",
]
