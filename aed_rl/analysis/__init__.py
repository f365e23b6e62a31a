"""Analyses of trained models and evaluations (success statistics, the paper's AED analyses)."""
from aed_rl.analysis.success import TaskResult, summarize, wilson_interval, write_results

__all__ = ["TaskResult", "summarize", "wilson_interval", "write_results"]
