"""Evaluation: the results-table harness (best of K IS, paired differences), speed and memory
profiling, the table writers and the reconstruction quality of a latent space."""
from .harness import CONDITIONING_KEYS, HorizonMetrics, ModelResult, evaluate, paired_difference
from .profiling import measure_memory, measure_speed
from .tables import format_table, write_results

__all__ = ["CONDITIONING_KEYS", "HorizonMetrics", "ModelResult", "evaluate", "paired_difference", "measure_memory",
           "measure_speed", "format_table", "write_results"]
