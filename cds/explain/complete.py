"""A complete attribution of the decision margin against a reference patient (DeepLIFT), batched.

LRP of m = Q(s, a*) - Q(s, a2) leaves part of m on the biases and the [CLS] token; the
integrated gradients of ``reference.py`` close that gap only up to quadrature error, which
falls slowly (ReLU units switching along the path make the gradient jump: roughly 1/steps),
at one forward and backward pass per node (benchmarks/bench_explain.py measures 32).

This module computes instead the DeepLIFT attribution (Shrikumar et al. 2017) of
m(s) - m(r), r the training median patient (with the state's own sensitive-attribute
columns, as in ``reference.py``): one forward pass of s, one of r, and one backward pass of
**multipliers** M_t, one per tensor t of the network, such that

    sum_t M_t * (t(s) - t(r)) = m(s) - m(r)

holds exactly at every layer (the summation-to-delta property). Each elementary operation
of the network has an exact finite-difference rule:

    linear  y = W a + b            M_a = W^T M_y                      (biases cancel in the difference)
    ReLU    y = max(z, 0)          M_z = M_y * dy / dz                (the secant: 0 or 1 unless z changes sign)
    product y = u * w              M_u = M_y * (w(s) + w(r)) / 2      (the Shapley split of the two factors,
                                   M_w = M_y * (u(s) + u(r)) / 2       exact for a product)
    exp     y = exp(z)             M_z = M_y * dy / dz                (the secant, by expm1)
    1 / Z, v^(-1/2), x^2           the secants in closed form: -1 / (Z(s) Z(r)), -1 / (sqrt v(s) sqrt v(r)
                                   (sqrt v(s) + sqrt v(r))), x(s) + x(r)
    sum, residual                  M passes unchanged

The attention scores are q . k (a product), the softmax is exp, a sum, 1 / Z and a product
(with a shift c common to s and r, so nothing overflows), the value mixing is p . v and the
LayerNorm is a centring, x^2, v^(-1/2) and a product. Nothing is held constant, so the
input relevance R_i = M_(x_i) (s_i - r_i) sums to m(s) - m(r) up to float rounding (tested:
exact in float64 on every network the LRP supports; ~1e-6 of the margin's scale in float32),
and a feature at its reference value gets no relevance. The secants are what distinguish it
from integrated gradients (which average the gradient along the path): both are complete,
they differ where the network bends between r and s.

The weights are read from an ``LRPNet`` snapshot; the passes are numpy (float32 by
default, the snapshot's dtype).
"""

from __future__ import annotations

import numpy as np

from .lrp import LRPNet, dot_keys, mix_tokens, token_dot
from .reference import MarginAttribution, median_reference

# below this |z(s) - z(r)| a secant is replaced by the derivative at the midpoint (error ~ dz^2)
TINY = 1e-6


def _mid(a, b):
    return 0.5 * (a + b)


def _relu_secant(zs, zr):
    """d max(z, 0) / dz between z(r) and z(s): 1 or 0 unless the sign changes."""
    dz = zs - zr
    ok = np.abs(dz) > TINY
    dy = np.maximum(zs, 0) - np.maximum(zr, 0)
    return np.where(ok, dy / np.where(ok, dz, 1), (_mid(zs, zr) > 0).astype(zs.dtype))


def _exp_secant(zs, zr, er):
    """(exp(z(s)) - exp(z(r))) / (z(s) - z(r)) = exp(z(r)) expm1(dz) / dz (er = exp(z(r)))."""
    dz = zs - zr
    ok = np.abs(dz) > TINY
    return er * np.where(ok, np.expm1(dz) / np.where(ok, dz, 1), 1 + 0.5 * dz)


class _Fwd:
    """The forward pass with what the multipliers need (numpy)."""

    def __init__(self, net: LRPNet, x: np.ndarray):
        self.net = net
        if net.kind == "mlp":
            self.head = self._mlp(x)
            return
        B = x.shape[0]
        w = net.w_tok.n
        if net.token_size == 1:
            e = x[:, :, None] * w + net.b_tok.n
        else:
            e = (x[:, :, None] * w).reshape(B, net.n_tokens, net.token_size, -1).sum(axis=2) + net.b_tok.n
        h = e if net.cls.n is None else np.concatenate([np.broadcast_to(net.cls.n, (B, 1, e.shape[-1])), e], axis=1)
        last = len(net.blocks) - 1
        self.blocks = []
        for i, blk in enumerate(net.blocks):
            h, st = self._block(blk, h, i == last)
            self.blocks.append(st)
        self.final = self._ln(net.final_ln, h[:, 0])
        self.head = self._mlp(self.final["y"])

    @property
    def q(self):
        return self.head[-1]["y"]

    def _mlp(self, h):
        out = []
        for layer in self.net.head:
            if layer == "relu":
                out.append({"relu": h})
                h = np.maximum(h, 0)
            else:
                h = layer(h)
                out.append({"y": h})
        out.append({"y": h})
        return out

    @staticmethod
    def _ln(ln, x):
        if ln.identity:
            return {"y": x, "identity": True}
        xc = x - x.mean(axis=-1, keepdims=True)
        v = (xc * xc).mean(axis=-1, keepdims=True) + ln.eps
        inv = v**-0.5
        y = xc * inv
        if ln.gamma.n is not None:
            y = y * ln.gamma.n
        if ln.beta.n is not None:
            y = y + ln.beta.n
        return {"y": y, "xc": xc, "v": v, "inv": inv, "identity": False}

    def _attn(self, blk, x, cls_only: bool):
        B, T, _ = x.shape
        H, dk = blk.H, blk.dk
        k = blk.k(x).reshape(B, T, H, dk)
        v = blk.v(x).reshape(B, T, H, dk)
        if cls_only:
            q = blk.q(x[:, 0]).reshape(B, 1, H, dk)
            s = dot_keys(k, q) * blk.scale  # (B, T, H)
            p = np.exp(s - s.max(axis=1, keepdims=True))
            p /= p.sum(axis=1, keepdims=True)
            c = mix_tokens(p, v).reshape(B, 1, H * dk)
        else:
            q = blk.q(x).reshape(B, T, H, dk).transpose(0, 2, 1, 3)  # (B, H, T, dk)
            k = k.transpose(0, 2, 1, 3)
            v = v.transpose(0, 2, 1, 3)
            s = (q @ k.transpose(0, 1, 3, 2)) * blk.scale  # (B, H, Tq, Tk)
            p = np.exp(s - s.max(axis=-1, keepdims=True))
            p /= p.sum(axis=-1, keepdims=True)
            c = (p @ v).transpose(0, 2, 1, 3).reshape(B, T, H * dk)
        return blk.o(c), {"q": q, "k": k, "v": v, "s": s, "p": p}

    def _block(self, blk, x, cls_only: bool):
        res = x[:, :1] if cls_only else x
        st = {}
        if blk.pre_ln:
            st["ln1"] = self._ln(blk.ln1, x)
            a, st["att"] = self._attn(blk, st["ln1"]["y"], cls_only)
            x1 = res + a
            st["ln2"] = self._ln(blk.ln2, x1)
            st["z1"] = blk.ff1(st["ln2"]["y"])
            return x1 + blk.ff2(np.maximum(st["z1"], 0)), st
        a, st["att"] = self._attn(blk, x, cls_only)
        st["ln1"] = self._ln(blk.ln1, res + a)
        x1 = st["ln1"]["y"]
        st["z1"] = blk.ff1(x1)
        st["ln2"] = self._ln(blk.ln2, x1 + blk.ff2(np.maximum(st["z1"], 0)))
        return st["ln2"]["y"], st


def _ln_back(ln, m, s: dict, r: dict):
    """Multipliers through y = gamma (x - mean x) (var + eps)^(-1/2) + beta."""
    if s["identity"]:
        return m
    if ln.gamma.n is not None:
        m = m * ln.gamma.n
    m_xc = m * _mid(s["inv"], r["inv"])  # the product xc * inv
    m_inv = (m * _mid(s["xc"], r["xc"])).sum(axis=-1, keepdims=True)
    rs, rr = np.sqrt(s["v"]), np.sqrt(r["v"])
    m_v = m_inv * (-s["inv"] * r["inv"] / (rs + rr))  # the secant of v^(-1/2)
    m_xc = m_xc + m_v * (s["xc"] + r["xc"]) / s["xc"].shape[-1]  # v = mean(xc^2) + eps
    return m_xc - m_xc.mean(axis=-1, keepdims=True)


def _softmax_back(m_p, s: dict, r: dict, axis: int):
    """Multipliers from p = softmax(scores) to the scores: e = exp(scores - c) with c common to
    the two passes, Z = sum e, p = e * (1 / Z)."""
    c = np.maximum(s["s"].max(axis=axis, keepdims=True), r["s"].max(axis=axis, keepdims=True))
    es, er = np.exp(s["s"] - c), np.exp(r["s"] - c)
    zs, zr = es.sum(axis=axis, keepdims=True), er.sum(axis=axis, keepdims=True)
    m_e = m_p * _mid(1 / zs, 1 / zr)
    m_w = (m_p * _mid(es, er)).sum(axis=axis, keepdims=True)
    m_e = m_e + m_w * (-1 / (zs * zr))  # Z = sum e; 1 / Z has the secant -1 / (Z(s) Z(r))
    return m_e * _exp_secant(s["s"], r["s"], er)


def _attn_back(blk, m_a, s: dict, r: dict, cls_only: bool):
    B = m_a.shape[0]
    H, dk, sc = blk.H, blk.dk, blk.scale
    m_c = m_a @ blk.o.w.n
    if cls_only:  # q (B, 1, H, dk), k, v (B, T, H, dk), s, p (B, T, H)
        T = s["k"].shape[1]
        m_c = m_c.reshape(B, 1, H, dk)
        m_v = m_c * _mid(s["p"], r["p"])[..., None]
        m_p = dot_keys(np.broadcast_to(_mid(s["v"], r["v"]), (B, T, H, dk)), m_c)
        m_s = _softmax_back(m_p, s, r, axis=1) * sc
        m_q = mix_tokens(m_s, np.broadcast_to(_mid(s["k"], r["k"]), (B, T, H, dk)))  # (B, H, dk)
        m_k = m_s[..., None] * _mid(s["q"], r["q"])
        m_x = m_v.reshape(B, T, H * dk) @ blk.v.w.n + m_k.reshape(B, T, H * dk) @ blk.k.w.n
        m_x[:, 0] += m_q.reshape(B, H * dk) @ blk.q.w.n
        return m_x
    T = s["k"].shape[2]  # q, k, v (B, H, T, dk), s, p (B, H, Tq, Tk)
    m_c = m_c.reshape(B, T, H, dk).transpose(0, 2, 1, 3)
    m_v = _mid(s["p"], r["p"]).transpose(0, 1, 3, 2) @ m_c
    m_p = m_c @ _mid(s["v"], r["v"]).transpose(0, 1, 3, 2)
    m_s = _softmax_back(m_p, s, r, axis=-1) * sc
    m_q = m_s @ _mid(s["k"], r["k"])
    m_k = m_s.transpose(0, 1, 3, 2) @ _mid(s["q"], r["q"])
    flat = lambda t: t.transpose(0, 2, 1, 3).reshape(B, T, H * dk)  # noqa: E731
    return flat(m_v) @ blk.v.w.n + flat(m_k) @ blk.k.w.n + flat(m_q) @ blk.q.w.n


def _ff_back(blk, m, s: dict, r: dict):
    m_h = m @ blk.ff2.w.n
    return (m_h * _relu_secant(s["z1"], r["z1"])) @ blk.ff1.w.n


def _block_back(blk, m_out, s: dict, r: dict, cls_only: bool):
    if blk.pre_ln:  # out = x1 + FF(LN2(x1)),  x1 = res + MHA(LN1(x))
        m_x1 = m_out + _ln_back(blk.ln2, _ff_back(blk, m_out, s, r), s["ln2"], r["ln2"])
        m_x = _ln_back(blk.ln1, _attn_back(blk, m_x1, s["att"], r["att"], cls_only), s["ln1"], r["ln1"])
    else:  # out = LN2(x1 + FF(x1)),  x1 = LN1(res + MHA(x))
        m_s2 = _ln_back(blk.ln2, m_out, s["ln2"], r["ln2"])
        m_x1 = _ln_back(blk.ln1, m_s2 + _ff_back(blk, m_s2, s, r), s["ln1"], r["ln1"])
        m_x = _attn_back(blk, m_x1, s["att"], r["att"], cls_only)
    if cls_only:
        m_x[:, :1] += m_x1
    else:
        m_x += m_x1
    return m_x


def _mlp_back(layers, m, s: list, r: list):
    for i in range(len(layers) - 1, -1, -1):
        layer = layers[i]
        if layer == "relu":
            m = m * _relu_secant(s[i]["relu"], r[i]["relu"])
        else:
            m = m @ layer.w.n
    return m


class CompleteAttribution:
    """DeepLIFT of the margin m = Q(., a) - Q(., b) against a reference (see the module docstring)."""

    def __init__(self, net: LRPNet, reference: np.ndarray, *, n_clinical: int):
        self.net = net
        self.reference = np.asarray(reference, dtype=net.dtype).reshape(-1)
        self.n_clinical = int(n_clinical)
        self._ref_fwd = None  # the reference's pass, when it is the same for every state

    @classmethod
    def from_featurizer(cls, net: LRPNet, featurizer) -> "CompleteAttribution":
        """Reference = the training median patient (clinical columns; one-hot columns per state)."""
        return cls(net, median_reference(featurizer), n_clinical=len(featurizer.features))

    def _references(self, x: np.ndarray):
        if x.shape[1] == self.n_clinical:  # the same reference for every state: one pass, broadcast
            if self._ref_fwd is None:
                self._ref_fwd = _Fwd(self.net, self.reference[None, :])
            return self.reference[None, :], self._ref_fwd
        r = np.broadcast_to(self.reference, x.shape).copy()
        r[:, self.n_clinical :] = x[:, self.n_clinical :]
        return r, _Fwd(self.net, r)

    def __call__(self, x, a, b) -> MarginAttribution:
        """Attribution of m(s) - m(r) for states ``x`` (B, F, scaled), actions ``a`` and ``b`` (B,),
        ``LRPNet.NUMPY_CHUNK`` states at a time (as the LRP passes)."""
        x = self.net._x(x)
        B = x.shape[0]
        a = np.asarray(a, dtype=np.int64).reshape(B)
        b = np.asarray(b, dtype=np.int64).reshape(B)
        n = self.net.NUMPY_CHUNK
        if B <= n:
            return self._attribute(x, a, b)
        parts = [self._attribute(x[i : i + n], a[i : i + n], b[i : i + n]) for i in range(0, B, n)]
        return MarginAttribution(*(np.concatenate([getattr(p, f) for p in parts])
                                   for f in ("relevance", "target", "margin", "reference_margin")))

    def _attribute(self, x, a, b) -> MarginAttribution:
        net = self.net
        B = x.shape[0]
        rows = np.arange(B)
        r, fr = self._references(x)
        fs = _Fwd(net, x)
        qs, qr = fs.q, np.broadcast_to(fr.q, fs.q.shape)
        m = np.zeros_like(qs)
        m[rows, a] += 1
        m[rows, b] -= 1
        ms, mr = qs[rows, a] - qs[rows, b], qr[rows, a] - qr[rows, b]
        g = _mlp_back(net.head, m, fs.head, fr.head)
        if net.kind == "attention":
            g = _ln_back(net.final_ln, g, fs.final, fr.final)[:, None, :]
            last = len(net.blocks) - 1
            for i in range(last, -1, -1):
                g = _block_back(net.blocks[i], g, fs.blocks[i], fr.blocks[i], i == last)
            g_tok = g[:, net.n_prefix :]  # (B, n_tokens, d); the [CLS] token is the same in both passes
            if net.token_size > 1:
                g_tok = np.repeat(g_tok, net.token_size, axis=1)
            g = token_dot(g_tok, net.w_tok.n)
        return MarginAttribution(g * (x - r), ms - mr, ms, mr)
