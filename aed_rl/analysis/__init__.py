"""Analyses of trained models and evaluations: success statistics and the paper's AED analyses.

- :mod:`~aed_rl.analysis.retrieval`: retrieval frequency of dictionary entries (App. F.2);
- :mod:`~aed_rl.analysis.similarity` with :mod:`~aed_rl.analysis.skills`: cross-task similarity of
  action embeddings, same vs different skill (App. F.1);
- :mod:`~aed_rl.analysis.window_sampling`: exact MT window distributions (App. H.3);
- :mod:`~aed_rl.analysis.composition`: direct vs composed transition predictions (App. G.1, Theorem 1);
- :mod:`~aed_rl.analysis.end_states`: where a policy's Meta-World episodes end, against the goal;
- :mod:`~aed_rl.analysis.lookahead_selection`: what best of N can gain among the policy's own chunks,
  the simulator as the judge, and how a critic ranks the same candidates;
- :mod:`~aed_rl.analysis.checkpoint_windows`: a checkpoint with its training windows;
- :mod:`~aed_rl.analysis.report`: all of them as ``aed-rl analyze``;
- :mod:`~aed_rl.analysis.significance`: two evaluations compared, episode by episode where they
  ran the same episodes (``aed-rl compare``);
- :mod:`~aed_rl.analysis.bootstrap`: two variants' difference with an interval over their training
  seeds and the episodes.
"""
from aed_rl.collectors.success import TaskResult, summarize, wilson_interval, write_results  # re-exported
from aed_rl.analysis.composition import CompositionErrors, composition_analysis, composition_errors
from aed_rl.analysis.end_states import EndState, end_state_table, end_states, plot_end_states
from aed_rl.analysis.retrieval import RetrievalFrequency, group_coverage, plot_retrieval_heatmap, retrieval_frequency
from aed_rl.analysis.similarity import SkillSimilarity, cross_task_similarity, plot_skill_similarity, skill_similarity
from aed_rl.analysis.skills import SKILLS, label_dataset, label_episode, skill_family
from aed_rl.analysis.window_sampling import plot_window_sampling, start_span_marginal, window_sampling_table

#: Names imported on first use, so that importing the package stays light: those that need the trainers
#: (checkpoint loading) or scipy.stats.
_LAZY = {"CheckpointWindows": "checkpoint_windows", "load_checkpoint_windows": "checkpoint_windows",
         "history_reliance": "history_reliance", "input_reliance": "history_reliance", "run_analyses": "report",
         "compare_evaluations": "significance", "compare_runs": "significance", "mcnemar_exact_p": "significance",
         "two_proportion_z_test": "significance", "seed_bootstrap": "bootstrap",
         "SeedBootstrap": "bootstrap", "seed_pairs": "seed_pairs", "SeedPairs": "seed_pairs"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"aed_rl.analysis.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'aed_rl.analysis' has no attribute {name!r}")


__all__ = [
    "CheckpointWindows", "load_checkpoint_windows",
    "CompositionErrors", "composition_analysis", "composition_errors",
    "EndState", "end_state_table", "end_states", "plot_end_states",
    "RetrievalFrequency", "group_coverage", "plot_retrieval_heatmap", "retrieval_frequency",
    "SkillSimilarity", "cross_task_similarity", "plot_skill_similarity", "skill_similarity",
    "SKILLS", "label_dataset", "label_episode", "skill_family",
    "plot_window_sampling", "start_span_marginal", "window_sampling_table",
    "history_reliance", "input_reliance", "run_analyses",
    "TaskResult", "summarize", "wilson_interval", "write_results",
    "compare_evaluations", "compare_runs", "mcnemar_exact_p", "two_proportion_z_test",
    "SeedBootstrap", "seed_bootstrap", "SeedPairs", "seed_pairs",
]
