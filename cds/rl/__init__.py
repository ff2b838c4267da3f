"""The learner core: transitions, targets, replay, networks, config and the offline learner.

The names below load on first use (PEP 562): serving from numpy weights (``arrays``)
imports this package without torch.
"""

from ..lazy import lazy_exports

_WHERE = {
    "PRESETS": ".config",
    "LearnerConfig": ".config",
    "NetworkConfig": ".config",
    "Learner": ".learner",
    "TrainResult": ".loop",
    "train_offline": ".loop",
    "LoadedModel": ".model_io",
    "load_model": ".model_io",
    "save_model": ".model_io",
    "AttentionQNetwork": ".networks",
    "ConvTrunk": ".networks",
    "FeatureTokenAttention": ".networks",
    "MLPQNetwork": ".networks",
    "attention_rollout": ".networks",
    "build_network": ".networks",
    "feature_attention": ".networks",
    "feature_rollout": ".networks",
    "PrioritizedReplay": ".replay",
    "UniformReplay": ".replay",
    "SumTree": ".sumtree",
    "bcq_mask": ".targets",
    "cql_penalty": ".targets",
    "double_dqn_target": ".targets",
    "dqn_target": ".targets",
    "per_importance_weights": ".targets",
    "Transitions": ".transitions",
}

__all__ = [
    "PRESETS",
    "AttentionQNetwork",
    "ConvTrunk",
    "FeatureTokenAttention",
    "Learner",
    "LearnerConfig",
    "LoadedModel",
    "MLPQNetwork",
    "NetworkConfig",
    "PrioritizedReplay",
    "SumTree",
    "TrainResult",
    "Transitions",
    "UniformReplay",
    "attention_rollout",
    "bcq_mask",
    "build_network",
    "cql_penalty",
    "double_dqn_target",
    "dqn_target",
    "feature_attention",
    "feature_rollout",
    "load_model",
    "per_importance_weights",
    "save_model",
    "train_offline",
]


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, __all__)
