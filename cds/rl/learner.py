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

The training loop is in loop.py, checkpoints in checkpoint.py and model files in
model_io.py.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import numpy as np
import torch

from . import fastpath
from .config import LearnerConfig
from .networks import FeatureTokenAttention, build_bc_network, build_network
from .targets import bcq_mask, cql_penalty, td_terms
from .transitions import Transitions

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

        td, td_loss = td_terms(q_all, actions, rewards, terminal, q_next_target, cfg.gamma,
                               q_next_online=q_next_online, mask=mask, weights=weights)[2:]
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
        _, q_sa, td, td_loss = td_terms(q_all, actions, rewards, terminal, q_next_target, cfg.gamma,
                                        q_next_online=q_next_online, mask=mask, weights=weights)
        loss = td_loss
        a = actions.unsqueeze(1)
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
            td = td_terms(q_all, torch.from_numpy(transitions.action[sl]), torch.from_numpy(transitions.reward[sl]),
                          torch.from_numpy(transitions.terminal[sl]), q_next_target, self.config.gamma,
                          q_next_online=q_next_online, mask=mask).error
            total += float(td.double().square().sum())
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
