"""The BCQ behaviour constraint's mask, on numpy arrays or torch tensors (torch is not imported
here: a tensor argument means it already is). Re-exported by ``targets``."""

from __future__ import annotations

import numpy as np


def bcq_mask(behaviour_probs, threshold: float):
    """pi_b(a|s) / max_a pi_b(a|s) >= threshold (discrete BCQ, Fujimoto et al. 2019).

    Works on a torch tensor or a numpy array of shape (B, A); returns a bool of the same
    kind. The most likely action is always allowed (its ratio is 1).
    """
    if not isinstance(behaviour_probs, np.ndarray) and hasattr(behaviour_probs, "detach"):  # a torch tensor
        ratio = behaviour_probs / behaviour_probs.max(dim=1, keepdim=True).values
        return ratio >= threshold
    probs = np.asarray(behaviour_probs)
    ratio = probs / probs.max(axis=1, keepdims=True)
    return ratio >= threshold
