"""TensorDictModules of the AED world action model."""
from aed_rl.modules.action_tokenizer import ActionTokenizerModule
from aed_rl.modules.aggregation import AggregationMode, HistoryActionAggregator, aggregate_history, split_intervals
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.attention import Attention, FeedForward, QueryBlock
from aed_rl.modules.dictionary import ActionExperienceDictionary
from aed_rl.modules.dictionary_encoder import DictionaryEncoder
from aed_rl.modules.instruction import (
    HashingInstructionEncoder,
    InstructionEncoder,
    SentenceTransformerInstructionEncoder,
)
from aed_rl.modules.experts import KVCache, MixtureOfTransformers, Stream, joint_mask
from aed_rl.modules.mlp_action_encoder import MLPActionEncoder
from aed_rl.modules.policy import AEDPolicy
from aed_rl.modules.sampler import FlowMatchingSampler, shift_tau, tau_grid
from aed_rl.modules.target_encoder import ConvTargetEncoder, FrozenImageEncoder, VAETargetEncoder
from aed_rl.modules.transition import TransitionPredictor
from aed_rl.modules.video_vae import ConvVideoVAE
from aed_rl.modules.visual_memory import VisualMemoryCompressor
from aed_rl.modules.world_action_model import AEDWorldActionModel, InferenceCache, ModelKeys

__all__ = [
    "AggregationMode",
    "HistoryActionAggregator",
    "aggregate_history",
    "split_intervals",
    "FASTActionTokenizer",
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
    # HFVisionEncoder lives in aed_rl.modules.hf_vision (needs the [hf] extra).
    "shift_tau",
    "tau_grid",
]
