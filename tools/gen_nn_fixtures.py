#!/usr/bin/env python3
"""Generate golden fixtures for pprl's hand-written NN layers.

Each case is built from torch.nn modules (float32, CPU) with a fixed seed and
written to tests/data/nn/<case>.safetensors. Gradient cases contain:
    inputs, parameters (before backward), "output", "grad_output",
    "grad_input", "grad.<param name>", and "__metadata__" with scalar settings.

Usage (from the repository root):
    /usr/bin/python3 tools/gen_nn_fixtures.py            # write + verify
    /usr/bin/python3 tools/gen_nn_fixtures.py --out DIR  # other output folder
"""

import argparse
import math
import os
import sys
import zlib

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402

torch.set_num_threads(1)
torch.set_default_dtype(torch.float32)

CASES = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def seed_for(name):
    """Stable per-case seed, independent of case order."""
    seed = zlib.crc32(name.encode("utf-8")) & 0x7FFFFFFF
    torch.manual_seed(seed)
    return seed


def randomize_affine(norm):
    with torch.no_grad():
        norm.weight.copy_(1.0 + 0.1 * torch.randn_like(norm.weight))
        norm.bias.copy_(0.1 * torch.randn_like(norm.bias))


def grad_case(module, inputs, forward, input_name="input", extra=None):
    """Run forward/backward; return the tensor dict.

    inputs: dict name -> tensor; inputs[input_name] gets requires_grad.
    forward: callable(x) -> output, where x is the differentiable input.
    """
    params = {n: p.detach().clone() for n, p in module.named_parameters()}
    x = inputs[input_name].detach().clone().requires_grad_(True)
    out = forward(x)
    assert torch.isfinite(out).all(), "non-finite output"
    grad_output = torch.randn(out.shape)
    module.zero_grad(set_to_none=True)
    out.backward(grad_output)
    t = {}
    t.update(inputs)
    t.update(params)
    t["output"] = out.detach().clone()
    t["grad_output"] = grad_output
    t["grad_input"] = x.grad.detach().clone()
    for n, p in module.named_parameters():
        assert p.grad is not None, f"no grad for {n}"
        t["grad." + n] = p.grad.detach().clone()
    if extra:
        t.update(extra)
    return t


# --------------------------------------------------------------------------- #
# Linear / norms
# --------------------------------------------------------------------------- #

@case
def linear():
    m = nn.Linear(7, 5)
    x = torch.randn(4, 7)
    return grad_case(m, {"input": x}, m), {"in_features": 7, "out_features": 5, "bias": "true"}


@case
def linear_nobias():
    m = nn.Linear(7, 5, bias=False)
    x = torch.randn(4, 7)
    return grad_case(m, {"input": x}, m), {"in_features": 7, "out_features": 5, "bias": "false"}


@case
def layernorm():
    m = nn.LayerNorm(6, eps=1e-5)
    randomize_affine(m)
    x = torch.randn(5, 6)
    return grad_case(m, {"input": x}, m), {"normalized_shape": 6, "eps": m.eps}


def _bn_with_random_stats():
    m = nn.BatchNorm1d(4, eps=1e-5, momentum=0.1)
    randomize_affine(m)
    with torch.no_grad():
        m.running_mean.copy_(0.1 * torch.randn(4))
        m.running_var.copy_(1.0 + 0.2 * torch.rand(4))
    return m


@case
def batchnorm_train():
    m = _bn_with_random_stats()
    m.train()
    x = torch.randn(10, 4)
    rm0 = m.running_mean.clone()
    rv0 = m.running_var.clone()
    t = grad_case(m, {"input": x}, m)
    t["running_mean_before"] = rm0
    t["running_var_before"] = rv0
    t["running_mean_after"] = m.running_mean.clone()
    t["running_var_after"] = m.running_var.clone()
    meta = {"num_features": 4, "eps": m.eps, "momentum": m.momentum, "mode": "train",
            "running_var_update": "unbiased batch variance (N/(N-1))"}
    return t, meta


@case
def batchnorm_eval():
    m = _bn_with_random_stats()
    m.eval()
    x = torch.randn(10, 4)
    t = grad_case(m, {"input": x}, m)
    t["running_mean"] = m.running_mean.clone()
    t["running_var"] = m.running_var.clone()
    return t, {"num_features": 4, "eps": m.eps, "momentum": m.momentum, "mode": "eval"}


# --------------------------------------------------------------------------- #
# Activations
# --------------------------------------------------------------------------- #

def _activation_input():
    x = (2.0 * torch.randn(64)).clamp(-4.0, 4.0)
    x[0] = 0.0
    x[17] = 0.0
    x[40] = 0.0
    x[5] = -4.0
    x[6] = 4.0
    x[7] = -1e-3
    x[8] = 1e-3
    return x


def _activation_case(m, meta):
    x = _activation_input()
    return grad_case(m, {"input": x}, m), meta


@case
def relu():
    return _activation_case(nn.ReLU(), {"grad_at_zero": "0"})


@case
def gelu():
    return _activation_case(nn.GELU(approximate="none"), {"approximate": "none"})


@case
def elu():
    return _activation_case(nn.ELU(alpha=1.0), {"alpha": 1.0})


@case
def tanh():
    return _activation_case(nn.Tanh(), {})


# --------------------------------------------------------------------------- #
# Attention
# --------------------------------------------------------------------------- #

D, HEADS, MLP_HIDDEN = 12, 3, 36


def _make_masks(batch=2, tokens=5, heads=HEADS):
    """key_padding_mask [B,T] and attn_mask [B*heads,T,T]; True = masked."""
    kpm = torch.zeros(batch, tokens, dtype=torch.bool)
    kpm[1, -2:] = True  # sample 1: last two tokens are padding
    causal = torch.ones(tokens, tokens, dtype=torch.bool).triu(diagonal=1)
    per_sample = causal.unsqueeze(0).repeat(batch, 1, 1)
    # sample 0: additionally mask random key columns (never the diagonal)
    cols = torch.rand(tokens) < 0.5
    col_mask = cols.unsqueeze(0).expand(tokens, tokens).clone()
    col_mask.fill_diagonal_(False)
    per_sample[0] |= col_mask
    attn_mask = per_sample.repeat_interleave(heads, dim=0)
    # no query row may be fully masked (attn_mask OR key padding)
    combined = attn_mask.view(batch, heads, tokens, tokens) | kpm.view(batch, 1, 1, tokens)
    assert not combined.all(dim=-1).any(), "fully masked query row"
    assert not attn_mask.view(batch, heads, tokens, tokens).diagonal(dim1=-2, dim2=-1).any()
    return kpm, attn_mask


def _mha():
    return nn.MultiheadAttention(embed_dim=D, num_heads=HEADS, bias=True,
                                 batch_first=True, dropout=0.0)


MASK_META = {"mask_convention": "True = masked (may not attend / ignored)",
             "attn_mask_layout": "[B*heads,T,T], sample-major (repeat_interleave(heads, dim=0))",
             "mask_combination": "attn_mask OR key_padding_mask[b] broadcast over queries"}


def _mha_meta():
    return {"embed_dim": D, "heads": HEADS, "head_dim": D // HEADS, "bias": "true",
            "batch_first": "true", "dropout": 0.0, "scale": "1/sqrt(head_dim)",
            "in_proj_layout": "rows [0,D)=q, [D,2D)=k, [2D,3D)=v"}


@case
def mha_masked():
    m = _mha()
    x = torch.randn(2, 5, D)
    kpm, am = _make_masks()

    def fwd(h):
        return m(h, h, h, key_padding_mask=kpm, attn_mask=am, need_weights=False)[0]

    t = grad_case(m, {"input": x, "key_padding_mask": kpm, "attn_mask": am}, fwd)
    meta = _mha_meta()
    meta.update(MASK_META)
    return t, meta


@case
def mha_plain():
    m = _mha()
    x = torch.randn(3, 4, D)

    def fwd(h):
        return m(h, h, h, need_weights=False)[0]

    return grad_case(m, {"input": x}, fwd), _mha_meta()


class _Mlp(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(D, MLP_HIDDEN)
        self.act = nn.GELU(approximate="none")
        self.fc2 = nn.Linear(MLP_HIDDEN, D)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self, prenorm):
        super().__init__()
        self.prenorm = prenorm
        self.norm1 = nn.LayerNorm(D, eps=1e-5)
        self.attn = _mha()
        self.norm2 = nn.LayerNorm(D, eps=1e-5)
        self.mlp = _Mlp()
        randomize_affine(self.norm1)
        randomize_affine(self.norm2)

    def forward(self, x, kpm, am):
        if self.prenorm:
            h = self.norm1(x)
            y = x + self.attn(h, h, h, key_padding_mask=kpm, attn_mask=am, need_weights=False)[0]
            return y + self.mlp(self.norm2(y))
        h = self.norm1(x)
        h = h + self.attn(h, h, h, key_padding_mask=kpm, attn_mask=am, need_weights=False)[0]
        h2 = self.norm2(h)
        return h2 + self.mlp(h2)


def _block_case(prenorm):
    m = _Block(prenorm)
    x = torch.randn(2, 5, D)
    kpm, am = _make_masks()
    t = grad_case(m, {"input": x, "key_padding_mask": kpm, "attn_mask": am},
                  lambda h: m(h, kpm, am))
    meta = {"embed_dim": D, "heads": HEADS, "mlp_hidden": MLP_HIDDEN, "mlp_ratio": 3,
            "activation": "gelu_exact", "ln_eps": 1e-5, "dropout": 0.0}
    meta["formula"] = ("y = x + MHA(LN1(x)); out = y + fc2(GELU(fc1(LN2(y))))" if prenorm else
                       "h = LN1(x); h = h + MHA(h); h2 = LN2(h); out = h2 + fc2(GELU(fc1(h2)))")
    meta.update(MASK_META)
    return t, meta


@case
def block_ref():
    return _block_case(prenorm=False)


@case
def block_prenorm():
    return _block_case(prenorm=True)


# --------------------------------------------------------------------------- #
# Pooling / embeddings / tokenizer
# --------------------------------------------------------------------------- #

class _SeqPool(nn.Module):
    def __init__(self):
        super().__init__()
        self.norm = nn.LayerNorm(D, eps=1e-5)
        self.attention = nn.Linear(D, 1)
        randomize_affine(self.norm)

    def forward(self, x):  # [B,G,D] -> [B,D]
        z = self.norm(x)
        a = torch.softmax(self.attention(z), dim=1)  # softmax over tokens
        return (a * z).sum(dim=1)


@case
def seqpool():
    m = _SeqPool()
    x = torch.randn(3, 5, D)
    return grad_case(m, {"input": x}, m), {"embed_dim": D, "ln_eps": 1e-5,
                                           "softmax_dim": "tokens (dim 1)"}


@case
def maxpool_groups():
    groups, rows, cols = 3, 4, 6
    # distinct values (a random permutation of a grid) -> no ties
    vals = (torch.randperm(groups * rows * cols).to(torch.float32) - 35.5) / 8.0
    x = vals.view(groups * rows, cols)
    m = nn.Module()  # no parameters
    t = grad_case(m, {"input": x}, lambda h: h.view(groups, rows, cols).amax(dim=1))
    return t, {"groups": groups, "rows_per_group": rows}


@case
def sincos_pe():
    F, NF, T = 128, 64, 10000.0
    p = torch.rand(2, 7, 3) * 2.0 - 1.0
    p64 = p.to(torch.float64).numpy()
    k = np.arange(NF, dtype=np.float64)
    omega = T ** (-k / NF)  # == 1 / T ** (2k / F)
    u = 2.0 * math.pi * p64  # [2,7,3]
    arg = u[..., :, None] * omega  # [2,7,3,64]
    out = np.empty(p64.shape[:-1] + (3 * F,), dtype=np.float64)
    for c in range(3):
        for kk in range(NF):
            d = 2 * (NF * c + kk)
            out[..., d] = np.sin(arg[..., c, kk])
            out[..., d + 1] = np.cos(arg[..., c, kk])
    out = torch.from_numpy(out.astype(np.float32))
    t = {"input": p, "output": out}
    meta = {"features_per_coord": F, "num_freqs": NF, "temperature": T,
            "formula": "omega_k = T^(-k/64), u_c = 2*pi*p_c; out[2*(64c+k)] = sin(u_c*omega_k), "
                       "out[2*(64c+k)+1] = cos(u_c*omega_k); computed in float64"}
    return t, meta


class _MlpTokenizer(nn.Module):
    """PyG-style MLP([6, 16, 8]) with batch norm, ReLU, plain last layer."""

    def __init__(self):
        super().__init__()
        self.lins = nn.ModuleList([nn.Linear(6, 16), nn.Linear(16, 8)])
        self.norms = nn.ModuleList([nn.BatchNorm1d(16, eps=1e-5, momentum=0.1)])
        randomize_affine(self.norms[0])

    def forward(self, x):
        x = self.lins[0](x)
        x = self.norms[0](x)
        x = torch.relu(x)
        return self.lins[1](x)


@case
def mlp_tokenizer1():
    m = _MlpTokenizer()
    m.train()
    x = torch.randn(20, 6)
    t = grad_case(m, {"input": x}, m)
    t["norms.0.running_mean_after"] = m.norms[0].running_mean.clone()
    t["norms.0.running_var_after"] = m.norms[0].running_var.clone()
    meta = {"channels": "6,16,8", "norm": "batch_norm (train)", "bn_eps": 1e-5,
            "bn_momentum": 0.1, "act": "relu", "plain_last": "true",
            "initial_running_stats": "mean 0, var 1"}
    return t, meta


# --------------------------------------------------------------------------- #
# Optimiser / gradient clipping
# --------------------------------------------------------------------------- #

def _three_steps(make_optimizer):
    """Three steps of an optimiser on one parameter of 10 values and random gradients: the tensors
    param, grad_step1..3, param_step1..3, and the optimiser and parameter (for their state)."""
    p0 = torch.randn(10)
    grads = [torch.randn(10) for _ in range(3)]
    p = p0.clone().requires_grad_(True)
    opt = make_optimizer([p])
    t = {"param": p0}
    for i, g in enumerate(grads, start=1):
        t[f"grad_step{i}"] = g.clone()
    for i, g in enumerate(grads, start=1):
        p.grad = g.clone()
        opt.step()
        t[f"param_step{i}"] = p.detach().clone()
    return t, opt, p


def _adam_case(weight_decay):
    lr, b1, b2, eps = 1e-3, 0.9, 0.999, 1e-8
    t, opt, p = _three_steps(lambda ps: torch.optim.Adam(ps, lr=lr, betas=(b1, b2), eps=eps, weight_decay=weight_decay,
                                                         amsgrad=False, foreach=False))
    st = opt.state[p]
    t["exp_avg_step3"] = st["exp_avg"].clone()
    t["exp_avg_sq_step3"] = st["exp_avg_sq"].clone()
    meta = {"lr": lr, "beta1": b1, "beta2": b2, "eps": eps, "weight_decay": weight_decay,
            "steps": 3, "weight_decay_style": "L2 (grad += wd * param)"}
    return t, meta


@case
def adam():
    return _adam_case(0.0)


@case
def adam_wd():
    return _adam_case(0.01)


@case
def sgd_momentum():
    # torch.optim.SGD with momentum 0.9 and L2 weight decay 0.01 (no dampening, no Nesterov), 3 steps
    lr, momentum, wd = 1e-2, 0.9, 0.01
    t, opt, p = _three_steps(lambda ps: torch.optim.SGD(ps, lr=lr, momentum=momentum, weight_decay=wd, foreach=False))
    t["momentum_buffer_step3"] = opt.state[p]["momentum_buffer"].clone()
    return t, {"lr": lr, "momentum": momentum, "weight_decay": wd, "steps": 3}


@case
def clip_grad():
    max_norm = 1.5
    shapes = {"g0": (5,), "g1": (3, 4), "g2": (7,)}
    ps = []
    t = {}
    for n, s in shapes.items():
        g = torch.randn(*s)
        t[n] = g.clone()
        q = torch.zeros(*s, requires_grad=True)
        q.grad = g.clone()
        ps.append((n, q))
    total = torch.nn.utils.clip_grad_norm_([q for _, q in ps], max_norm=max_norm, norm_type=2.0)
    assert total.item() > max_norm, "fixture should actually clip"
    for n, q in ps:
        t[n + "_clipped"] = q.grad.detach().clone()
    t["total_norm"] = total.detach().reshape(1).clone()
    meta = {"max_norm": max_norm, "norm_type": 2.0, "eps": 1e-6,
            "formula": "coef = min(1, max_norm / (total_norm + 1e-6)); g *= coef"}
    return t, meta


# --------------------------------------------------------------------------- #
# Independent cross-checks (float64 numpy re-implementations of key semantics)
# --------------------------------------------------------------------------- #

def _np_ln(x, w, b, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def _np_mha(x, t, prefix="", kpm=None, am=None):
    f = lambda n: t[prefix + n].astype(np.float64)  # noqa: E731
    B, T, E = x.shape
    H = HEADS
    hd = E // H
    qkv = x @ f("in_proj_weight").T + f("in_proj_bias")
    q, k, v = qkv[..., :E], qkv[..., E:2 * E], qkv[..., 2 * E:]
    split = lambda a: a.reshape(B, T, H, hd).transpose(0, 2, 1, 3)  # noqa: E731
    q, k, v = split(q), split(k), split(v)
    s = q @ k.transpose(0, 1, 3, 2) / math.sqrt(hd)  # [B,H,T,T]
    mask = np.zeros((B, H, T, T), dtype=bool)
    if am is not None:
        mask |= am.reshape(B, H, T, T)
    if kpm is not None:
        mask |= kpm[:, None, None, :]
    s = np.where(mask, -np.inf, s)
    s = s - s.max(-1, keepdims=True)
    a = np.exp(s)
    a /= a.sum(-1, keepdims=True)
    o = (a @ v).transpose(0, 2, 1, 3).reshape(B, T, E)
    return o @ f("out_proj.weight").T + f("out_proj.bias")


def _np_gelu(x):
    from math import erf
    return 0.5 * x * (1.0 + np.vectorize(erf)(x / math.sqrt(2.0)))


def cross_check(name, t):
    """Return max abs deviation of a float64 re-implementation (or None)."""
    g = lambda n: t[n].astype(np.float64)  # noqa: E731
    if name in ("mha_masked", "mha_plain"):
        ref = _np_mha(g("input"), t, kpm=t.get("key_padding_mask"), am=t.get("attn_mask"))
    elif name in ("block_ref", "block_prenorm"):
        x = g("input")
        ln1 = lambda a: _np_ln(a, g("norm1.weight"), g("norm1.bias"))  # noqa: E731
        ln2 = lambda a: _np_ln(a, g("norm2.weight"), g("norm2.bias"))  # noqa: E731
        mlp = lambda a: _np_gelu(a @ g("mlp.fc1.weight").T + g("mlp.fc1.bias")) \
            @ g("mlp.fc2.weight").T + g("mlp.fc2.bias")  # noqa: E731
        mha = lambda a: _np_mha(a, t, "attn.", t["key_padding_mask"], t["attn_mask"])  # noqa
        if name == "block_prenorm":
            y = x + mha(ln1(x))
            ref = y + mlp(ln2(y))
        else:
            h = ln1(x)
            h = h + mha(h)
            h2 = ln2(h)
            ref = h2 + mlp(h2)
    elif name == "seqpool":
        z = _np_ln(g("input"), g("norm.weight"), g("norm.bias"))
        logits = z @ g("attention.weight").T + g("attention.bias")  # [B,G,1]
        a = np.exp(logits - logits.max(1, keepdims=True))
        a /= a.sum(1, keepdims=True)
        ref = (a * z).sum(1)
    elif name == "batchnorm_train":
        x = g("input")
        mu, var = x.mean(0), x.var(0)
        ref = (x - mu) / np.sqrt(var + 1e-5) * g("weight") + g("bias")
        n = x.shape[0]
        rm = 0.9 * g("running_mean_before") + 0.1 * mu
        rv = 0.9 * g("running_var_before") + 0.1 * var * n / (n - 1)
        return max(np.abs(ref - g("output")).max(), np.abs(rm - g("running_mean_after")).max(),
                   np.abs(rv - g("running_var_after")).max())
    elif name == "maxpool_groups":
        x = g("input").reshape(3, 4, 6)
        ref = x.max(1)
        gi = (x == ref[:, None, :]) * g("grad_output")[:, None, :]
        return max(np.abs(ref - g("output")).max(),
                   np.abs(gi.reshape(12, 6) - g("grad_input")).max())
    elif name in ("adam", "adam_wd"):
        lr, b1, b2, eps = 1e-3, 0.9, 0.999, 1e-8
        wd = 0.01 if name == "adam_wd" else 0.0
        p, m, v = g("param"), 0.0, 0.0
        dev = 0.0
        for i in (1, 2, 3):
            gr = g(f"grad_step{i}") + wd * p
            m = b1 * m + (1 - b1) * gr
            v = b2 * v + (1 - b2) * gr * gr
            mhat, vhat = m / (1 - b1 ** i), v / (1 - b2 ** i)
            p = p - lr * mhat / (np.sqrt(vhat) + eps)
            dev = max(dev, np.abs(p - g(f"param_step{i}")).max())
        return dev
    elif name == "sgd_momentum":
        p, buf, dev = g("param"), None, 0.0
        for i in (1, 2, 3):
            gr = g(f"grad_step{i}") + 0.01 * p
            buf = gr if buf is None else 0.9 * buf + gr
            p = p - 1e-2 * buf
            dev = max(dev, np.abs(p - g(f"param_step{i}")).max())
        return dev
    elif name == "clip_grad":
        gs = [g("g0"), g("g1"), g("g2")]
        tn = math.sqrt(sum((a * a).sum() for a in gs))
        coef = min(1.0, 1.5 / (tn + 1e-6))
        return max([abs(tn - g("total_norm")[0])] +
                   [np.abs(a * coef - g(f"g{i}_clipped")).max() for i, a in enumerate(gs)])
    else:
        return None
    return np.abs(ref - g("output")).max()


# --------------------------------------------------------------------------- #

def verify(path, tensors, metadata):
    loaded, meta = safetensors_io.load_with_metadata(path)
    assert list(loaded.keys()) == list(tensors.keys()), (path, loaded.keys())
    assert meta == {k: str(v) for k, v in metadata.items()}, path
    for n, v in tensors.items():
        ref = v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
        got = loaded[n]
        assert got.dtype == ref.dtype, (path, n, got.dtype, ref.dtype)
        assert got.shape == ref.shape, (path, n, got.shape, ref.shape)
        assert np.array_equal(got, ref), (path, n)
        if got.dtype.kind == "f":
            assert np.isfinite(got).all(), (path, n)
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
    assert (8 + n) % 8 == 0
    return loaded


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default=os.path.join(root, "tests", "data", "nn"))
    ap.add_argument("cases", nargs="*", help="subset of cases (default: all)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    names = args.cases or list(CASES)
    for name in names:
        seed = seed_for(name)
        tensors, metadata = CASES[name]()
        for n, v in tensors.items():
            if v.dtype.is_floating_point:
                assert v.dtype == torch.float32, (name, n, v.dtype)
                assert torch.isfinite(v).all(), (name, n)
        metadata = dict(metadata)
        metadata["case"] = name
        metadata["seed"] = seed
        metadata["torch_version"] = torch.__version__
        metadata = {k: str(v) for k, v in metadata.items()}
        path = os.path.join(args.out, name + ".safetensors")
        safetensors_io.save(path, tensors, metadata)
        loaded = verify(path, tensors, metadata)
        dev = cross_check(name, loaded)
        if dev is not None:
            assert dev < 1e-4, f"{name}: float64 cross-check deviates by {dev}"
        print(f"{name:16s} {os.path.getsize(path):7d} B  tensors={len(tensors):2d}"
              + ("" if dev is None else f"  f64-check={dev:.2e}"))


if __name__ == "__main__":
    main()
