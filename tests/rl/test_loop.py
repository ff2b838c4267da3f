"""Early stopping on the validation MSBE (LearnerConfig.val_patience): the stopping rule on a
recorded MSBE curve, the restored weights, and a resume that gives the same weights."""

import pytest
import torch

from cds.rl import train_offline
from cds.rl.loop import ERR_VAL_PATIENCE

from ._helpers import make_transitions
from .test_learner import tiny

# random rewards: the net fits the training noise, so the validation MSBE stops improving
TRAIN, VAL = make_transitions(256, 6, 4, seed=0), make_transitions(128, 6, 4, seed=1)
CFG = tiny("ddqn", max_steps=600, steps_per_epoch=20, early_stop_patience=0)
TIMING = ("steps_per_s", "elapsed_s")


def expected_stop(curve: list[float], patience: int) -> tuple[int, int]:
    """(best epoch, epochs run) of the rule: stop once `patience` epochs in a row fail to beat the best."""
    best, bad = 0, 0
    for e in range(1, len(curve)):
        if curve[e] < curve[best]:
            best, bad = e, 0
        else:
            bad += 1
            if bad == patience:
                return best, e + 1
    return best, len(curve)


def test_the_stopping_rule_by_hand():
    assert expected_stop([3.0, 2.0, 2.5, 2.1, 2.2, 1.0], 3) == (1, 5)
    assert expected_stop([3.0, 2.0, 2.5, 1.5, 2.2, 1.0], 3) == (5, 6)  # never 3 in a row: runs out
    assert expected_stop([1.0, 1.0, 1.0], 2) == (0, 3)  # a tie is not an improvement


def _strip(history):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in history]


def test_stops_patience_epochs_after_the_best_and_restores_its_weights():
    snapshots = []  # the weights at the end of every epoch of the full run
    _, full = train_offline(TRAIN, CFG, val=VAL, on_epoch=lambda lr, rec: snapshots.append(
        {k: v.detach().clone() for k, v in lr.tensors().items()}))
    best, n_epochs = expected_stop([r["msbe_val"] for r in full], 3)
    assert n_epochs < len(full)  # this data does stop early
    learner, hist = train_offline(TRAIN, CFG.replace(val_patience=3), val=VAL)
    assert _strip(hist) == _strip(full[:n_epochs])  # the same training up to the stop
    got = learner.tensors()
    assert all(torch.equal(got[k], snapshots[best][k]) for k in got)  # online, target: the best epoch's
    assert not all(torch.equal(got[k], snapshots[n_epochs - 1][k]) for k in got)


def test_resume_gives_the_same_restored_weights(tmp_path):
    cfg = CFG.replace(val_patience=3)
    straight, _ = train_offline(TRAIN, cfg, val=VAL)

    def crash(learner, record):
        if record["epoch"] == 5:  # after the best epoch (3), before the stop
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_offline(TRAIN, cfg, val=VAL, checkpoint_dir=tmp_path, checkpoint_every=20, on_epoch=crash)
    resumed, hist = train_offline(TRAIN, cfg, val=VAL, checkpoint_dir=tmp_path, checkpoint_every=20, resume=True)
    a, b = straight.tensors(), resumed.tensors()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_val_patience_needs_validation_data():
    with pytest.raises(ValueError) as e:
        train_offline(TRAIN, CFG.replace(val_patience=2))
    assert str(e.value) == ERR_VAL_PATIENCE
