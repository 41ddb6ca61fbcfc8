"""taskgraph_models: the paper's MPNN encoder, its baselines, the multi-stage decoder, training."""

__version__ = "0.1.0"
