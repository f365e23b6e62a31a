"""TensorDictModules of the AED world action model."""
from aed_rl.modules.aggregation import AggregationMode, HistoryActionAggregator, aggregate_history, split_intervals
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.action_tokenizer import ActionTokenizerModule

__all__ = [
    "AggregationMode",
    "HistoryActionAggregator",
    "aggregate_history",
    "split_intervals",
    "FASTActionTokenizer",
    "ActionTokenizerModule",
]
