"""From a cohort to learner-ready data: patient split, featurizer, transitions."""

from .featurizer import Featurizer
from .split import Split, split_stays
from .transitions import Prepared, build_transitions, prepare

__all__ = ["Featurizer", "Split", "split_stays", "Prepared", "build_transitions", "prepare"]
