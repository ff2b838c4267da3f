"""A complete, reference-based attribution of the decision margin (integrated gradients).

LRP of Q(s, a*) - Q(s, a2) leaves part of the margin on the biases and the [CLS] token
(a learned constant input), and that part varies from state to state. Against a
reference patient r, the path integral

    R_i = (x_i - r_i) * integral_0^1 d m(r + t (x - r)) / d x_i dt,   m = Q(., a*) - Q(., a2)

(integrated gradients, Sundararajan et al. 2017) sums to m(x) - m(r) exactly, by the
fundamental theorem of calculus: the biases and the [CLS] token are the same at both ends
and cancel, so nothing is left unattributed but the quadrature error. The integral is
taken with ``steps``-point Gauss-Legendre quadrature on the true gradient (autograd, in
float64, on a copy of the network); ``unattributed = m(x) - m(r) - sum_i R_i`` is reported
per state.

The reference is the **training median patient** (the featurizer's medians, scaled),
with the state's own sensitive-attribute columns, so that those get no relevance. What
the relevance explains is then: why the margin of a* over a2 is larger (or smaller) in
this patient than in the median patient.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import pandas as pd

STEPS = 16


@dataclass
class MarginAttribution:
    """An attribution of the margin against a reference patient r: integrated gradients here,
    DeepLIFT in :mod:`cds.explain.complete`."""

    relevance: np.ndarray  # (B, F): sums to target up to ``unattributed``
    target: np.ndarray  # (B,) m(x) - m(r)
    margin: np.ndarray  # (B,) m(x)
    reference_margin: np.ndarray  # (B,) m(r)

    @property
    def unattributed(self) -> np.ndarray:
        """(B,) target - sum_i R_i (the quadrature error of integrated gradients; float
        rounding only for DeepLIFT)."""
        return self.target - self.relevance.sum(axis=1)

    @property
    def unattributed_share(self) -> np.ndarray:
        """(B,) unattributed / target (NaN where the target is 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.target != 0, self.unattributed / self.target, np.nan)


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of n-point Gauss-Legendre quadrature on [0, 1]."""
    t, w = np.polynomial.legendre.leggauss(int(n))
    return (t + 1) / 2, w / 2


class ReferenceAttribution:
    """Integrated gradients of the margin from a reference state (see the module docstring)."""

    CHUNK = 4096  # path points per autograd pass

    def __init__(self, net, reference: np.ndarray, *, n_clinical: int, steps: int = STEPS):
        self.net = copy.deepcopy(net).double().eval()
        if hasattr(self.net, "fast"):
            self.net.fast = False  # the autograd path
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.reference = np.asarray(reference, dtype=np.float64).reshape(-1)
        self.n_clinical = int(n_clinical)
        self.nodes, self.weights = gauss_legendre(steps)

    @classmethod
    def from_featurizer(cls, net, featurizer, *, steps: int = STEPS) -> "ReferenceAttribution":
        """Reference = the training median patient (clinical columns; one-hot columns per state)."""
        return cls(net, median_reference(featurizer), n_clinical=len(featurizer.features), steps=steps)

    def references(self, x: np.ndarray) -> np.ndarray:
        r = np.broadcast_to(self.reference, x.shape).copy()
        r[:, self.n_clinical :] = x[:, self.n_clinical :]
        return r

    def __call__(self, x, a, b) -> MarginAttribution:
        """Attribution of m = Q(., a) - Q(., b) for states ``x`` (B, F, scaled), actions (B,)."""
        # lazy: autograd of a torch network (given, so torch is imported already); numpy serving never gets here
        import torch

        x = np.asarray(x, dtype=np.float64)
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        B, F = x.shape
        r = self.references(x)
        d = x - r
        S = len(self.nodes)
        grad = np.zeros((B, F))
        per = max(1, self.CHUNK // S)
        with torch.enable_grad():
            for lo in range(0, B, per):
                hi = min(B, lo + per)
                n = hi - lo
                pts = r[lo:hi, None, :] + self.nodes[None, :, None] * d[lo:hi, None, :]  # (n, S, F)
                xt = torch.from_numpy(pts.reshape(n * S, F)).requires_grad_(True)
                q = self.net(xt)
                rows = torch.arange(n * S)
                aa = torch.from_numpy(np.repeat(a[lo:hi], S))
                bb = torch.from_numpy(np.repeat(b[lo:hi], S))
                m = q[rows, aa] - q[rows, bb]
                (g,) = torch.autograd.grad(m, xt, torch.from_numpy(np.repeat(self.weights[None], n, 0).reshape(-1)))
                grad[lo:hi] = g.reshape(n, S, F).sum(axis=1).numpy()
            with torch.no_grad():
                ends = torch.from_numpy(np.concatenate([x, r]))
                q = self.net(ends).numpy()
        rows = np.arange(B)
        mx = q[:B][rows, a] - q[:B][rows, b]
        mr = q[B:][rows, a] - q[B:][rows, b]
        return MarginAttribution(d * grad, mx - mr, mx, mr)


def median_reference(featurizer) -> np.ndarray:
    """(F,) the training median patient, scaled (one-hot columns: the first category's; the
    attributions replace them by each state's own)."""
    med = np.asarray(featurizer.medians, dtype=np.float64)[None, :]
    return featurizer.scale(med, _first_category(featurizer))[0].astype(np.float64)


def _first_category(featurizer):
    if not featurizer.sensitive:
        return None
    return pd.DataFrame({a: [featurizer.categories[a][0]] for a in featurizer.sensitive})
