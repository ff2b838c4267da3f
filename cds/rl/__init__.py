"""The learner core: transitions, targets, replay, networks, config and the offline learner."""

from .config import PRESETS, LearnerConfig, NetworkConfig
from .learner import Learner
from .loop import TrainResult, train_offline
from .model_io import LoadedModel, load_model, save_model
from .networks import (
    AttentionQNetwork,
    ConvTrunk,
    FeatureTokenAttention,
    MLPQNetwork,
    attention_rollout,
    build_network,
    feature_attention,
    feature_rollout,
)
from .replay import PrioritizedReplay, UniformReplay
from .sumtree import SumTree
from .targets import bcq_mask, cql_penalty, double_dqn_target, dqn_target, per_importance_weights
from .transitions import Transitions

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
