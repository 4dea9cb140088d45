#!/usr/bin/env python3
"""Generate golden fixtures for pprl's PPRL+Aux masked reconstruction loss (reference behaviour).

The PPRL+Aux model (docs/reference.md section 5) is built from torch.nn modules (float32, CPU,
train mode: BN batch statistics; dropout 0) on top of tools/gen_encoder_fixtures.py's encoder
(imported, not copied), so that model.state_dict() uses the names the C++ side uses:
    tokenizer.*, transformer_encoder.blocks.{0,1,2}.*, pooling.*, state_embedder.*  (the encoder fixture's)
    gpt_encoder.norm.{weight,bias}                                  LayerNorm after the 3 shared blocks
    gpt_decoder.transformer_decoder.blocks.{0,1,2}.*                same block class and sub-names
    gpt_decoder.transformer_decoder.norm.*, gpt_decoder.norm.*      two consecutive LayerNorms
    prediction_head.{weight [32*P, 384], bias [32*P]}              Linear (= the reference's Conv1d k=1)
pooling.* and state_embedder.* exist for the parameter count (9,465,665 for P = 6, state 47; asserted)
but the aux loss does not use them. Patching is gen_encoder_fixtures.patching() (NumPy float64, FPS from
index 0, kNN 32, G = ceil(float32(N) * float32(1/16))).

Cases (tests/data/aux/<case>.safetensors):
    colour    P = 6 (xyz + rgb), state 47, clouds of 800, 640, 700 points (G 50, 40, 44), L = 50
    nocolour  P = 3 (xyz only),  state 0,  clouds of 512, 800 points      (G 32, 50),     L = 50
xyz uniform in [-0.9, 0.9), rgb uniform in [0, 1), NumPy RandomState(crc32(case name) + seed offset).

The parameters are NOT stored: every parameter is gen_encoder_fixtures.deterministic_value(name, shape)
(formula in the file metadata "weights"). BN running stats start at torch's defaults (mean 0, var 1).

Forward (per batch of B clouds; S = sumG patches, L = max_b G_b; "slot" = sequence position 0..L-1):
 1. feats [S, 32, P] = [xyz - centre, rgb] per patch point (P = 6) or xyz - centre (P = 3);
    tokens [S, 384] = tokenizer(feats) (train-mode BN over all S*32 rows).
 2. Morton code per centre from its float32 xyz: q = int32(round_half_even(float32(p + 1) * 2^20))
    & 0x1FFFFF per coordinate, spread with the magic numbers of docs/reference.md section 5.1,
    code = S(qx) | S(qy) << 1 | S(qz) << 2. Per cloud: order = descending code, ties -> lower index.
 3. tokens, centres, feats of each cloud reordered by order, padded to L with -1.
    key_padding[b, t] = t >= G_b.
 4. random_mask row per cloud (N = G_b): K = int(float32(N) * float32(0.15)),
    M = int(float32(N - K) * float32(0.7)), row = [K x False] + shuffle([M x True] + [(N-K-M) x False])
    + [(M_max - M) x True] + [False up to L] (M_max = max_b M; NumPy RandomState shuffle).
    attn_mask[b] = triu(ones(L, L), 1) | (row[None, :] & ~eye(L)), repeat_interleave(6, dim 0) -> torch MHA
    bool attn_mask [B*6, L, L] plus key_padding_mask [B, L] (True = may not attend).
 5. x = cat[ones(B,1,384), tokens[:, :-1]], pos = cat[ones(B,1,384), PE(centres)[:, :-1]] (PE = the
    encoder's sin/cos, temperature 10000, x 2 pi); x = block(x + pos, masks) for the 3 shared
    transformer_encoder blocks; x = gpt_encoder.norm(x) -> "encoder_out".
 6. dirs = [c_0, nan_to_num((c_t - c_{t-1}) / ||c_t - c_{t-1}||), t = 1..L-1] on the padded ordered centres
    (0/0 -> 0); x = block(x + PE(dirs), same masks) for the 3 decoder blocks; transformer_decoder.norm;
    gpt_decoder.norm; prediction_head -> "prediction" [B, L, 32 * P] (= [B, L, 32, P] row-major).
 7. pred and gt (the padded ordered feats) set to 0 at slots t >= G_b, both reshaped to (B*L, 32, P).
    d[g, i, j] = dx*dx + dy*dy + dz*dz (explicit differences pred_i - gt_j, summed left to right);
    d1 = min_j d (per pred point, idx1 = argmin), d2 = min_i d (per gt point);
    chamfer = mean over the B*L groups of (mean_i d1 + mean_j d2);
    colour (P = 6) = F.mse_loss(pred_rgb, gt_rgb[idx1]) (mean over B*L*32*3 incl. the padding zeros);
    loss = 0.5 * chamfer + 0.1 * colour (P = 6), 0.5 * chamfer (P = 3). loss.backward().

Each file holds (floats F32; I64 indices; BOOL one byte 0/1):
    "points" [sumN, P], "offsets" [B+1] I64,
    "centres" [S] I64, "centre_offsets" [B+1] I64, "groups" [S, 32] I64   (global row indices into points),
    "morton_code" [S] I64 (the step-2 code of each patch, patch order),
    "morton_order" [S] I64 (per cloud, the local patch index 0..G_b-1 at each sequence slot, concatenated),
    "random_mask" [B, L] BOOL (the step-4 rows),
    "tokens" [S, 384] (tokenizer output, patch order, before reordering),
    "encoder_out" [B*L, 384] (step 5, padding slots included), "prediction" [B*L, 32*P] (step 6, before the
    padding slots are zeroed), "loss" [1], "chamfer" [1], "colour" [1] (P = 6 only),
    "<bn>.running_mean_after" / "<bn>.running_var_after" for <bn> = tokenizer.mlp_{1,2}.norms.0 (after the
    one train forward; momentum 0.1, unbiased var),
    and the gradient of loss w.r.t. every parameter under tokenizer., transformer_encoder., gpt_encoder.,
    gpt_decoder., prediction_head. (pooling / state_embedder get none): a parameter with n <= 4096 elements
    is stored in full as "grad.<param>"; a larger one as "grad_sample.<param>" F32 = the flattened
    (row-major) gradient at the flat indices "grad_index.<param>" I64 = 0, s, 2s, ... < n with
    s = n // 512, plus "grad_norm.<param>" F32 [1] (Frobenius norm) and "grad_sum.<param>" F32 [1] (sum)
    of the full gradient, both computed in float64 from the float32 gradient.
Metadata: case, seed, settings, the weights formula and a description of every step.

Checks (assertions): parameter names and count; the Morton order against a pure-Python bit interleave and
lexsort; every query row has an allowed key; no exact max-pool ties, and against the float64 twin no
max-pool argmax flip and no ReLU-input sign flip (either moves gradient between points; the colour case's
seed offset 3 was chosen for this); no Chamfer near-ties (for every pred point of a real slot,
second-best minus best squared distance > 1e-6 relative to the second-best, and the same for every gt
point) and identical argmins in float64; a float64 twin of the whole model agrees in loss (< 1e-4 rel.)
and gradients (< 1e-4 Frobenius rel. per parameter, except the three exactly-zero ones in front of a BN:
tokenizer.mlp_1.lins.{0,1}.bias, tokenizer.mlp_2.lins.0.bias, which hold float noise ~1e-8); step 7
recomputed in NumPy float64 from the file's own tensors; stored tensors finite, every stored gradient not
all zero; a bit-exact read-back; file size < 3 MB. PPRL_FIXTURE_DEBUG=1 prints per-parameter grad errors.

Usage (from the repository root):
    /usr/bin/python3 tools/gen_aux_fixtures.py            # writes tests/data/aux/*.safetensors
    /usr/bin/python3 tools/gen_aux_fixtures.py --out DIR  # other output folder; `colour` / `nocolour` pick a case
"""

import argparse
import copy
import os
import sys
import zlib

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gen_encoder_fixtures as enc  # noqa: E402
import safetensors_io  # noqa: E402
from gen_nn_fixtures import verify  # noqa: E402

D, HEADS, GROUP_SIZE = enc.D, enc.HEADS, enc.GROUP_SIZE
PADDING = -1.0  # GPTTokenizer
SOS_VALUE = 1.0  # constant start token and its positional embedding
MASK_RATIO, KEEP_FIRST = np.float32(0.7), np.float32(0.15)
CHAMFER_COEFF, COLOUR_COEFF = 0.5, 0.1
PAPER_PARAMS_AUX = 9465665  # P = 6, state 47 (docs/reference.md section 8.2)
AUX_PREFIXES = ("tokenizer.", "transformer_encoder.", "gpt_encoder.", "gpt_decoder.", "prediction_head.")
CHAMFER_TIE_REL = 1e-6
MAX_FILE_BYTES = 3_000_000


# --------------------------------------------------------------------------- #
# The PPRL+Aux model (torch.nn), on top of the encoder fixture's modules
# --------------------------------------------------------------------------- #

class GPTEncoder(nn.Module):
    """Only the final LayerNorm: the shared blocks are the encoder's transformer_encoder."""

    def __init__(self):
        super().__init__()
        self.norm = nn.LayerNorm(D, eps=enc.LN_EPS)


class TransformerDecoder(enc.TransformerEncoder):
    """The encoder's 3 blocks (x = block(x + pos, masks)), then its own LayerNorm."""

    def __init__(self, dropout=0.0):
        super().__init__(dropout)
        self.norm = nn.LayerNorm(D, eps=enc.LN_EPS)

    def forward(self, x, pos, attn_mask=None, key_padding_mask=None):
        return self.norm(super().forward(x, pos, attn_mask, key_padding_mask))


class GPTDecoder(nn.Module):
    def __init__(self, dropout=0.0):
        super().__init__()
        self.transformer_decoder = TransformerDecoder(dropout)
        self.norm = nn.LayerNorm(D, eps=enc.LN_EPS)

    def forward(self, x, pos, attn_mask, key_padding_mask):
        return self.norm(self.transformer_decoder(x, pos, attn_mask, key_padding_mask))


class AuxModel(enc.Encoder):
    """enc.Encoder (the RL embedding: forward(..., padding_value=-1.0) for PPRL+Aux) plus the aux branch."""

    def __init__(self, point_dim, state_dim, dropout=0.0):
        super().__init__(point_dim, state_dim, dropout)
        self.gpt_encoder = GPTEncoder()
        self.gpt_decoder = GPTDecoder(dropout)
        self.prediction_head = nn.Linear(D, GROUP_SIZE * point_dim)


def expected_param_count(point_dim, state_dim):
    block = sum(p.numel() for p in enc.Block().parameters())
    return (enc.expected_param_count(point_dim, state_dim) + 2 * D  # gpt_encoder.norm
            + enc.DEPTH * block + 2 * 2 * D                          # decoder blocks + two norms
            + D * GROUP_SIZE * point_dim + GROUP_SIZE * point_dim)   # prediction head


# --------------------------------------------------------------------------- #
# Morton order and masks
# --------------------------------------------------------------------------- #

def _spread(x):
    """Spread the low 21 bits of int64 x to every third bit (docs/reference.md section 5.1 magic numbers)."""
    x = (x | (x << 32)) & 0x1F00000000FFFF
    x = (x | (x << 16)) & 0x1F0000FF0000FF
    x = (x | (x << 8)) & 0x100F00F00F00F00F
    x = (x | (x << 4)) & 0x10C30C30C30C30C3
    x = (x | (x << 2)) & 0x1249249249249249
    return x


def morton_codes(c):
    """[..., 3] centres -> [...] int64 codes, computed from the float32 coordinates."""
    q = torch.round((c.float() + 1.0) * float(2 ** 20))  # float32, round half to even
    q = q.to(torch.int32).to(torch.int64) & 0x1FFFFF
    return _spread(q[..., 0]) | (_spread(q[..., 1]) << 1) | (_spread(q[..., 2]) << 2)


def morton_code_reference(p):
    """Pure-Python code of one float32 point (bit interleave, no magic numbers): the check."""
    code = 0
    for c in range(3):
        q = int(np.round(np.float32(np.float32(p[c]) + np.float32(1.0)) * np.float32(2 ** 20)))  # half to even
        q = int(np.int32(q)) & 0x1FFFFF
        for bit in range(21):
            code |= ((q >> bit) & 1) << (3 * bit + c)
    return code


def mask_counts(n):
    k = int(np.float32(n) * KEEP_FIRST)
    m = int(np.float32(n - k) * MASK_RATIO)
    return k, m


def random_mask_numpy(counts, L, rs):
    """[B, L] bool rows of docs/reference.md section 5.2, shuffled with the NumPy RandomState rs."""
    km = [mask_counts(n) for n in counts]
    m_max = max(m for _, m in km)
    rows = []
    for n, (k, m) in zip(counts, km):
        mid = np.array([True] * m + [False] * (n - k - m))
        rs.shuffle(mid)
        row = np.concatenate([np.zeros(k, bool), mid, np.ones(m_max - m, bool)])
        assert len(row) <= L, (n, k, m, m_max, L)
        rows.append(np.concatenate([row, np.zeros(L - len(row), bool)]))
    return torch.from_numpy(np.stack(rows))


def random_mask_torch(counts, L, generator=None):
    """The same rows drawn with torch.randperm (for the benchmark)."""
    km = [mask_counts(n) for n in counts]
    m_max = max(m for _, m in km)
    rows = torch.zeros(len(counts), L, dtype=torch.bool)
    for b, (n, (k, m)) in enumerate(zip(counts, km)):
        mid = torch.zeros(n - k, dtype=torch.bool)
        mid[:m] = True
        rows[b, k:n] = mid[torch.randperm(n - k, generator=generator)]
        rows[b, n:n + m_max - m] = True
    return rows


def attention_masks(random_mask, counts):
    """(attn_mask [B*6, L, L] bool, key_padding_mask [B, L] bool); True = may not attend."""
    B, L = random_mask.shape
    causal = torch.triu(torch.ones(L, L, dtype=torch.bool), diagonal=1)
    eye = torch.eye(L, dtype=torch.bool)
    attn = causal[None] | (random_mask[:, None, :] & ~eye[None])
    kpm = torch.arange(L)[None, :] >= torch.tensor(counts)[:, None]
    return attn.repeat_interleave(HEADS, dim=0), kpm


# --------------------------------------------------------------------------- #
# The aux forward (steps 1-7 of the docstring)
# --------------------------------------------------------------------------- #

def aux_forward(model, points, centres, centre_offsets, groups, random_mask=None, generator=None):
    """Returns a dict: loss, chamfer, colour, tokens, codes, order [B, L], random_mask, encoder_out,
    prediction [B, L, 32P], d (the [B*L, 32, 32] squared distances), real [B, L].

    random_mask None: drawn with random_mask_torch (benchmark); the order and masks are computed in torch.
    """
    P = model.point_dim
    feats = model.neighbourhoods(points, centres, groups)  # [S, 32, P]
    tokens = model.tokenizer(feats)  # [S, D]
    counts = (centre_offsets[1:] - centre_offsets[:-1]).tolist()
    B, L = len(counts), max(counts)

    def pad(v):
        return nn.utils.rnn.pad_sequence(list(torch.split(v, counts)), batch_first=True, padding_value=PADDING)

    cen = pad(points[centres, :3])  # [B, L, 3]
    real = torch.arange(L)[None, :] < torch.tensor(counts)[:, None]  # [B, L]
    codes = morton_codes(points[centres, :3])  # [S]
    padded_codes = nn.utils.rnn.pad_sequence(list(torch.split(codes, counts)), batch_first=True,
                                             padding_value=-1)  # padding sorts to the end
    order = torch.sort(padded_codes, dim=1, descending=True, stable=True).indices  # [B, L]
    bi = torch.arange(B)[:, None]
    tok = pad(tokens)[bi, order]
    cen = cen[bi, order]
    gt = pad(feats)[bi, order]  # [B, L, 32, P]

    if random_mask is None:
        random_mask = random_mask_torch(counts, L, generator)
    attn_mask, kpm = attention_masks(random_mask, counts)

    dt = tokens.dtype
    sos = torch.full((B, 1, D), SOS_VALUE, dtype=dt)
    x = torch.cat([sos, tok[:, :-1]], dim=1)
    pos = torch.cat([sos, enc.sincos_pe(cen)[:, :-1]], dim=1)
    x = model.transformer_encoder(x, pos, attn_mask, kpm)
    encoder_out = model.gpt_encoder.norm(x)

    step = cen[:, 1:] - cen[:, :-1]
    dirs = torch.cat([cen[:, :1], torch.nan_to_num(step / step.norm(dim=-1, keepdim=True))], dim=1)
    y = model.gpt_decoder(encoder_out, enc.sincos_pe(dirs), attn_mask, kpm)
    prediction = model.prediction_head(y)  # [B, L, 32 * P]

    keep = real[:, :, None, None]
    pred = torch.where(keep, prediction.view(B, L, GROUP_SIZE, P), torch.zeros((), dtype=dt))
    gt = torch.where(keep, gt, torch.zeros((), dtype=dt))
    pred = pred.reshape(B * L, GROUP_SIZE, P)
    gt = gt.reshape(B * L, GROUP_SIZE, P)
    diff = pred[:, :, None, :3] - gt[:, None, :, :3]  # [B*L, 32 (pred), 32 (gt), 3]
    d = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    d1, idx1 = d.min(dim=2)
    d2 = d.min(dim=1).values
    chamfer = (d1.mean(dim=1) + d2.mean(dim=1)).mean()
    out = {"chamfer": chamfer, "tokens": tokens, "codes": codes, "order": order, "random_mask": random_mask,
           "encoder_out": encoder_out, "prediction": prediction, "d": d, "real": real, "counts": counts}
    if P == 6:
        nearest_rgb = gt[..., 3:].gather(1, idx1[..., None].expand(-1, -1, 3))
        colour = F.mse_loss(pred[..., 3:], nearest_rgb)
        out["colour"] = colour
        out["loss"] = CHAMFER_COEFF * chamfer + COLOUR_COEFF * colour
    else:
        out["loss"] = CHAMFER_COEFF * chamfer
    return out


def loss_numpy(f):
    """Step 7 in float64 NumPy, per group and point, from the file's own tensors (an independent check of
    the ordering, padding and Chamfer / colour conventions). Returns (chamfer, colour or None)."""
    pts, co, cen, grp = f["points"].astype(np.float64), f["centre_offsets"], f["centres"], f["groups"]
    P = pts.shape[1]
    B, L = f["random_mask"].shape
    pred_all = f["prediction"].astype(np.float64).reshape(B, L, GROUP_SIZE, P)
    cd, col = 0.0, 0.0
    for b in range(B):
        for t in range(L):
            if t < co[b + 1] - co[b]:
                s = co[b] + f["morton_order"][co[b] + t]  # global patch index at this slot
                gt = pts[grp[s]].copy()
                gt[:, :3] -= pts[cen[s], :3]
                pred = pred_all[b, t]
            else:
                gt = pred = np.zeros((GROUP_SIZE, P))
            d = ((pred[:, None, :3] - gt[None, :, :3]) ** 2).sum(-1)
            cd += d.min(1).mean() + d.min(0).mean()
            if P == 6:
                col += ((pred[:, 3:] - gt[d.argmin(1), 3:]) ** 2).sum()
    return cd / (B * L), (col / (B * L * GROUP_SIZE * 3) if P == 6 else None)


# --------------------------------------------------------------------------- #
# Cases
# --------------------------------------------------------------------------- #

CASES = {
    # seed_offset 3: offset 0 gave one max-pool argmax flip and two ReLU sign flips against float64
    "colour": {"point_dim": 6, "state_dim": 47, "sizes": (800, 640, 700), "seed_offset": 3},
    "nocolour": {"point_dim": 3, "state_dim": 0, "sizes": (512, 800), "seed_offset": 0},
}

_WEIGHT_CACHE = {}


def set_weights(model):
    with torch.no_grad():
        for n, p in model.named_parameters():
            key = (n, tuple(p.shape))
            if key not in _WEIGHT_CACHE:
                _WEIGHT_CACHE[key] = enc.deterministic_value(n, key[1])
            p.copy_(torch.from_numpy(_WEIGHT_CACHE[key]))


def param_names(point_dim, state_dim):
    names = enc.param_names(point_dim, state_dim) + ["gpt_encoder.norm.weight", "gpt_encoder.norm.bias"]
    blk = enc.param_names(point_dim, 0)
    blk = [n[len("transformer_encoder."):] for n in blk if n.startswith("transformer_encoder.")]
    names += ["gpt_decoder.transformer_decoder." + n for n in blk]
    names += ["gpt_decoder.transformer_decoder.norm.weight", "gpt_decoder.transformer_decoder.norm.bias",
              "gpt_decoder.norm.weight", "gpt_decoder.norm.bias",
              "prediction_head.weight", "prediction_head.bias"]
    return names


def group_of(n):
    return n.split(".")[0]


def make_case(name, point_dim, state_dim, sizes, seed_offset):
    seed = (zlib.crc32(name.encode("utf-8")) + seed_offset) & 0x7FFFFFFF
    rs = np.random.RandomState(seed)
    clouds = []
    for n in sizes:
        xyz = rs.uniform(-0.9, 0.9, size=(n, 3))
        clouds.append(np.concatenate([xyz, rs.uniform(0.0, 1.0, size=(n, 3))], 1) if point_dim == 6 else xyz)
    points = np.concatenate(clouds).astype(np.float32)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    centres, centre_offsets, groups, knn_gap = enc.patching(points, offsets)
    counts = np.diff(centre_offsets).tolist()
    L = max(counts)
    random_mask = random_mask_numpy(counts, L, rs)

    model = AuxModel(point_dim, state_dim)
    set_weights(model)
    names = [n for n, _ in model.named_parameters()]
    assert names == param_names(point_dim, state_dim), names
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == expected_param_count(point_dim, state_dim), n_params
    if point_dim == 6 and state_dim == 47:
        assert n_params == PAPER_PARAMS_AUX, n_params
    model_ref = copy.deepcopy(model).double()  # float64 twin, same parameters and (initial) stats

    # max-pool inputs of the train forward (for the tie check), captured by hooks
    captured = {}

    def hook(key):
        def fn(_mod, _inp, out):
            captured[key] = out.detach().view(-1, GROUP_SIZE, out.shape[-1])
        return fn

    hooks = []
    for tag, mdl in (("32", model), ("64", model_ref)):
        hooks += [mdl.tokenizer.mlp_1.register_forward_hook(hook((tag, 1))),
                  mdl.tokenizer.mlp_2.register_forward_hook(hook((tag, 2))),
                  mdl.tokenizer.mlp_1.norms[0].register_forward_hook(hook((tag, "bn", 1))),
                  mdl.tokenizer.mlp_2.norms[0].register_forward_hook(hook((tag, "bn", 2)))]

    pts_t = torch.from_numpy(points)
    c_t, co_t, g_t = torch.from_numpy(centres), torch.from_numpy(centre_offsets), torch.from_numpy(groups)
    model.train()
    model.zero_grad(set_to_none=True)
    r = aux_forward(model, pts_t, c_t, co_t, g_t, random_mask)
    r["loss"].backward()
    model_ref.train()
    r64 = aux_forward(model_ref, pts_t.double(), c_t, co_t, g_t, random_mask)
    r64["loss"].backward()
    for h in hooks:
        h.remove()

    # ---- tensors --------------------------------------------------------- #
    B = len(sizes)
    order = r["order"]
    t = {"points": pts_t, "offsets": torch.from_numpy(offsets), "centres": c_t, "centre_offsets": co_t,
         "groups": g_t, "morton_code": r["codes"].clone(),
         "morton_order": torch.cat([order[b, :counts[b]] for b in range(B)]).clone(),
         "random_mask": random_mask.clone(), "tokens": r["tokens"].detach().clone(),
         "encoder_out": r["encoder_out"].detach().reshape(B * L, D).clone(),
         "prediction": r["prediction"].detach().reshape(B * L, -1).clone(),
         "loss": r["loss"].detach().reshape(1).clone(), "chamfer": r["chamfer"].detach().reshape(1).clone()}
    if point_dim == 6:
        t["colour"] = r["colour"].detach().reshape(1).clone()
    sd = model.state_dict()
    for bn in enc.BN_PREFIXES:
        t[bn + ".running_mean_after"] = sd[bn + ".running_mean"].clone()
        t[bn + ".running_var_after"] = sd[bn + ".running_var"].clone()
    grads = {}
    for n, p in model.named_parameters():
        if n.startswith(AUX_PREFIXES):
            assert p.grad is not None, f"{name}: no grad for {n}"
            grads[n] = p.grad.detach().clone()
            enc.store_grad(t, n, grads[n])
        else:
            assert p.grad is None, f"{name}: {n} has a gradient but the aux loss should not use it"

    # ---- checks ---------------------------------------------------------- #
    # Morton order: pure-Python codes, lexsort (descending code, ascending index), unique codes
    n_dup_codes = 0
    for b in range(B):
        lo, hi = int(centre_offsets[b]), int(centre_offsets[b + 1])
        ref_codes = [morton_code_reference(points[c, :3]) for c in centres[lo:hi]]
        assert [int(v) for v in r["codes"][lo:hi]] == ref_codes, f"cloud {b}: Morton codes differ"
        ref_order = sorted(range(hi - lo), key=lambda i: (-ref_codes[i], i))
        assert t["morton_order"][lo:hi].tolist() == ref_order, f"cloud {b}: Morton order differs"
        n_dup_codes += (hi - lo) - len(set(ref_codes))
        assert sorted(ref_order) == list(range(hi - lo))
    # masks: row layout, and every query has an allowed key
    attn_mask, kpm = attention_masks(random_mask, counts)
    allowed = ~(attn_mask.view(B, HEADS, L, L)[:, 0] | kpm[:, None, :])
    assert bool(allowed.any(dim=2).all()), "a query row is fully masked"
    for b, n in enumerate(counts):
        k, m = mask_counts(n)
        row = random_mask[b]
        assert not row[:k].any() and int(row[k:n].sum()) == m
    # max-pools: no exact ties, no argmax flips between float32 and float64
    flips, min_gap = [], []
    for i in (1, 2):
        a, b64 = captured[("32", i)], captured[("64", i)]
        top = a.topk(2, dim=1).values
        assert int(((a == a.amax(1, keepdim=True)).sum(1) > 1).sum()) == 0, f"{name}: exact tie in max-pool {i}"
        flips.append(int((a.argmax(1) != b64.argmax(1)).sum()))
        min_gap.append(float((top[:, 0] - top[:, 1]).min()))
    assert flips == [0, 0], f"{name}: max-pool argmax differs in float64 {flips}: change the seed"
    # ReLU inputs (BN outputs): no sign differs between float32 and float64 (a flip moves a whole
    # row's gradient; it made the tokenizer gradients differ by up to 5e-3 for some seeds)
    relu_flips, relu_min = [], []
    for i in (1, 2):
        a, b64 = captured[("32", "bn", i)], captured[("64", "bn", i)]
        relu_flips.append(int(((a > 0) != (b64 > 0)).sum()))
        relu_min.append(float(a.abs().min()))
    assert relu_flips == [0, 0], f"{name}: ReLU input sign differs in float64 {relu_flips}: change the seed"
    assert torch.equal(t["tokens"], captured[("32", 2)].amax(1))
    # Chamfer: no near-ties among the real slots, same argmins in float64
    real = r["real"].reshape(-1)
    d, d64 = r["d"].detach()[real], r64["d"].detach()[real]
    chamfer_gap = []
    for dim in (2, 1):  # per pred point (min over gt), per gt point (min over pred)
        s = d.sort(dim=dim).values
        lo_, hi_ = s.select(dim, 0), s.select(dim, 1)
        rel = (hi_ - lo_) / hi_.clamp_min(1e-30)
        chamfer_gap.append(float(rel.min()))
        assert chamfer_gap[-1] > CHAMFER_TIE_REL, f"{name}: Chamfer near-tie (dim {dim}): {chamfer_gap[-1]:.2e}"
        assert torch.equal(d.argmin(dim), d64.argmin(dim)), f"{name}: Chamfer argmin differs in float64"
    # float64 twin: loss, parts, activations, running stats, gradients
    dev = {}
    for k in ("loss", "chamfer", "colour"):
        if k in r:
            dev[k] = abs(r[k].item() - r64[k].item()) / abs(r64[k].item())
    dev["encoder_out"] = (r["encoder_out"].detach().double() - r64["encoder_out"].detach()).abs().max().item()
    dev["prediction"] = ((r["prediction"].detach().double() - r64["prediction"].detach()).abs().max()
                         / r64["prediction"].detach().abs().max()).item()
    rsd = model_ref.state_dict()
    dev["stats"] = max((rsd[bn + s_] - t[bn + s_ + "_after"].double()).abs().max().item()
                       for bn in enc.BN_PREFIXES for s_ in (".running_mean", ".running_var"))
    zero_grad = []
    group_dev = {}  # group -> [worst Frobenius rel, worst max-abs / max, param of the worst Frobenius]
    for n, p in model_ref.named_parameters():
        if n not in grads:
            assert p.grad is None, n
            continue
        g64, g32 = p.grad, grads[n].double()
        if n in ("tokenizer.mlp_1.lins.0.bias", "tokenizer.mlp_1.lins.1.bias", "tokenizer.mlp_2.lins.0.bias"):
            # exactly-zero true gradient (in front of a train-mode BN): both hold float noise
            zero_grad.append(f"{n} (|f32| {g32.abs().max().item():.1e}, |f64| {g64.abs().max().item():.1e})")
            assert g64.abs().max().item() < 1e-9 and g32.abs().max().item() < 1e-3, n
            continue
        fro = ((g32 - g64).norm() / g64.norm()).item()
        mx = ((g32 - g64).abs().max() / g64.abs().max()).item()
        gd = group_dev.setdefault(group_of(n), [0.0, 0.0, ""])
        if fro > gd[0]:
            gd[0], gd[2] = fro, n
        gd[1] = max(gd[1], mx)
        if os.environ.get("PPRL_FIXTURE_DEBUG"):
            print(f"  {n:60s} |g| {g64.norm().item():.3e}  fro {fro:.2e}  max {mx:.2e}")
    assert dev["loss"] < 1e-4, dev
    # step 7 again, in NumPy float64 from the stored tensors
    cd_np, col_np = loss_numpy({k: v.numpy() for k, v in t.items()})
    dev["chamfer_numpy"] = abs(cd_np - r["chamfer"].item()) / cd_np
    assert dev["chamfer_numpy"] < 1e-5, dev
    if point_dim == 6:
        dev["colour_numpy"] = abs(col_np - r["colour"].item()) / col_np
        assert dev["colour_numpy"] < 1e-5, dev
    assert dev["stats"] < 1e-5, dev
    for grp, (fro, mx, _) in group_dev.items():
        assert fro < 1e-4, (name, grp, fro)
    for n, v in t.items():
        if v.dtype.is_floating_point:
            assert v.dtype == torch.float32, (name, n, v.dtype)
            assert torch.isfinite(v).all(), (name, n)
        if n.startswith(("grad.", "grad_sample.", "grad_norm.")):
            assert bool((v != 0).any()), f"{name}: {n} is all zero"

    meta = {
        "case": name, "seed": seed, "torch_version": torch.__version__,
        "P": point_dim, "state_dim": state_dim, "group_size": GROUP_SIZE, "ratio": "0.0625",
        "cloud_sizes": ",".join(str(n) for n in sizes), "centres_per_cloud": ",".join(str(g) for g in counts),
        "L": L, "embed_dim": D, "depth": enc.DEPTH, "decoder_depth": enc.DEPTH, "heads": HEADS,
        "mlp_ratio": enc.MLP_RATIO, "dropout": "0", "param_count": n_params,
        "weights": enc.WEIGHTS_FORMULA,
        "bn_running_init": "running_mean 0, running_var 1 (torch defaults); one train forward",
        "points": "xyz uniform [-0.9, 0.9), rgb uniform [0, 1) (NumPy RandomState(seed))",
        "patching": "as tests/data/encoder: FPS from index 0 (lowest index on ties), kNN 32 (ties by lower "
                    "index, centre first), G = ceil(float32(N) * float32(1/16)); global row indices",
        "tokenizer": "feats = [xyz - centre, rgb] (P=6) or xyz - centre (P=3); mlp_1 -> max -> cat[max, point] "
                     "-> mlp_2 -> max; BN train (batch stats over all patch points)",
        "morton": "q = int32(round_half_even(float32(p + 1) * 2^20)) & 0x1FFFFF per coordinate (float32); "
                  "spread: x=(x|x<<32)&0x1F00000000FFFF, (x|x<<16)&0x1F0000FF0000FF, (x|x<<8)&0x100F00F00F00F00F, "
                  "(x|x<<4)&0x10C30C30C30C30C3, (x|x<<2)&0x1249249249249249; code = S(qx)|S(qy)<<1|S(qz)<<2; "
                  "per cloud descending code, ties by lower index; morton_order = local patch index per slot",
        "padding": "tokens, centres, feats padded to L with -1 after reordering; key_padding[b,t] = t >= G_b",
        "random_mask": "N = G_b, K = int(float32(N)*float32(0.15)), M = int(float32(N-K)*float32(0.7)); "
                       "row = [K x F] + shuffle([M x T] + [(N-K-M) x F]) + [(M_max-M) x T] + [F to L]",
        "attn_mask": "triu(ones(L,L),1) | (row[None,:] & ~eye(L)), repeat_interleave(6, dim 0) [B*6,L,L], "
                     "plus key_padding_mask [B,L]; True = may not attend",
        "gpt_encoder": "x = cat[ones(B,1,384), tokens[:, :-1]], pos = cat[ones(B,1,384), PE(centres)[:, :-1]]; "
                       "3 blocks x = block(x + pos, masks) (transformer_encoder.*); gpt_encoder.norm -> encoder_out",
        "block": "x_in = x + pos; h = LN1(x_in); h += MHA(h; attn_mask, key_padding_mask); h2 = LN2(h); "
                 "x = h2 + MLP(h2)",
        "pe": "float32: w_k = 10000^(-k/64), u_c = 2*pi*p_c; d = 2*(64c+k): sin, +1: cos",
        "decoder": "dirs = [c_0, nan_to_num((c_t - c_{t-1}) / ||c_t - c_{t-1}||)] on the padded ordered "
                   "centres; 3 blocks x = block(x + PE(dirs), same masks); transformer_decoder.norm; "
                   "gpt_decoder.norm; prediction_head (Linear 384 -> 32P) -> prediction [B*L, 32P]",
        "loss": "pred, gt (padded ordered feats) = 0 at t >= G_b, (B*L, 32, P); d = dx*dx+dy*dy+dz*dz "
                "(pred_i - gt_j); chamfer = mean_groups(mean_i min_j d + mean_j min_i d); colour = "
                "mse(pred_rgb, gt_rgb[argmin_j d]) over B*L*32*3; loss = 0.5*chamfer + 0.1*colour (P=6) "
                "or 0.5*chamfer (P=3)",
        "grads": (f"d loss / d param for tokenizer., transformer_encoder., gpt_encoder., gpt_decoder., "
                  f"prediction_head.: n <= {enc.GRAD_FULL_MAX}: grad.NAME in full; else grad_sample.NAME = flat "
                  f"row-major grad at grad_index.NAME (I64) = 0, s, 2s, ... < n, s = n // {enc.GRAD_SAMPLES}; "
                  "grad_norm.NAME [1] = Frobenius norm and grad_sum.NAME [1] = sum of the full grad (float64 "
                  "from the float32 grad)"),
    }
    report = {"params": n_params, "G": counts, "L": L, "loss": r["loss"].item(), "chamfer": r["chamfer"].item(),
              "colour": r["colour"].item() if "colour" in r else None, "dev": dev, "group_dev": group_dev,
              "zero_grad": zero_grad, "flips": flips, "min_gap": min_gap, "relu_min": relu_min, "chamfer_gap": chamfer_gap,
              "knn_gap": knn_gap, "dup_codes": n_dup_codes,
              "mask_rows": ["".join("1" if v else "0" for v in row.tolist()) for row in random_mask]}
    return t, {k: str(v) for k, v in meta.items()}, report


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default=os.path.join(root, "tests", "data", "aux"))
    ap.add_argument("cases", nargs="*", help="subset of cases (default: all)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name in args.cases or list(CASES):
        tensors, metadata, rep = make_case(name, **CASES[name])
        path = os.path.join(args.out, name + ".safetensors")
        safetensors_io.save(path, tensors, metadata)
        verify(path, tensors, metadata)
        size = os.path.getsize(path)
        assert size < MAX_FILE_BYTES, (path, size)
        dev = rep["dev"]
        colour = f", colour {rep['colour']:.6f}" if rep["colour"] is not None else ""
        print(f"{name:9s} {size:9d} B  tensors={len(tensors)}  params={rep['params']}  G={rep['G']}  L={rep['L']}")
        print(f"{'':9s} loss {rep['loss']:.6f} (chamfer {rep['chamfer']:.6f}{colour})")
        print(f"{'':9s} f64 twin rel.: " + ", ".join(f"{k} {dev[k]:.1e}" for k in ("loss", "chamfer", "colour")
                                                   if k in dev)
              + f"; |encoder_out| abs {dev['encoder_out']:.1e}, prediction (max-abs/max) {dev['prediction']:.1e}, "
                f"running stats abs {dev['stats']:.1e}; NumPy step 7 from the file: chamfer "
                f"{dev['chamfer_numpy']:.1e}" + (f", colour {dev['colour_numpy']:.1e}" if "colour_numpy" in dev else ""))
        for grp, (fro, mx, worst) in rep["group_dev"].items():
            print(f"{'':9s}   grads {grp:20s} Frobenius rel. {fro:.1e} ({worst}), max-abs/max {mx:.1e}")
        print(f"{'':9s} zero true gradient (float noise): {'; '.join(rep['zero_grad'])}")
        print(f"{'':9s} max-pool argmax flips f32 vs f64 {rep['flips']}, min top-2 gap {rep['min_gap'][0]:.1e} / "
              f"{rep['min_gap'][1]:.1e}; ReLU sign flips 0, min |BN out| {rep['relu_min'][0]:.1e} / "
              f"{rep['relu_min'][1]:.1e}; min kNN rel. gap {rep['knn_gap']:.1e}; Chamfer min rel. gap "
              f"pred->gt {rep['chamfer_gap'][0]:.1e}, gt->pred {rep['chamfer_gap'][1]:.1e}; "
              f"duplicate Morton codes {rep['dup_codes']}")
        for b, row in enumerate(rep["mask_rows"]):
            print(f"{'':9s} random_mask[{b}] = {row}")


if __name__ == "__main__":
    main()
