"""The offline Q-learner: one class for hybrid, ddqn and dqn (flags, not copies).

One gradient step (``Learner.update``), top to bottom:

    q_next_target = Q(s', .; theta^-)                                   (no grad)
    q_all, q_next_online = Q([s; s'], .; theta)                        (one fused forward)
    y   = r + gamma (1 - terminal) Q(s', argmax_a' Q(s', a'; theta); theta^-)   (double)
        = r + gamma (1 - terminal) max_a' Q(s', a'; theta^-)                     (dqn)
    loss = sum_i w_i (y_i - Q(s_i, a_i; theta))^2 / B  [+ cql_alpha * CQL penalty]
    clip ||grad|| to 10, Adam step, theta^- <- tau theta + (1 - tau) theta^-

The gradient comes from autograd (``_autograd_step``), or, for the default hybrid network
(one post-LN block, ReLU head, no dropout), from the hand-derived chain rule in
fastpath.py (``_kernel_step``): the same numbers (tested against autograd) with about
half the tensor operations, which is what a small network's step costs on a CPU.

With ``bcq_threshold`` set, a behaviour-cloning net pi_hat_b is trained by cross-entropy
on the same batch, and a' is restricted to {a : pi_hat_b(a|s') / max pi_hat_b >= threshold}
both in the target and in ``greedy`` (discrete BCQ, Fujimoto et al. 2019).

``train_offline`` runs epochs of ``steps_per_epoch`` sampled steps, logs the mean loss and
the mean squared Bellman error on train (and val) per epoch, decays the lr per epoch,
stops early when |delta mean loss| < 1e-4 for 10 epochs, and writes atomic checkpoints
(safetensors + JSON, never pickle) from which ``resume=True`` continues bit-exactly.
"""

from __future__ import annotations

import contextlib
import copy
import glob
import hashlib
import json
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from ..errors import CdsLoadError
from ..io import atomic_path, write_json
from . import fastpath
from .config import LearnerConfig
from .networks import FeatureTokenAttention, build_bc_network, build_network
from .replay import PrioritizedReplay, UniformReplay
from .targets import bcq_mask, cql_penalty, double_dqn_target, dqn_target
from .transitions import Transitions

MODEL_FORMAT = "cds-model"
CHECKPOINT_FORMAT = "cds-checkpoint"
FORMAT_VERSION = "1"
MODEL_FILE = "model.safetensors"

ERR_LOAD_NOT_FOUND = "{path}: no such model file"
ERR_LOAD_NOT_SAFETENSORS = "{path}: not a .safetensors file; cds loads weights only from safetensors"
ERR_LOAD_PICKLE = "{path}: is a pickle (or torch.save) file, not safetensors; cds refuses to load pickles"
ERR_LOAD_CORRUPT = "{path}: not a valid safetensors file ({reason})"
ERR_LOAD_NOT_MODEL = "{path}: not a cds model file (metadata format is {format!r}, expected {expected!r})"
ERR_LOAD_BAD_META = "{path}: bad model metadata: {reason}"
ERR_LOAD_UNKNOWN_TENSOR = "{path}: unknown tensor name(s): {names}"
ERR_LOAD_MISSING_TENSOR = "{path}: missing tensor(s): {names}"
ERR_LOAD_SHAPE = "{path}: tensor {name!r} has shape {got} but the model expects {expected}"
ERR_LOAD_DTYPE = "{path}: tensor {name!r} has dtype {got} but the model expects {expected}"
ERR_LOAD_NONFINITE = "{path}: tensor {name!r} holds non-finite values (NaN or infinity); the weights are damaged"
ERR_CKPT_HASH = "{path}: checkpoint tensors do not match the sha256 recorded in {json}"
ERR_CKPT_MISMATCH = "{path}: checkpoint was written for a different {what}; refusing to resume"
ERR_NOT_TRAINABLE = "this learner was built without an optimizer (for_training=False); it cannot be updated"
ERR_NO_BC = "this learner has no behaviour-cloning net (set bcq_threshold)"
ERR_ALL_MASKED = "greedy: the mask allows no action in {n} row(s) (first: row {row})"

_EVAL_CHUNK = 4096


def _t(x, dtype=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if dtype is None or x.dtype == dtype else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


class Learner:
    """Online + target Q-networks, Adam with per-epoch ExponentialLR, optional BC net.

    Construction seeds torch's global RNG with ``config.seed`` (weight init and dropout
    draw from it; ``train_offline`` checkpoints its state). The parameters of each net live
    in one flat buffer (see ``_flatten_parameters``): update weights in place (``copy_``,
    ``load_state_dict``), never by replacing ``.data`` or moving/casting the modules.
    """

    def __init__(self, config: LearnerConfig, n_features: int, n_actions: int, *, for_training: bool = True):
        self.config, self.n_features, self.n_actions = config, int(n_features), int(n_actions)
        torch.manual_seed(config.seed)
        self.online = build_network(config, n_features, n_actions)
        self.target = copy.deepcopy(self.online).eval().requires_grad_(False)
        # one flat buffer per net: Adam, clipping and the soft update run as single kernels
        self._flat, self._flat_grad = _flatten_parameters(self.online)
        self._target_flat, _ = _flatten_parameters(self.target, with_grad=False)
        # (for_training=False, e.g. load_model: no optimizer; building one imports torch._dynamo, ~2 s)
        self.optimizer = torch.optim.Adam([self._flat], lr=config.lr, fused=True) if for_training else None
        self.scheduler = (
            torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=config.lr_decay)
            if for_training
            else None
        )
        self.bc: torch.nn.Module | None = None
        self.bc_optimizer: torch.optim.Optimizer | None = None
        if config.bcq_threshold is not None:
            self.bc = build_bc_network(config, n_features, n_actions)
            self._bc_flat, self._bc_flat_grad = _flatten_parameters(self.bc)
            if for_training:
                self.bc_optimizer = torch.optim.Adam([self._bc_flat], lr=config.lr, fused=True)
        self._target_fn = double_dqn_target if config.double else dqn_target
        # buffers (BatchNorm statistics): floats are soft-updated like the weights, counters copied
        self._soft_src, self._soft_dst, self._copy_src, self._copy_dst = [], [], [], []
        for (_, src), (_, dst) in zip(self.online.named_buffers(), self.target.named_buffers()):
            if src.is_floating_point():
                self._soft_src.append(src)
                self._soft_dst.append(dst)
            else:
                self._copy_src.append(src)
                self._copy_dst.append(dst)
        # the target net is never asked for attention maps or hooked: always the cheap forward
        _set_fast(_fast_modules(self.target), True)
        self._online_fast_modules = _fast_modules(self.online)
        # the default hybrid network has a hand-derived gradient (fastpath.py); others use autograd
        self._kernel = self._target_kernel = None
        if fastpath.supports(self.online) and self.online.encoder.scalar_tokens:
            self._kernel = fastpath.HybridKernel(self.online)
            self._target_kernel = fastpath.HybridKernel(self.target, backward=False)

    @contextlib.contextmanager
    def _fast_forward(self):
        """Forward passes of the online net without attention maps or per-module calls
        (same outputs, cheaper); outside, the net records attention and runs its hooks."""
        _set_fast(self._online_fast_modules, True)
        try:
            yield
        finally:
            _set_fast(self._online_fast_modules, False)

    # ------------------------------------------------------------------ one gradient step
    def update(self, batch_obs, actions, rewards, next_obs, terminal, weights, next_mask=None) -> dict:
        """One PER-weighted TD step; returns dict(loss=float, td_abs=np.ndarray (B,), ...).

        ``next_mask``: optional bool (B, A) of allowed next actions (ANDed with the BCQ mask).
        """
        if self.optimizer is None:
            raise ValueError(ERR_NOT_TRAINABLE)
        if self._kernel is not None:  # (the kernel does not go through the modules)
            return self._update(batch_obs, actions, rewards, next_obs, terminal, weights, next_mask)
        with self._fast_forward():
            return self._update(batch_obs, actions, rewards, next_obs, terminal, weights, next_mask)

    def _update(self, batch_obs, actions, rewards, next_obs, terminal, weights, next_mask) -> dict:
        cfg = self.config
        obs, next_obs = _t(batch_obs, torch.float32), _t(next_obs, torch.float32)
        actions = _t(actions, torch.int64)
        rewards, terminal, weights = (
            _t(rewards, torch.float32),
            _t(terminal, torch.float32),
            _t(weights, torch.float32),
        )
        if not self.online.training:  # (Module.train() walks all submodules: skip when not needed)
            self.online.train()

        kernel = self._kernel
        with torch.no_grad():
            q_next_target = (
                self.target(next_obs) if kernel is None else self._target_kernel.forward(next_obs)[0]
            )
            mask = None if next_mask is None else _t(next_mask, torch.bool)
        bc_logits = None
        if self.bc is not None:
            # one forward of the behaviour net on [s; s']: logits on s train it (below),
            # detached probabilities on s' give the BCQ mask of the target
            bc_logits = self.bc(torch.cat([obs, next_obs], dim=0))
            m = bcq_mask(torch.softmax(bc_logits[obs.shape[0]:].detach(), dim=1), cfg.bcq_threshold)
            mask = m if mask is None else (mask & m)

        if kernel is not None:
            out, td, loss, td_loss = self._kernel_step(
                obs, actions, rewards, next_obs, terminal, weights, mask, q_next_target
            )
        else:
            out, td, loss, td_loss = self._autograd_step(
                obs, actions, rewards, next_obs, terminal, weights, mask, q_next_target
            )
        _clip_grad_norm(self._flat_grad, cfg.grad_clip)
        self.optimizer.step()
        with torch.no_grad():  # theta^- <- tau theta + (1 - tau) theta^-  ==  lerp(theta^-, theta, tau)
            self._target_flat.lerp_(self._flat, cfg.tau)
            if self._soft_dst:
                torch._foreach_lerp_(self._soft_dst, self._soft_src, cfg.tau)
            for dst, src in zip(self._copy_dst, self._copy_src):
                dst.copy_(src)

        if bc_logits is not None:
            bc_loss = torch.nn.functional.cross_entropy(bc_logits[: obs.shape[0]], actions)
            self._bc_flat_grad.zero_()
            bc_loss.backward()
            _clip_grad_norm(self._bc_flat_grad, cfg.grad_clip)
            self.bc_optimizer.step()
            out["bc_loss"] = float(bc_loss.detach())

        out["loss"] = float(loss.detach())
        out["td_loss"] = float(td_loss.detach())
        out["td_abs"] = td.detach().abs().numpy()
        return out

    def _autograd_step(self, obs, actions, rewards, next_obs, terminal, weights, mask, q_next_target):
        """Forward and backward with autograd; leaves dL/dtheta in the flat gradient buffer."""
        cfg, B = self.config, obs.shape[0]
        if cfg.double:  # online net on s and s' in one forward; the s' half only picks a'
            q_cat = self.online(torch.cat([obs, next_obs], dim=0))
            q_all, q_next_online = q_cat[:B], q_cat[B:].detach()
        else:
            q_all, q_next_online = self.online(obs), None

        with torch.no_grad():
            y = self._target_fn(rewards, terminal, q_next_online, q_next_target, cfg.gamma, mask)
        q_sa = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        td = y - q_sa
        td_loss = (weights * td.square()).sum() / B
        loss = td_loss
        out: dict[str, Any] = {}
        if cfg.cql_alpha > 0:
            cql = cql_penalty(q_all, actions)
            loss = loss + cfg.cql_alpha * cql
            out["cql"] = float(cql.detach())
        self._flat_grad.zero_()
        loss.backward()
        return out, td.detach(), loss.detach(), td_loss.detach()

    @torch.no_grad()
    def _kernel_step(self, obs, actions, rewards, next_obs, terminal, weights, mask, q_next_target):
        """The same step with the hand-derived gradient (fastpath.py): dL/dQ by hand,
        then the kernel's backward through the network."""
        cfg, B = self.config, obs.shape[0]
        if cfg.double:
            q_cat, cache = self._kernel.forward(torch.cat([obs, next_obs], dim=0), keep=B)
            q_all, q_next_online = q_cat[:B], q_cat[B:]
        else:
            (q_all, cache), q_next_online = self._kernel.forward(obs, keep=B), None
        y = self._target_fn(rewards, terminal, q_next_online, q_next_target, cfg.gamma, mask)
        a = actions.unsqueeze(1)
        q_sa = q_all.gather(1, a).squeeze(1)
        td = y - q_sa
        td_loss = (weights * td.square()).sum() / B
        loss = td_loss
        # dL/dQ(s_i, a_i) = -2 w_i td_i / B; zero for the other actions
        dq = torch.zeros_like(q_all).scatter_(1, a, (weights * td).mul_(-2.0 / B).unsqueeze(1))
        out: dict[str, Any] = {}
        if cfg.cql_alpha > 0:
            # CQL: d/dQ mean_i(logsumexp_a Q - Q(s_i, a_i)) = (softmax(Q) - onehot(a_i)) / B
            cql = cql_penalty(q_all, actions)
            loss = loss + cfg.cql_alpha * cql
            dq.add_(torch.softmax(q_all, dim=1), alpha=cfg.cql_alpha / B)
            dq.scatter_add_(1, a, torch.full_like(q_sa, -cfg.cql_alpha / B).unsqueeze(1))
            out["cql"] = float(cql)
        self._flat_grad.zero_()  # (the kernel writes every gradient; zeroing is a cheap guard)
        self._kernel.backward(cache, dq)
        return out, td, loss, td_loss

    # ------------------------------------------------------------------ inference
    def _eval_forward(self, net: torch.nn.Module, obs) -> torch.Tensor:
        was_training = net.training
        net.eval()
        try:
            with torch.no_grad():
                x = _t(obs, torch.float32)
                return (
                    torch.cat([net(x[i : i + _EVAL_CHUNK]) for i in range(0, max(len(x), 1), _EVAL_CHUNK)])
                    if len(x)
                    else net(x)
                )
        finally:
            net.train(was_training)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(s, .) of the online net, eval mode, no grad: float32 (N, A). (Attention maps are
        not recorded here; ask the network for them: ``learner.online(x, return_attention=True)``.)"""
        with self._fast_forward():
            return self._eval_forward(self.online, obs).numpy()

    def behaviour_probs(self, obs: np.ndarray) -> np.ndarray:
        """pi_hat_b(. | s) of the behaviour-cloning net: float32 (N, A)."""
        if self.bc is None:
            raise ValueError(ERR_NO_BC)
        return torch.softmax(self._eval_forward(self.bc, obs), dim=1).numpy()

    def allowed_actions(self, obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray | None:
        """The BCQ mask (if any) combined with ``mask``: bool (N, A), or None if unconstrained."""
        if self.bc is not None:
            m = bcq_mask(self.behaviour_probs(obs), self.config.bcq_threshold)
            mask = m if mask is None else (np.asarray(mask, dtype=bool) & m)
        return None if mask is None else np.asarray(mask, dtype=bool)

    def greedy(self, obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """argmax_a Q(s, a) over allowed actions (``mask`` and the BCQ filter): int64 (N,)."""
        q = self.q_values(obs)
        allowed = self.allowed_actions(obs, mask)
        if allowed is not None:
            ok = allowed.any(axis=1)
            if not ok.all():
                bad = np.flatnonzero(~ok)
                raise ValueError(ERR_ALL_MASKED.format(n=bad.size, row=int(bad[0])))
            q = np.where(allowed, q, -np.inf)
        return q.argmax(axis=1).astype(np.int64)

    def msbe(self, transitions: Transitions) -> float:
        """Mean squared Bellman error mean_i (y_i - Q(s_i, a_i))^2 on a data set (eval mode,
        no importance weights; y uses the same target rule and constraint as training)."""
        n = len(transitions)
        if n == 0:
            return float("nan")
        with self._fast_forward():
            return self._msbe(transitions, n)

    def _msbe(self, transitions: Transitions, n: int) -> float:
        total = 0.0
        for i in range(0, n, _EVAL_CHUNK):
            sl = slice(i, i + _EVAL_CHUNK)
            obs = torch.from_numpy(transitions.obs[sl])
            nxt = torch.from_numpy(transitions.next_obs[sl])
            q_all = self._eval_forward(self.online, obs)
            q_next_online = self._eval_forward(self.online, nxt) if self.config.double else None
            q_next_target = self._eval_forward(self.target, nxt)
            mask = None
            if self.bc is not None:
                mask = bcq_mask(
                    torch.softmax(self._eval_forward(self.bc, nxt), dim=1), self.config.bcq_threshold
                )
            y = self._target_fn(
                torch.from_numpy(transitions.reward[sl]),
                torch.from_numpy(transitions.terminal[sl]),
                q_next_online,
                q_next_target,
                self.config.gamma,
                mask,
            )
            q_sa = q_all.gather(1, torch.from_numpy(transitions.action[sl]).unsqueeze(1)).squeeze(1)
            total += float((y - q_sa).double().square().sum())
        return total / n

    # ------------------------------------------------------------------ state
    def tensors(self) -> dict[str, torch.Tensor]:
        """All weights by name: online.*, target.*, bc.* (parameters and buffers)."""
        out = {f"online.{k}": v for k, v in _tensors(self.online)}
        out.update({f"target.{k}": v for k, v in _tensors(self.target)})
        if self.bc is not None:
            out.update({f"bc.{k}": v for k, v in _tensors(self.bc)})
        return out


def _fast_modules(net: torch.nn.Module) -> list[torch.nn.Module]:
    return [m for m in net.modules() if isinstance(m, FeatureTokenAttention) or hasattr(m, "fast")]


def _set_fast(modules: list[torch.nn.Module], fast: bool) -> None:
    for m in modules:
        if isinstance(m, FeatureTokenAttention):
            m.record_attention = not fast
        else:
            m.fast = fast


def _clip_grad_norm(grad: torch.Tensor, max_norm: float) -> None:
    """g <- g * min(1, max_norm / (||g||_2 + 1e-6)), as torch.nn.utils.clip_grad_norm_ does."""
    norm = torch.linalg.vector_norm(grad)
    grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))


def _flatten_parameters(
    net: torch.nn.Module, with_grad: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Move the parameters of ``net`` into one contiguous float32 buffer.

    Each parameter stays a leaf ``nn.Parameter`` of its module but becomes a view into the
    buffer, and its ``.grad`` a view into one flat gradient buffer (autograd accumulates
    into an existing ``.grad`` in place). The optimizer, the gradient clipping and the soft
    target update then act on one tensor each instead of one per layer, which matters for
    small networks on a CPU. Zero the gradient with ``flat_grad.zero_()``, never
    ``set_to_none``. Returns (flat parameter, flat gradient or None).
    """
    params = list(net.parameters())
    total = sum(p.numel() for p in params)
    flat = torch.empty(total, dtype=torch.float32)
    grad = torch.zeros(total, dtype=torch.float32) if with_grad else None
    offset = 0
    for p in params:
        if p.dtype != torch.float32:
            raise TypeError(f"only float32 parameters are supported, got {p.dtype}")
        n = p.numel()
        flat[offset : offset + n].copy_(p.detach().reshape(-1))
        p.data = flat[offset : offset + n].view_as(p)
        if grad is not None:
            p.grad = grad[offset : offset + n].view_as(p)
        offset += n
    flat_param = torch.nn.Parameter(flat, requires_grad=with_grad)
    if grad is not None:
        flat_param.grad = grad
    return flat_param, grad


def _tensors(net: torch.nn.Module) -> list[tuple[str, torch.Tensor]]:
    return list(net.state_dict(keep_vars=True).items())


# ====================================================================== training loop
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
) -> tuple[Learner, list[dict]]:
    """Train on ``transitions`` for up to ``config.max_steps`` gradient steps.

    Returns (learner, history); history has one dict per epoch: epoch, step, loss (mean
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
    learner = Learner(config, transitions.n_features, n_actions)
    replay = _make_replay(config, n)
    loop = {
        "step": 0,
        "epoch": 0,
        "epoch_loss_sum": 0.0,
        "epoch_steps": 0,
        "stable_epochs": 0,
        "prev_loss": None,
        "done": False,
    }
    history: list[dict] = []
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    data_sha = _data_sha256(transitions) if ckpt_dir is not None else None
    if ckpt_dir is not None and resume:
        found = _latest_checkpoint(ckpt_dir)
        if found is not None:
            loop, history = _load_checkpoint(found, learner, replay, config, data_sha)
            if reweight is not None:
                reweight.restore(history)
    if loop["done"]:
        return learner, history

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

    while loop["step"] < total and not loop["done"]:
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
        loop["step"] += 1
        loop["epoch_steps"] += 1
        loop["epoch_loss_sum"] += out["loss"]
        steps_timed += 1
        step = loop["step"]

        end_epoch = loop["epoch_steps"] >= spe or step >= total
        if end_epoch:
            now = time.perf_counter()
            steps_per_s = steps_timed / max(now - t_epoch, 1e-9)
            mean_loss = loop["epoch_loss_sum"] / loop["epoch_steps"]
            last_msbe = learner.msbe(train_eval)
            record = {
                "epoch": loop["epoch"],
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
            prev = loop["prev_loss"]
            if prev is not None and abs(mean_loss - prev) < config.early_stop_delta:
                loop["stable_epochs"] += 1
            else:
                loop["stable_epochs"] = 0
            loop["prev_loss"] = mean_loss
            if config.early_stop_patience and loop["stable_epochs"] >= config.early_stop_patience:
                loop["done"] = True
            loop["epoch"] += 1
            loop["epoch_loss_sum"], loop["epoch_steps"] = 0.0, 0
            t_epoch, steps_timed = time.perf_counter(), 0
        if step >= total:
            loop["done"] = True
        if ckpt_dir is not None and (step % checkpoint_every == 0 or loop["done"]):
            _save_checkpoint(ckpt_dir, learner, replay, loop, history, data_sha)
        if progress is not None and (end_epoch or (progress_every and step % progress_every == 0)):
            progress(
                step,
                total,
                {
                    "loss": out["loss"] if not end_epoch else history[-1]["loss"],
                    "msbe": last_msbe,
                    "steps_per_s": steps_per_s,
                    "epoch": loop["epoch"],
                    "lr": learner.optimizer.param_groups[0]["lr"],
                },
            )
    return learner, history


# ====================================================================== checkpoints
def _data_sha256(tr: Transitions) -> str:
    h = hashlib.sha256()
    for arr in (tr.obs, tr.action, tr.reward, tr.next_obs, tr.terminal):
        h.update(str(arr.shape).encode())
        h.update(np.ascontiguousarray(arr).data)
    return h.hexdigest()


def _optim_state(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state as tensors (safetensors) + JSON-able param groups and scalars."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{prefix}.{pid}.{k}"] = v.detach().clone().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optim_state(opt: torch.optim.Optimizer, prefix: str, tensors: dict, meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith(prefix + "."):
            pid, k = name[len(prefix) + 1 :].split(".", 1)
            state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


def _save_checkpoint(
    ckpt_dir: Path, learner: Learner, replay, loop: dict, history: list, data_sha: str
) -> Path:
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    step = loop["step"]
    stem = f"ckpt-{step:010d}"
    tensors = {k: v.detach().clone().contiguous() for k, v in learner.tensors().items()}
    opt_t, opt_meta = _optim_state(learner.optimizer, "optim")
    tensors.update(opt_t)
    bc_meta = None
    if learner.bc_optimizer is not None:
        bc_t, bc_meta = _optim_state(learner.bc_optimizer, "bc_optim")
        tensors.update(bc_t)
    rstate = replay.state_dict()
    if "priorities" in rstate:
        tensors["replay.priorities"] = torch.from_numpy(rstate.pop("priorities"))
    tensors["rng.torch"] = torch.get_rng_state()
    st_path = ckpt_dir / f"{stem}.safetensors"
    with atomic_path(st_path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": CHECKPOINT_FORMAT, "format_version": FORMAT_VERSION})
    meta = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "tensors_file": st_path.name,
        "tensors_sha256": _sha256(st_path),
        "config": learner.config.to_dict(),
        "n_features": learner.n_features,
        "n_actions": learner.n_actions,
        "data_sha256": data_sha,
        "loop": loop,
        "history": history,
        "optimizer": opt_meta,
        "bc_optimizer": bc_meta,
        "scheduler": learner.scheduler.state_dict(),
        "replay": rstate,
    }
    json_path = write_json(ckpt_dir / f"{stem}.json", meta)  # written last: marks the checkpoint complete
    for old in sorted(ckpt_dir.glob("ckpt-*.json")):
        if old.name != json_path.name:
            old.unlink(missing_ok=True)
    for old in sorted(ckpt_dir.glob("ckpt-*.safetensors")):
        if old.name != st_path.name:
            old.unlink(missing_ok=True)
    return json_path


def _sha256(path: Path) -> str:
    from ..io import sha256_file

    return sha256_file(path)


def _latest_checkpoint(ckpt_dir: Path) -> Path | None:
    for stray in glob.glob(str(ckpt_dir / ".ckpt-*.tmp")):  # left by a killed write
        os.unlink(stray)
    found = sorted(ckpt_dir.glob("ckpt-*.json"))
    return found[-1] if found else None


def _load_checkpoint(json_path: Path, learner: Learner, replay, config: LearnerConfig, data_sha: str):
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise CdsLoadError(f"{json_path}: unreadable checkpoint ({exc})") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CdsLoadError(
            ERR_LOAD_NOT_MODEL.format(path=json_path, format=meta.get("format"), expected=CHECKPOINT_FORMAT)
        )
    st_path = json_path.parent / meta["tensors_file"]
    if _sha256(st_path) != meta["tensors_sha256"]:
        raise CdsLoadError(ERR_CKPT_HASH.format(path=st_path, json=json_path.name))
    if meta["config"] != json.loads(json.dumps(config.to_dict())):
        raise CdsLoadError(ERR_CKPT_MISMATCH.format(path=json_path, what="config"))
    if meta["data_sha256"] != data_sha:
        raise CdsLoadError(ERR_CKPT_MISMATCH.format(path=json_path, what="data set"))
    tensors = _read_safetensors(st_path)
    weights = {k: v for k, v in tensors.items() if k.split(".", 1)[0] in ("online", "target", "bc")}
    _assign(st_path, learner.tensors(), weights)
    _load_optim_state(learner.optimizer, "optim", tensors, meta["optimizer"])
    if learner.bc_optimizer is not None:
        _load_optim_state(learner.bc_optimizer, "bc_optim", tensors, meta["bc_optimizer"])
    learner.scheduler.load_state_dict(meta["scheduler"])
    rstate = dict(meta["replay"])
    if "replay.priorities" in tensors:
        rstate["priorities"] = tensors["replay.priorities"].numpy()
    replay.load_state_dict(rstate)
    torch.set_rng_state(tensors["rng.torch"])
    return meta["loop"], meta["history"]


# ====================================================================== model files
class LoadedModel(NamedTuple):
    learner: Learner
    meta: dict


def save_model(path: str | os.PathLike, learner: Learner, meta: dict | None = None) -> Path:
    """Write the online (and BC) weights to ``model.safetensors`` (``path`` is a folder, or a
    file name ending in .safetensors); config, n_features, n_actions and ``meta`` go into the
    safetensors metadata as JSON. Atomic."""
    path = Path(path)
    if path.suffix != ".safetensors":
        path = path / MODEL_FILE
    tensors = {f"q.{k}": v.detach().clone().contiguous() for k, v in _tensors(learner.online)}
    if learner.bc is not None:
        tensors.update({f"bc.{k}": v.detach().clone().contiguous() for k, v in _tensors(learner.bc)})
    metadata = {
        "format": MODEL_FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(learner.config.to_dict()),
        "n_features": str(learner.n_features),
        "n_actions": str(learner.n_actions),
        "meta": json.dumps(meta or {}, default=_json_default),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def _json_default(o):
    from ..io import _json_default as d

    return d(o)


def _check_safetensors_file(path: Path) -> None:
    """Refuse anything but a well-formed safetensors file, with a message naming the problem."""
    if not path.is_file():
        raise CdsLoadError(ERR_LOAD_NOT_FOUND.format(path=path))
    if path.suffix != ".safetensors":
        raise CdsLoadError(ERR_LOAD_NOT_SAFETENSORS.format(path=path))
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        n = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
        first = f.read(1) if 0 < n <= size - 8 else b""
    if first == b"{":
        return  # shaped like safetensors: an 8-byte header length, then a JSON header
    if (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")) or head[
        :4
    ] == b"PK\x03\x04":
        raise CdsLoadError(ERR_LOAD_PICKLE.format(path=path))  # pickle protocol >= 2, or torch.save's zip
    if len(head) < 8:
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="file too short"))
    if not 0 < n <= size - 8:
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="bad header length"))
    raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="header is not JSON"))


def _read_safetensors(path: Path, with_metadata: bool = False):
    _check_safetensors_file(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:  # safetensors' own parse errors
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason=" ".join(str(exc).split()))) from None
    return (tensors, metadata) if with_metadata else tensors


def _fmt_shape(shape) -> str:
    return str(tuple(int(s) for s in shape))


def _assign(path: Path, expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    """Check names, shapes and dtypes, then copy ``got`` into the ``expected`` tensors."""
    unknown = sorted(set(got) - set(expected))
    if unknown:
        raise CdsLoadError(ERR_LOAD_UNKNOWN_TENSOR.format(path=path, names=", ".join(unknown)))
    missing = sorted(set(expected) - set(got))
    if missing:
        raise CdsLoadError(ERR_LOAD_MISSING_TENSOR.format(path=path, names=", ".join(missing)))
    for name in sorted(expected):
        dst, src = expected[name], got[name]
        if tuple(dst.shape) != tuple(src.shape):
            raise CdsLoadError(
                ERR_LOAD_SHAPE.format(
                    path=path, name=name, got=_fmt_shape(src.shape), expected=_fmt_shape(dst.shape)
                )
            )
        if dst.dtype != src.dtype:
            raise CdsLoadError(ERR_LOAD_DTYPE.format(path=path, name=name, got=src.dtype, expected=dst.dtype))
    with torch.no_grad():
        for name, dst in expected.items():
            dst.copy_(got[name])


def load_model(path: str | os.PathLike) -> LoadedModel:
    """Load a model written by ``save_model`` (a folder holding model.safetensors, or the
    file itself). Refuses pickles, non-safetensors files, files without cds metadata,
    unknown or missing tensor names and shape/dtype mismatches with a ``CdsLoadError``
    naming the file and the problem. The learner comes back in eval mode, target = online.
    Does not disturb torch's global RNG."""
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILE
    tensors, md = _read_safetensors(path, with_metadata=True)
    bad = next((k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()), None)
    if bad is not None:
        raise CdsLoadError(ERR_LOAD_NONFINITE.format(path=path, name=bad))
    if md.get("format") != MODEL_FORMAT:
        raise CdsLoadError(
            ERR_LOAD_NOT_MODEL.format(path=path, format=md.get("format"), expected=MODEL_FORMAT)
        )
    try:
        config = LearnerConfig.from_dict(json.loads(md["config"]))
        n_features, n_actions = int(md["n_features"]), int(md["n_actions"])
        meta = json.loads(md.get("meta", "{}"))
    except (KeyError, ValueError, TypeError) as exc:
        reason = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise CdsLoadError(ERR_LOAD_BAD_META.format(path=path, reason=reason)) from None
    with torch.random.fork_rng(devices=[]):
        learner = Learner(config, n_features, n_actions, for_training=False)
    expected = {f"q.{k}": v for k, v in _tensors(learner.online)}
    if learner.bc is not None:
        expected.update({f"bc.{k}": v for k, v in _tensors(learner.bc)})
    _assign(path, expected, tensors)
    with torch.no_grad():
        for (_, dst), (_, src) in zip(_tensors(learner.target), _tensors(learner.online)):
            dst.copy_(src)
    learner.online.eval()
    if learner.bc is not None:
        learner.bc.eval()
    return LoadedModel(learner, meta)
