"""cds: explainable offline reinforcement learning for clinical decision support."""

__version__ = "0.1.0"
