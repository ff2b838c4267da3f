"""The offline training loop: ``train_offline`` samples minibatches from a replay buffer and
calls ``Learner.update`` on them.

It runs epochs of ``steps_per_epoch`` sampled steps, logs the mean loss and the mean squared
Bellman error on train (and val) per epoch, decays the lr per epoch, stops early when
|delta mean loss| < 1e-4 for 10 epochs, and writes atomic checkpoints (checkpoint.py:
safetensors + JSON, never pickle) from which ``resume=True`` continues bit-exactly.

With ``val_patience = k`` it also stops once the validation MSBE has not improved on its best
for k epochs in a row (a tie is no improvement), and returns the weights of that best epoch
(online, target and behaviour nets). Only the validation split is read for this; the best
weights travel in the checkpoints, so a resumed run restores the same epoch.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .checkpoint import _latest_checkpoint, _load_checkpoint, _save_checkpoint
from .config import LearnerConfig
from .learner import Learner
from .replay import PrioritizedReplay, UniformReplay
from .transitions import Transitions

ERR_VAL_PATIENCE = "train_offline: val_patience needs validation transitions (val=...)"


@dataclass
class LoopState:
    """Where the loop is; saved in every checkpoint (as JSON) and restored on resume."""

    step: int = 0  # gradient steps taken
    epoch: int = 0  # epochs completed
    epoch_loss_sum: float = 0.0  # sum of the losses of the current epoch's steps
    epoch_steps: int = 0  # steps in the current epoch
    stable_epochs: int = 0  # consecutive epochs whose mean loss moved less than early_stop_delta
    prev_loss: float | None = None  # the previous epoch's mean loss
    done: bool = False  # finished: the step budget is spent, the loss has settled or val stopped improving
    best_epoch: int | None = None  # val_patience: the epoch with the lowest validation MSBE so far
    best_msbe_val: float | None = None  # ... its validation MSBE
    bad_epochs: int = 0  # ... epochs since then

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "LoopState":
        return cls(**d)


class TrainResult(NamedTuple):
    """What ``train_offline`` returns: the trained learner and one record per epoch
    (unpacks as ``learner, history``)."""

    learner: Learner
    history: list[dict]


def _make_replay(config: LearnerConfig, n: int):
    rng = np.random.default_rng(config.seed)
    if config.prioritized:
        return PrioritizedReplay(
            n,
            alpha=config.per_alpha,
            beta0=config.per_beta0,
            beta_steps=config.max_steps,
            eps=config.per_eps,
            capacity=config.replay_capacity,
            rng=rng,
        )
    return UniformReplay(n, capacity=config.replay_capacity, rng=rng)


def _eval_subset(transitions: Transitions, max_rows: int | None) -> Transitions:
    """Evenly spaced rows (deterministic, no RNG), all rows if max_rows is None or >= N."""
    n = len(transitions)
    if max_rows is None or n <= max_rows:
        return transitions
    return transitions.subset(np.linspace(0, n - 1, max_rows).round().astype(np.int64))


def train_offline(
    transitions: Transitions,
    config: LearnerConfig,
    *,
    val: Transitions | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_every: int = 1000,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    progress_every: int | None = None,
    n_actions: int | None = None,
    on_epoch: Callable[["Learner", dict], None] | None = None,
    reweight=None,
) -> TrainResult:
    """Train on ``transitions`` for up to ``config.max_steps`` gradient steps.

    Returns ``TrainResult(learner, history)``; history has one dict per epoch: epoch, step, loss (mean
    training loss), msbe_train, msbe_val (None without ``val``), lr, steps_per_s, elapsed_s.
    ``progress(step, total, dict(loss, msbe, steps_per_s, epoch, lr))`` is called at the end
    of each epoch (and every ``progress_every`` steps if given). With ``checkpoint_dir``,
    a checkpoint is written every ``checkpoint_every`` steps and at the end; ``resume=True``
    continues from the newest one there (or starts afresh if there is none) and ends with
    the same weights as an uninterrupted run. ``n_actions`` defaults to max(action) + 1.
    ``reweight``: per-transition loss weights (e.g. ``cds.fairness.reweight.GroupReweighter``):
    ``weights(idx)`` multiplies the PER weights, ``observe(idx, td_abs)`` sees each batch,
    ``end_epoch(record)`` adapts them, ``restore(history)`` on resume.
    """
    n = len(transitions)
    if n == 0:
        raise ValueError("train_offline: no transitions")
    if checkpoint_every < 1:
        raise ValueError(f"train_offline: checkpoint_every must be >= 1, got {checkpoint_every}")
    n_actions = int(n_actions if n_actions is not None else transitions.action.max() + 1)
    if transitions.action.max() >= n_actions:
        raise ValueError(f"train_offline: action id {int(transitions.action.max())} >= n_actions {n_actions}")
    if config.val_patience and val is None:
        raise ValueError(ERR_VAL_PATIENCE)
    learner = Learner(config, transitions.n_features, n_actions)
    replay = _make_replay(config, n)
    best: dict[str, torch.Tensor] | None = None  # val_patience: the weights of the best epoch
    loop = LoopState()
    history: list[dict] = []
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    data_sha = transitions.sha256() if ckpt_dir is not None else None
    if ckpt_dir is not None and resume:
        found = _latest_checkpoint(ckpt_dir)
        if found is not None:
            state, history, best = _load_checkpoint(found, learner, replay, config, data_sha)
            loop = LoopState.from_dict(state)
            if reweight is not None:
                reweight.restore(history)
    if loop.done:
        return TrainResult(_restore_best(learner, best, loop), history)

    # the data as torch tensors (shared memory, no copies); batches are gathered with index_select
    obs_t, next_t = torch.from_numpy(transitions.obs), torch.from_numpy(transitions.next_obs)
    act_t, rew_t = torch.from_numpy(transitions.action), torch.from_numpy(transitions.reward)
    term_t = torch.from_numpy(transitions.terminal)
    train_eval = _eval_subset(transitions, config.eval_max_transitions)
    val_eval = _eval_subset(val, config.eval_max_transitions) if val is not None else None
    total, spe, B = config.max_steps, config.steps_per_epoch, config.batch_size
    last_msbe = history[-1]["msbe_train"] if history else None
    t_epoch, steps_timed, t_start = time.perf_counter(), 0, time.perf_counter()
    steps_per_s = float("nan")

    while loop.step < total and not loop.done:
        idx, w = replay.sample(B)
        if reweight is not None:
            w = w * reweight.weights(idx)
        it = torch.from_numpy(idx)
        out = learner.update(
            obs_t.index_select(0, it),
            act_t.index_select(0, it),
            rew_t.index_select(0, it),
            next_t.index_select(0, it),
            term_t.index_select(0, it),
            torch.from_numpy(w),
        )
        replay.update_priorities(idx, out["td_abs"])
        if reweight is not None:
            reweight.observe(idx, out["td_abs"])
        loop.step += 1
        loop.epoch_steps += 1
        loop.epoch_loss_sum += out["loss"]
        steps_timed += 1
        step = loop.step

        end_epoch = loop.epoch_steps >= spe or step >= total
        if end_epoch:
            now = time.perf_counter()
            steps_per_s = steps_timed / max(now - t_epoch, 1e-9)
            mean_loss = loop.epoch_loss_sum / loop.epoch_steps
            last_msbe = learner.msbe(train_eval)
            record = {
                "epoch": loop.epoch,
                "step": step,
                "loss": mean_loss,
                "msbe_train": last_msbe,
                "msbe_val": learner.msbe(val_eval) if val_eval is not None else None,
                "lr": learner.optimizer.param_groups[0]["lr"],
                "beta": replay.beta,
                "steps_per_s": steps_per_s,
                "elapsed_s": now - t_start,
            }
            if reweight is not None:
                reweight.end_epoch(record)
            history.append(record)
            if on_epoch is not None:  # e.g. refit the rules (Algorithm 1, step 12); must not draw random numbers
                on_epoch(learner, record)
            learner.scheduler.step()  # lr decay once per epoch
            if config.val_patience:
                if loop.best_msbe_val is None or record["msbe_val"] < loop.best_msbe_val:
                    loop.best_epoch, loop.best_msbe_val, loop.bad_epochs = loop.epoch, record["msbe_val"], 0
                    best = {k: v.detach().clone() for k, v in learner.tensors().items()}
                else:
                    loop.bad_epochs += 1
                    if loop.bad_epochs >= config.val_patience:
                        loop.done = True
            prev = loop.prev_loss
            if prev is not None and abs(mean_loss - prev) < config.early_stop_delta:
                loop.stable_epochs += 1
            else:
                loop.stable_epochs = 0
            loop.prev_loss = mean_loss
            if config.early_stop_patience and loop.stable_epochs >= config.early_stop_patience:
                loop.done = True
            loop.epoch += 1
            loop.epoch_loss_sum, loop.epoch_steps = 0.0, 0
            t_epoch, steps_timed = time.perf_counter(), 0
        if step >= total:
            loop.done = True
        if ckpt_dir is not None and (step % checkpoint_every == 0 or loop.done):
            _save_checkpoint(ckpt_dir, learner, replay, loop, history, data_sha, best)
        if progress is not None and (end_epoch or (progress_every and step % progress_every == 0)):
            progress(
                step,
                total,
                {
                    "loss": out["loss"] if not end_epoch else history[-1]["loss"],
                    "msbe": last_msbe,
                    "steps_per_s": steps_per_s,
                    "epoch": loop.epoch,
                    "lr": learner.optimizer.param_groups[0]["lr"],
                },
            )
    return TrainResult(_restore_best(learner, best, loop), history)


def _restore_best(learner: Learner, best: dict[str, torch.Tensor] | None, loop: LoopState) -> Learner:
    """With ``val_patience``: the weights of the epoch with the lowest validation MSBE."""
    if best is not None:
        with torch.no_grad():
            for name, dst in learner.tensors().items():
                dst.copy_(best[name])
    return learner
