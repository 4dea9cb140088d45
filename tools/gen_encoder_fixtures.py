#!/usr/bin/env python3
"""Generate golden fixtures for pprl's whole PointPatchRL encoder (reference behaviour).

The reference encoder (docs/reference.md sections 1-4) is built from torch.nn
modules (float32, CPU) so that model.state_dict() uses the names the C++ side
uses (tokenizer.*, transformer_encoder.blocks.i.*, pooling.*, state_embedder.*).
Patching (FPS + kNN) is done deterministically in NumPy float64 outside
autograd, and the chosen global point indices are stored so the C++ side can
check that it picked the same patches.

Cases (tests/data/encoder/<case>.safetensors):
    colour    P = 6 (xyz + rgb), state 47, clouds of 800, 640, 700 points -> [3, 768]
    nocolour  P = 3 (xyz only), no state, clouds of 512, 800 points      -> [2, 384]

The parameters are NOT stored: every parameter is set to the closed form
deterministic_value(name, shape) below (also in the file metadata "weights"), which
the C++ test re-implements. BN running stats start at torch's defaults (mean 0, var 1).

Each file holds: "points" [sumN, P], "offsets" [B+1], "state" [B, S] (colour only),
BN running stats before the forward ("<bn>.running_mean/var", 0 and 1) and after it
("<bn>.running_mean_after/var_after"), the patching ("centres" [sumG],
"centre_offsets" [B+1], "groups" [sumG, 32], global point indices), "tokens"
[sumG, 384] (tokenizer output, before padding), "output" (train-mode forward),
"grad_output", the gradients after output.backward(grad_output) (see below),
"output_eval" (eval mode, running stats as they are after the train forward), and
"tokenizer.maxpool_{1,2}_argmax" / "_gap" (argmax point 0..31 per patch and channel
in the train forward, and the top-1 minus top-2 gap, for masking near-ties when
comparing gradients).

Gradients: a parameter with n <= 4096 elements is stored in full as "grad.<param>".
A larger one is stored as "grad_sample.<param>" F32 = the flattened (row-major)
gradient at the flat indices "grad_index.<param>" I64 = 0, s, 2s, ... < n with
s = n // 512, plus "grad_norm.<param>" F32 [1] (Frobenius norm) and
"grad_sum.<param>" F32 [1] (sum) of the full gradient, both computed in float64
from the float32 gradient.

For "colour" only, <out>/colour_state_dict.safetensors holds exactly model.state_dict()
as it is after the train-mode forward (what safetensors.torch.save_file(model.state_dict(),
path) stores): every entry under its state_dict key, in state_dict order, own dtype
and shape (F32; I64 0-d "<bn>.num_batches_tracked" = 1), BN running stats updated
(= the fixture's running_*_after), metadata {"format": "pt"}. It is read back
bit-exactly, loaded into a fresh Encoder(6, 47) with load_state_dict(strict=True),
and its eval-mode forward on the fixture's inputs must reproduce "output_eval"
bit-exactly.

Checks: parameter names and count (4,951,937 for P = 6, state 47), same patches
with float32 distances, no exact max-pool ties, finite tensors, a gradient for
every parameter, a float64 twin of the model (outputs, running stats, grads),
and a bit-exact read-back. PPRL_FIXTURE_DEBUG=1 prints per-parameter grad errors.

Usage (from the repository root):
    /usr/bin/python3 tools/gen_encoder_fixtures.py            # write + verify
    /usr/bin/python3 tools/gen_encoder_fixtures.py --out DIR  # other output folder
"""

import argparse
import copy
import math
import os
import sys
import zlib

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402
from gen_nn_fixtures import verify  # noqa: E402

torch.set_num_threads(1)
torch.set_default_dtype(torch.float32)

D, DEPTH, HEADS, MLP_RATIO = 384, 3, 6, 3
GROUP_SIZE = 32
RATIO = np.float32(1.0 / 16.0)
BN_EPS, BN_MOMENTUM, LN_EPS = 1e-5, 0.1, 1e-5
PE_TEMPERATURE = 10000.0
PAPER_PARAMS = 4951937  # P = 6, state 47 (docs/reference.md section 8.2)
GRAD_FULL_MAX = 4096  # gradients of parameters with more elements are sampled
GRAD_SAMPLES = 512  # stride s = n // GRAD_SAMPLES


# --------------------------------------------------------------------------- #
# Deterministic parameters (re-implemented by the C++ test)
# --------------------------------------------------------------------------- #

PHASE_MUL = 2654435769  # odd, ~2^32 / golden ratio; phase step per (i+1)^2 in units of 2*pi / 2^32

WEIGHTS_FORMULA = (
    "param NAME, shape S, n elements, flat row-major index i = 0..n-1: "
    "u = (crc32(utf8(NAME)) + 2654435769 * (i+1)^2) mod 2^32 (exact integer, e.g. uint32 wrap-around); "
    "s = sin(double(u) * (2*pi / 2^32)) (double; libm sin = C++ std::sin = Python math.sin); "
    "v = 1 + 0.1*s if NAME ends in '.weight' and len(S) == 1 (LayerNorm/BatchNorm weight); "
    "v = 0.1*s if NAME ends in 'bias' (all biases incl. in_proj_bias and LN/BN biases); "
    "v = (1/sqrt(S[1]))*s otherwise (2-D weights, fan_in = S[1]); all in double; "
    "value = float32(v) (round to nearest even)"
)


def deterministic_value(name, shape):
    """Closed-form float32 value of the parameter `name` with `shape` (the state_dict shape).

    For the element at flat row-major index i (0 <= i < n):
        u = (zlib.crc32(name.encode()) + 2654435769 * (i + 1)**2) % 2**32   # exact integer
        s = math.sin(u * (2 * math.pi / 2**32))      # double; one rounding in the product
        v = 1 + 0.1 * s                  1-D '.weight' (LayerNorm / BatchNorm weight)
        v = 0.1 * s                      any bias (incl. attn.in_proj_bias, LN/BN biases)
        v = (1 / math.sqrt(fan_in)) * s  2-D weight, fan_in = shape[1]
    in float64, and the stored value is float32(v) (round to nearest).

    In C++ (uint32_t wraps mod 2^32):
        uint32_t k = uint32_t(i + 1), u = crc32(name) + 2654435769u * (k * k);
        double s = std::sin(double(u) * (2.0 * M_PI / 4294967296.0));
    The phase is an exact integer, so FMA contraction (-march=native, GCC's default
    -ffp-contract=fast) cannot change it. A phase of the form 2*pi*h + c*(i+1) would
    make every 2-D weight rank 2 (W[r, j] = sin(alpha_r + beta_j)), and with c*(i+1)
    in floating point FMA changes some float32 values. Use math.sin here, not np.sin:
    NumPy's vectorised float64 sin is not libm's and differs in the last bit.
    """
    n = int(np.prod(shape, dtype=np.int64))
    crc = zlib.crc32(name.encode("utf-8"))
    step = 2 * math.pi / 2**32  # exact (power-of-two scaling of the double 2*pi)
    s = np.array([math.sin(float((crc + PHASE_MUL * (i + 1) * (i + 1)) % 2**32) * step) for i in range(n)],
                 dtype=np.float64)
    if name.endswith(".weight") and len(shape) == 1:
        v = 1.0 + 0.1 * s
    elif name.endswith("bias"):
        assert len(shape) == 1, (name, shape)
        v = 0.1 * s
    else:
        assert name.endswith("weight") and len(shape) == 2, (name, shape)
        v = (1.0 / math.sqrt(shape[1])) * s
    return v.astype(np.float32).reshape(tuple(shape))


# --------------------------------------------------------------------------- #
# Patching (NumPy, float64, deterministic)
# --------------------------------------------------------------------------- #

def num_centres(n):
    """G = ceil(float32(N) * float32(1/16)), as torch_cluster computes it."""
    return int(np.ceil(np.float32(n) * RATIO))


def _sqdist(xyz, c, dtype):
    d = xyz.astype(dtype) - xyz[c].astype(dtype)
    return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]


def fps(xyz, g, dtype=np.float64):
    """Farthest point sampling from index 0; argmax of the running min, lowest index on ties."""
    sel = [0]
    dmin = _sqdist(xyz, 0, dtype)
    for _ in range(1, g):
        j = int(np.argmax(dmin))  # first occurrence = lowest index on ties
        sel.append(j)
        dmin = np.minimum(dmin, _sqdist(xyz, j, dtype))
    return np.array(sel, dtype=np.int64)


def knn(xyz, centres, k, dtype=np.float64):
    """k nearest points of each centre by squared distance, ties by lower index.

    Returns ([G, k] local indices, smallest relative gap between the k-th and (k+1)-th distance).
    """
    idx = np.arange(len(xyz))
    out = np.empty((len(centres), k), dtype=np.int64)
    gap = np.inf
    for i, c in enumerate(centres):
        d = _sqdist(xyz, c, dtype)
        order = np.lexsort((idx, d))  # primary key d, secondary index (stable)
        out[i] = order[:k]
        assert order[0] == c, "centre is not its own first neighbour"
        if len(order) > k:
            gap = min(gap, (d[order[k]] - d[order[k - 1]]) / max(d[order[k]], 1e-300))
    return out, gap


def patching(points, offsets, cross_check=True):
    """Global indices of the centres and groups, per cloud, and a float32 robustness check.

    cross_check=False skips the check that float32 distances select the same centres and neighbours: a fixture
    must not hinge on a near-tie, but a timing peer (bench/torch_encoder.py) only needs a valid patching, and
    random clouds at batch 512 do contain near-ties (cloud 250 of its batch-512 input)."""
    centres, groups, centre_offsets = [], [], [0]
    min_gap = np.inf
    for b in range(len(offsets) - 1):
        lo, hi = int(offsets[b]), int(offsets[b + 1])
        xyz = points[lo:hi, :3].astype(np.float64)
        g = num_centres(hi - lo)
        c = fps(xyz, g)
        grp, gap = knn(xyz, c, GROUP_SIZE)
        # The same selection must come out when the distances are computed in float32,
        # so the fixture does not hinge on the C++ side's choice of precision.
        if cross_check:
            c32 = fps(points[lo:hi, :3], g, np.float32)
            grp32, _ = knn(points[lo:hi, :3], c32, GROUP_SIZE, np.float32)
            assert np.array_equal(c, c32), f"cloud {b}: FPS differs between float64 and float32"
            assert np.array_equal(grp, grp32), f"cloud {b}: kNN differs between float64 and float32"
        assert len(np.unique(c)) == g
        min_gap = min(min_gap, gap)
        centres.append(c + lo)
        groups.append(grp + lo)
        centre_offsets.append(centre_offsets[-1] + g)
    return (np.concatenate(centres), np.array(centre_offsets, dtype=np.int64),
            np.concatenate(groups), min_gap)


# --------------------------------------------------------------------------- #
# The reference encoder (torch.nn)
# --------------------------------------------------------------------------- #

class TokenizerMLP(nn.Module):
    """PyG MLP([i, h, o]): Linear -> BatchNorm1d (train: batch stats) -> ReLU -> Linear (plain last)."""

    def __init__(self, i, h, o):
        super().__init__()
        self.lins = nn.ModuleList([nn.Linear(i, h), nn.Linear(h, o)])
        self.norms = nn.ModuleList([nn.BatchNorm1d(h, eps=BN_EPS, momentum=BN_MOMENTUM)])

    def forward(self, x):
        return self.lins[1](torch.relu(self.norms[0](self.lins[0](x))))


class Tokenizer(nn.Module):
    def __init__(self, point_dim):
        super().__init__()
        self.mlp_1 = TokenizerMLP(point_dim, 128, 256)
        self.mlp_2 = TokenizerMLP(512, 512, D)

    def forward(self, feats):  # [S, 32, P] -> [S, D]
        s, k, p = feats.shape
        h = self.mlp_1(feats.reshape(s * k, p)).view(s, k, -1)
        m = h.amax(dim=1, keepdim=True).expand(s, k, h.shape[-1])
        h = torch.cat([m, h], dim=-1).reshape(s * k, -1)  # [max, point] (max first)
        return self.mlp_2(h).view(s, k, -1).amax(dim=1)


class BlockMLP(nn.Module):
    """PyG MLP([384, 1152, 384], gelu): dropout (PPRL+Aux: 0.1) after the GELU only, none after the last Linear."""

    def __init__(self, dropout=0.0):
        super().__init__()
        self.dropout = dropout
        self.lins = nn.ModuleList([nn.Linear(D, MLP_RATIO * D), nn.Linear(MLP_RATIO * D, D)])

    def forward(self, x):
        h = nn.functional.gelu(self.lins[0](x), approximate="none")
        if self.dropout > 0:
            h = nn.functional.dropout(h, self.dropout, self.training)
        return self.lins[1](h)


class Block(nn.Module):
    """Normalised-residual block: h = LN1(x); h += MHA(h); h2 = LN2(h); out = h2 + MLP(h2)."""

    def __init__(self, dropout=0.0):  # dropout: attention probabilities and MLP (PPRL 0, PPRL+Aux 0.1)
        super().__init__()
        self.norm1 = nn.LayerNorm(D, eps=LN_EPS)
        self.attn = nn.MultiheadAttention(D, HEADS, dropout=dropout, bias=True, batch_first=True)
        self.norm2 = nn.LayerNorm(D, eps=LN_EPS)
        self.mlp = BlockMLP(dropout)

    def forward(self, x, attn_mask=None, key_padding_mask=None):
        h = self.norm1(x)
        # no masks in the reference RL path; the PPRL+Aux reconstruction passes both (True = masked)
        h = h + self.attn(h, h, h, need_weights=False, attn_mask=attn_mask,
                          key_padding_mask=key_padding_mask)[0]
        h2 = self.norm2(h)
        return h2 + self.mlp(h2)


class TransformerEncoder(nn.Module):
    def __init__(self, dropout=0.0):
        super().__init__()
        self.blocks = nn.ModuleList([Block(dropout) for _ in range(DEPTH)])

    def forward(self, x, pos, attn_mask=None, key_padding_mask=None):
        for blk in self.blocks:
            x = blk(x + pos, attn_mask, key_padding_mask)
        return x  # no final norm


class SequencePooling(nn.Module):
    def __init__(self):
        super().__init__()
        self.norm = nn.LayerNorm(D, eps=LN_EPS)
        self.attention = nn.Linear(D, 1)

    def forward(self, x):  # [B, G, D] -> [B, D]; padding tokens included
        z = self.norm(x)
        a = torch.softmax(self.attention(z), dim=1)
        return (a * z).sum(dim=1)


def sincos_pe(p):
    """Parameter-free sin/cos embedding [..., 3] -> [..., 384], in p's dtype (float32 for the fixture)."""
    nf = D // 3 // 2  # 64 frequencies per coordinate
    k = torch.arange(nf, dtype=p.dtype)
    w = torch.pow(torch.tensor(PE_TEMPERATURE, dtype=p.dtype), -k / nf)  # 10000^(-k/64)
    u = p * (2.0 * math.pi)  # [..., 3]
    arg = u[..., :, None] * w  # [..., 3, 64]
    out = torch.stack([torch.sin(arg), torch.cos(arg)], dim=-1)  # [..., 3, 64, 2]
    return out.reshape(*p.shape[:-1], 3 * nf * 2)  # d = 2*(64c+k) + {0: sin, 1: cos}


class Encoder(nn.Module):
    def __init__(self, point_dim, state_dim, dropout=0.0):
        super().__init__()
        self.point_dim, self.state_dim = point_dim, state_dim
        self.tokenizer = Tokenizer(point_dim)
        self.transformer_encoder = TransformerEncoder(dropout)
        self.pooling = SequencePooling()
        if state_dim > 0:
            self.state_embedder = nn.Linear(state_dim, D)

    def neighbourhoods(self, points, centres, groups):
        """[S, 32, P] patch points: [xyz - centre, rgb] (P = 6) or xyz - centre (P = 3)."""
        xyz = points[:, :3]
        rel = xyz[groups] - xyz[centres][:, None, :]  # [S, 32, 3]
        return torch.cat([rel, points[groups][..., 3:]], dim=-1) if self.point_dim == 6 else rel

    def forward(self, points, centres, centre_offsets, groups, state=None, padding_value=0.0):
        """points [sumN, P]; centres [sumG], groups [sumG, 32] global indices. Returns (out, tokens).

        padding_value: 0.0 (PPRL's Tokenizer) or -1.0 (PPRL+Aux's GPTTokenizer), tokens and centres.
        """
        xyz = points[:, :3]
        feats = self.neighbourhoods(points, centres, groups)
        tokens = self.tokenizer(feats)  # [S, D]
        counts = (centre_offsets[1:] - centre_offsets[:-1]).tolist()
        x = nn.utils.rnn.pad_sequence(list(torch.split(tokens, counts)), batch_first=True,
                                      padding_value=padding_value)  # [B, Gmax, D]
        c = nn.utils.rnn.pad_sequence(list(torch.split(xyz[centres], counts)), batch_first=True,
                                      padding_value=padding_value)  # [B, Gmax, 3]
        x = self.transformer_encoder(x, sincos_pe(c))
        e = self.pooling(x)
        if self.state_dim > 0:
            e = torch.cat([e, self.state_embedder(state)], dim=1)
        return e, tokens


def param_names(point_dim, state_dim):
    names = []
    for mlp in ("mlp_1", "mlp_2"):
        for j in (0, 1):
            names += [f"tokenizer.{mlp}.lins.{j}.weight", f"tokenizer.{mlp}.lins.{j}.bias"]
        names += [f"tokenizer.{mlp}.norms.0.weight", f"tokenizer.{mlp}.norms.0.bias"]
    for i in range(DEPTH):
        p = f"transformer_encoder.blocks.{i}."
        names += [p + "norm1.weight", p + "norm1.bias", p + "attn.in_proj_weight", p + "attn.in_proj_bias",
                  p + "attn.out_proj.weight", p + "attn.out_proj.bias", p + "norm2.weight", p + "norm2.bias"]
        names += [p + f"mlp.lins.{j}.{w}" for j in (0, 1) for w in ("weight", "bias")]
    names += ["pooling.norm.weight", "pooling.norm.bias", "pooling.attention.weight", "pooling.attention.bias"]
    if state_dim > 0:
        names += ["state_embedder.weight", "state_embedder.bias"]
    return names


def expected_param_count(point_dim, state_dim):
    lin = lambda i, o: i * o + o  # noqa: E731
    tok = lin(point_dim, 128) + 256 + lin(128, 256) + lin(512, 512) + 1024 + lin(512, D)
    block = 2 * 2 * D + 3 * D * D + 3 * D + lin(D, D) + lin(D, MLP_RATIO * D) + lin(MLP_RATIO * D, D)
    return tok + DEPTH * block + 2 * D + lin(D, 1) + (lin(state_dim, D) if state_dim > 0 else 0)


BN_PREFIXES = ("tokenizer.mlp_1.norms.0", "tokenizer.mlp_2.norms.0")


def store_grad(t, n, g):
    """Add the gradient g of parameter n to the tensor dict t: in full, or sampled (see the docstring)."""
    if g.numel() <= GRAD_FULL_MAX:
        t["grad." + n] = g
    else:
        flat = g.reshape(-1)
        idx = torch.arange(0, g.numel(), g.numel() // GRAD_SAMPLES, dtype=torch.int64)
        g64 = flat.double()
        t["grad_sample." + n] = flat[idx].clone()
        t["grad_index." + n] = idx
        t["grad_norm." + n] = g64.norm().reshape(1).float()
        t["grad_sum." + n] = g64.sum().reshape(1).float()


# --------------------------------------------------------------------------- #
# Cases
# --------------------------------------------------------------------------- #

CASES = {
    "colour": {"point_dim": 6, "state_dim": 47, "sizes": (800, 640, 700)},
    "nocolour": {"point_dim": 3, "state_dim": 0, "sizes": (512, 800)},
}


def make_case(name, point_dim, state_dim, sizes):
    seed = zlib.crc32(name.encode("utf-8")) & 0x7FFFFFFF
    rs = np.random.RandomState(seed)
    clouds = []
    for n in sizes:
        xyz = rs.uniform(-1.0, 1.0, size=(n, 3))
        clouds.append(np.concatenate([xyz, rs.uniform(0.0, 1.0, size=(n, 3))], 1) if point_dim == 6 else xyz)
    points = np.concatenate(clouds).astype(np.float32)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    state = rs.standard_normal((len(sizes), state_dim)).astype(np.float32) if state_dim > 0 else None

    centres, centre_offsets, groups, knn_gap = patching(points, offsets)

    model = Encoder(point_dim, state_dim)
    with torch.no_grad():  # every parameter from the closed form; BN running stats stay 0 / 1
        for n, p in model.named_parameters():
            p.copy_(torch.from_numpy(deterministic_value(n, tuple(p.shape))))
    names = [n for n, _ in model.named_parameters()]
    assert names == param_names(point_dim, state_dim), names
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == expected_param_count(point_dim, state_dim), n_params
    if point_dim == 6 and state_dim == 47:
        assert n_params == PAPER_PARAMS, n_params
    sd_keys = [k for k in model.state_dict() if not k.endswith("num_batches_tracked")]
    assert set(sd_keys) == set(names) | {bn + s_ for bn in BN_PREFIXES
                                          for s_ in (".running_mean", ".running_var")}, sd_keys

    t = {"points": torch.from_numpy(points), "offsets": torch.from_numpy(offsets)}
    if state is not None:
        t["state"] = torch.from_numpy(state)
    sd = model.state_dict()
    for bn in BN_PREFIXES:
        assert torch.equal(sd[bn + ".running_mean"], torch.zeros_like(sd[bn + ".running_mean"]))
        assert torch.equal(sd[bn + ".running_var"], torch.ones_like(sd[bn + ".running_var"]))
        t[bn + ".running_mean"] = sd[bn + ".running_mean"].clone()
        t[bn + ".running_var"] = sd[bn + ".running_var"].clone()
    t["centres"] = torch.from_numpy(centres)
    t["centre_offsets"] = torch.from_numpy(centre_offsets)
    t["groups"] = torch.from_numpy(groups)

    pts_t = torch.from_numpy(points)
    c_t, co_t, g_t = torch.from_numpy(centres), torch.from_numpy(centre_offsets), torch.from_numpy(groups)
    st_t = torch.from_numpy(state) if state is not None else None
    model_ref = copy.deepcopy(model).double()  # float64 twin, same parameters and stats

    model.train()
    out, tokens = model(pts_t, c_t, co_t, g_t, st_t)
    grad_output = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed))
    model.zero_grad(set_to_none=True)
    out.backward(grad_output)
    t["tokens"] = tokens.detach().clone()
    t["output"] = out.detach().clone()
    t["grad_output"] = grad_output
    grads = {}  # full float32 gradients (for the checks); the file holds them full or sampled
    for n, p in model.named_parameters():
        assert p.grad is not None, f"{name}: no grad for {n}"
        g = p.grad.detach().clone()
        grads[n] = g
        store_grad(t, n, g)
    for bn in BN_PREFIXES:
        t[bn + ".running_mean_after"] = sd[bn + ".running_mean"].clone()
        t[bn + ".running_var_after"] = sd[bn + ".running_var"].clone()
    assert not torch.equal(t[BN_PREFIXES[0] + ".running_mean"], t[BN_PREFIXES[0] + ".running_mean_after"])
    # model.state_dict() as it is now (after the train forward): parameters, updated BN running
    # stats, num_batches_tracked = 1 (I64, 0-d), in state_dict order (see write_state_dict)
    state_dict = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for bn in BN_PREFIXES:
        nbt = state_dict[bn + ".num_batches_tracked"]
        assert nbt.dtype == torch.int64 and nbt.shape == () and int(nbt) == 1, (bn, nbt)

    model.eval()  # running stats as they are after the train forward; autograd stays on (no MHA fast path)
    out_eval, _ = model(pts_t, c_t, co_t, g_t, st_t)
    t["output_eval"] = out_eval.detach().clone()

    # ---- checks ---------------------------------------------------------- #
    # The two max-pools of the train forward, in float32 (the fixture) and float64 (the twin):
    # unique argmax, and how close the runner-up is. A near-tie can flip the argmax between two
    # float32 implementations, which moves that channel's gradient to another point, so the
    # argmax (local point index 0..31) and the top-1 minus top-2 gap are stored.
    def maxpools(mdl, pts):
        with torch.no_grad():
            saved = copy.deepcopy(mdl.state_dict())
            mdl.train()
            xyz = pts[:, :3]
            rel = xyz[g_t] - xyz[c_t][:, None, :]
            feats = torch.cat([rel, pts[g_t][..., 3:]], -1) if point_dim == 6 else rel
            s, tok = len(centres), mdl.tokenizer
            h1 = tok.mlp_1(feats.reshape(s * GROUP_SIZE, -1)).view(s, GROUP_SIZE, -1)
            m1 = h1.amax(1, keepdim=True)
            h2 = tok.mlp_2(torch.cat([m1.expand_as(h1), h1], -1).reshape(s * GROUP_SIZE, -1))
            h2 = h2.view(s, GROUP_SIZE, -1)
            mdl.load_state_dict(saved)  # undo the extra running-stat update
            return h1, h2

    f32, f64 = maxpools(model, pts_t), maxpools(model_ref, pts_t.double())
    flips, min_gap = [], []
    for i, (a, b) in enumerate(zip(f32, f64), start=1):
        top = a.topk(2, dim=1)
        assert torch.equal(top.values[:, 0], a.amax(1))
        assert int(((a == a.amax(1, keepdim=True)).sum(1) > 1).sum()) == 0, f"exact tie in max-pool {i}"
        t[f"tokenizer.maxpool_{i}_argmax"] = top.indices[:, 0].clone()
        t[f"tokenizer.maxpool_{i}_gap"] = (top.values[:, 0] - top.values[:, 1]).clone()
        flips.append(int((a.argmax(1) != b.argmax(1)).sum()))
        min_gap.append(float((top.values[:, 0] - top.values[:, 1]).min()))
    # the stored tokens are the max of the second max-pool
    assert torch.equal(t["tokens"], f32[1].amax(1))

    # float64 twin: forward (train + eval), gradients, running stats
    p64, st64 = pts_t.double(), (st_t.double() if st_t is not None else None)
    model_ref.train()
    out64, _ = model_ref(p64, c_t, co_t, g_t, st64)
    out64.backward(grad_output.double())
    dev_out = (out64.detach() - t["output"].double()).abs().max().item()
    zero_grad, dev_fro, dev_max = [], 0.0, 0.0
    for n, p in model_ref.named_parameters():
        g64, g32 = p.grad, grads[n].double()
        if g64.abs().max().item() < 1e-9:
            # Exactly zero true gradient: biases in front of a train-mode BatchNorm (and
            # mlp_1.lins.1.bias, whose shift reaches BN through mlp_2.lins.0), and
            # pooling.attention.bias (softmax is shift invariant). The fixture holds float noise.
            zero_grad.append(n)
            assert g32.abs().max().item() < 1e-3, (n, g32.abs().max().item())
            continue
        fro = ((g32 - g64).norm() / g64.norm()).item()
        mx = ((g32 - g64).abs().max() / g64.abs().max()).item()
        dev_fro, dev_max = max(dev_fro, fro), max(dev_max, mx)
        if os.environ.get("PPRL_FIXTURE_DEBUG"):
            print(f"  {n:50s} max|g64| {g64.abs().max().item():.3e}  fro {fro:.2e}  max {mx:.2e}")
    rsd = model_ref.state_dict()
    dev_stats = max((rsd[bn + s_] - t[bn + s_ + "_after"].double()).abs().max().item()
                    for bn in BN_PREFIXES for s_ in (".running_mean", ".running_var"))
    model_ref.eval()
    with torch.no_grad():
        out64e, _ = model_ref(p64, c_t, co_t, g_t, st64)
    dev_eval = (out64e - t["output_eval"].double()).abs().max().item()
    assert dev_out < 1e-4 and dev_eval < 1e-4 and dev_stats < 1e-5 and dev_fro < 1e-2, \
        (dev_out, dev_eval, dev_stats, dev_fro)

    for n, v in t.items():
        if v.dtype.is_floating_point:
            assert v.dtype == torch.float32, (name, n, v.dtype)
            assert torch.isfinite(v).all(), (name, n)
    # the eval forward and the max-pool probe left the state as it was after the train forward
    sd_now = model.state_dict()
    assert list(sd_now) == list(state_dict)
    assert all(torch.equal(sd_now[k], v) for k, v in state_dict.items())

    meta = {
        "case": name, "seed": seed, "torch_version": torch.__version__,
        "P": point_dim, "state_dim": state_dim, "group_size": GROUP_SIZE, "ratio": "0.0625",
        "padding": "0.0 (reference, unmasked)", "fps_start": "0",
        "cloud_sizes": ",".join(str(n) for n in sizes),
        "centres_per_cloud": ",".join(str(int(g)) for g in np.diff(centre_offsets)),
        "embed_dim": D, "depth": DEPTH, "heads": HEADS, "mlp_ratio": MLP_RATIO,
        "param_count": n_params, "output_width": out.shape[1],
        "weights": WEIGHTS_FORMULA,
        "bn_running_init": "running_mean 0, running_var 1 (torch defaults)",
        "grads": (f"n <= {GRAD_FULL_MAX}: grad.NAME in full; else grad_sample.NAME = flat row-major grad at "
                  f"grad_index.NAME (I64) = 0, s, 2s, ... < n, s = n // {GRAD_SAMPLES}; grad_norm.NAME [1] = "
                  "Frobenius norm and grad_sum.NAME [1] = sum of the full grad (float64 from the float32 grad)"),
        "grad_output": "torch.randn(output.shape, generator=torch.Generator().manual_seed(seed))",
        "num_centres": "G = ceil(float32(N) * float32(1/16))",
        "fps": "squared Euclidean on xyz, running min, next = argmax (lowest index on ties)",
        "knn": "32 nearest by squared distance, ties by lower index; centre first",
        "indices": "centres/groups are global row indices into points",
        "tokenizer": "f = [xyz - centre, rgb]; mlp_1 -> max over 32 -> cat[max, point] -> mlp_2 -> max",
        "bn": "train: batch stats over all patch points, eps 1e-5, momentum 0.1, unbiased running var",
        "pe": "float32: w_k = 10000^(-k/64), u_c = 2*pi*p_c; d = 2*(64c+k): sin, +1: cos",
        "block": "x_in = x + pos; h = LN1(x_in); h += MHA(h) (no masks); h2 = LN2(h); x = h2 + MLP(h2)",
        "pooling": "z = LN(x); a = softmax over tokens incl. padding of Linear(z); e = sum a*z",
        "output_eval": "eval mode, running stats after the train forward",
    }
    report = {"max_abs_output": t["output"].abs().max().item(),
              "max_abs_output_eval": t["output_eval"].abs().max().item(),
              "f64_out": dev_out, "f64_eval": dev_eval, "f64_stats": dev_stats,
              "f64_grad_fro": dev_fro, "f64_grad_max": dev_max, "zero_grad": zero_grad,
              "flips": flips, "min_gap": min_gap,
              "knn_gap": knn_gap, "params": n_params, "G": meta["centres_per_cloud"]}
    return t, {k: str(v) for k, v in meta.items()}, report, state_dict


# --------------------------------------------------------------------------- #
# State-dict file (what safetensors.torch.save_file(model.state_dict(), path) holds)
# --------------------------------------------------------------------------- #

STATE_DICT_CASES = ("colour",)  # <case>_state_dict.safetensors is written for these
STATE_DICT_METADATA = {"format": "pt"}


def write_state_dict(path, state_dict):
    """Every state_dict entry under its own key, in state_dict order, own dtype and shape."""
    for k, v in state_dict.items():
        assert v.dtype in (torch.float32, torch.int64), (k, v.dtype)
    safetensors_io.save(path, state_dict, STATE_DICT_METADATA)


def check_state_dict(path, state_dict, fixture_path, point_dim, state_dim):
    """Read back bit-exactly; load into a fresh Encoder (strict) and reproduce output_eval.

    Returns (number of output_eval elements that differ, max |difference|).
    """
    import json
    loaded, meta = safetensors_io.load_with_metadata(path)
    assert meta == STATE_DICT_METADATA, meta
    assert list(loaded) == list(state_dict), "keys / order differ"
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n).decode("utf-8"))
    assert (8 + n) % 8 == 0
    for k, v in state_dict.items():
        ref = v.numpy()
        got = loaded[k]
        want_dtype = "I64" if v.dtype == torch.int64 else "F32"
        assert header[k]["dtype"] == want_dtype, (k, header[k]["dtype"])
        assert header[k]["shape"] == list(v.shape), (k, header[k]["shape"])
        b, e = header[k]["data_offsets"]
        assert e - b == v.numel() * v.element_size(), k
        assert got.dtype == ref.dtype and got.shape == ref.shape, (k, got.dtype, got.shape)
        assert got.tobytes() == ref.tobytes(), k  # bit-exact

    fix = safetensors_io.load(fixture_path)
    for bn in BN_PREFIXES:  # the stats are the fixture's running_*_after
        for s_ in (".running_mean", ".running_var"):
            assert loaded[bn + s_].tobytes() == fix[bn + s_ + "_after"].tobytes(), bn + s_

    fresh = Encoder(point_dim, state_dim)
    fresh.load_state_dict({k: torch.from_numpy(v) for k, v in loaded.items()}, strict=True)
    fresh.eval()  # as in make_case: autograd on (no MHA fast path)
    T = {k: torch.from_numpy(fix[k]) for k in ("points", "centres", "centre_offsets", "groups")}
    st = torch.from_numpy(fix["state"]) if state_dim > 0 else None
    out, _ = fresh(T["points"], T["centres"], T["centre_offsets"], T["groups"], st)
    out = out.detach().numpy()
    ref = fix["output_eval"]
    assert out.shape == ref.shape and out.dtype == ref.dtype, (out.shape, ref.shape)
    n_diff = int((out.view(np.uint32) != ref.view(np.uint32)).sum())
    max_diff = float(np.abs(out.astype(np.float64) - ref.astype(np.float64)).max())
    return n_diff, max_diff


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default=os.path.join(root, "tests", "data", "encoder"))
    ap.add_argument("cases", nargs="*", help="subset of cases (default: all)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name in args.cases or list(CASES):
        tensors, metadata, rep, state_dict = make_case(name, **CASES[name])
        path = os.path.join(args.out, name + ".safetensors")
        safetensors_io.save(path, tensors, metadata)
        verify(path, tensors, metadata)
        print(f"{name:9s} {os.path.getsize(path):9d} B  tensors={len(tensors)}  params={rep['params']}  "
              f"G={rep['G']}  max|output|={rep['max_abs_output']:.4f}  "
              f"max|output_eval|={rep['max_abs_output_eval']:.4f}")
        print(f"{'':9s} f64 twin: |output| {rep['f64_out']:.1e}, |output_eval| {rep['f64_eval']:.1e}, "
              f"running stats {rep['f64_stats']:.1e}, grads rel. (Frobenius) {rep['f64_grad_fro']:.1e} "
              f"(max-abs / max {rep['f64_grad_max']:.1e})")
        print(f"{'':9s} max-pool argmax flips f32 vs f64: {rep['flips']}, min top-2 gap "
              f"{rep['min_gap'][0]:.1e} / {rep['min_gap'][1]:.1e}; min kNN rel. gap k/k+1 {rep['knn_gap']:.1e}")
        print(f"{'':9s} zero true gradient (float noise): {', '.join(rep['zero_grad'])}")
        if name in STATE_DICT_CASES:
            sd_path = os.path.join(args.out, name + "_state_dict.safetensors")
            write_state_dict(sd_path, state_dict)
            n_diff, max_diff = check_state_dict(sd_path, state_dict, path, CASES[name]["point_dim"],
                                                CASES[name]["state_dim"])
            print(f"{'':9s} {os.path.basename(sd_path)}: {os.path.getsize(sd_path)} B, {len(state_dict)} "
                  f"entries, read back bit-exact; fresh Encoder + load_state_dict(strict) eval: "
                  f"{n_diff} output_eval values differ (max |diff| {max_diff:.1e})")
            assert n_diff == 0, "output_eval not reproduced bit-exactly from the state dict"


if __name__ == "__main__":
    main()
