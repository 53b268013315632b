"""lopr_models: forecasting models for L-OGM sequences (LOPR and baselines)."""
__version__ = "0.1.0"
