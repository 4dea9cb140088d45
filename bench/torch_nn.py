#!/usr/bin/env python3
"""PyTorch peer of bench/bench_nn.cpp: the same transformer block (reference style, d 384, 6 heads, MLP ratio 3,
exact GELU) forward and forward+backward on B x 50 tokens, and Linear(512 -> 512) on 256 x 1600 rows, in GFLOP/s
with the same FLOP counts as the C++ benchmark. Medians over repetitions.

Run with Debian's torch and its fastest OpenBLAS kernels on this CPU, for this command alone:
    env -u OPENBLAS_L2_SIZE OPENBLAS_CORETYPE=Cooperlake OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 /usr/bin/python3 bench/torch_nn.py --threads 1
--bf16: PyTorch's own mixed precision, torch.autocast("cpu", dtype=torch.bfloat16), around every forward (the
peer of pprl's bf16 matmul precision).
"""
import argparse
import sys
import os
import contextlib
import statistics
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch_threads  # noqa: E402

THREADS = torch_threads.pin_threads(torch_threads.threads_from_argv())  # before torch loads OpenBLAS

import torch
import torch.nn as nn

D, H, R, L = 384, 6, 3, 50


class Block(nn.Module):
    def __init__(self):
        super().__init__()
        self.norm1 = nn.LayerNorm(D)
        self.attn = nn.MultiheadAttention(D, H, bias=True, batch_first=True)
        self.norm2 = nn.LayerNorm(D)
        self.fc1 = nn.Linear(D, R * D)
        self.fc2 = nn.Linear(R * D, D)
        self.act = nn.GELU()

    def forward(self, x):
        h = self.norm1(x)
        h = h + self.attn(h, h, h, need_weights=False)[0]
        h2 = self.norm2(h)
        return h2 + self.fc2(self.act(self.fc1(h2)))


def block_flops(tokens):
    linear = 2.0 * tokens * (4 * D * D + 2 * D * R * D)
    attention = 4.0 * tokens * L * D
    return linear + attention


def timeit(fn, reps, warmup=2):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--bf16", action="store_true", help="torch.autocast(cpu, bfloat16) around the forwards")
    args = ap.parse_args()

    def prec():
        return torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()

    pinned = torch_threads.check(torch, args.threads)
    torch.manual_seed(0)
    block = Block()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {'bf16 autocast' if args.bf16 else 'fp32'}")
    print(pinned)
    for B in (128, 512):
        x = torch.randn(B, L, D)
        dy = torch.randn(B, L, D)
        # eval + no_grad takes nn.MultiheadAttention's fused fast path, which fails under autocast in torch 1.13
        # ("expected scalar type BFloat16"): in bf16 the forward runs in train mode (no dropout here, same maths)
        block.train(args.bf16)
        with torch.no_grad(), prec():
            t = timeit(lambda: block(x), args.reps)
        print(f"block_forward B={B}: {t * 1e3:.2f} ms, {block_flops(B * L) / t * 1e-9:.1f} GFLOP/s")
        block.train()
        xg = x.clone().requires_grad_(True)

        def fb():
            block.zero_grad(set_to_none=False)
            xg.grad = None
            with prec():
                y = block(xg)
            y.float().backward(dy)

        t = timeit(fb, args.reps)
        print(f"block_forward_backward B={B}: {t * 1e3:.2f} ms, {3 * block_flops(B * L) / t * 1e-9:.1f} GFLOP/s")
    rows = 256 * 1600
    lin = nn.Linear(512, 512)
    x = torch.randn(rows, 512)
    with torch.no_grad(), prec():
        t = timeit(lambda: lin(x), args.reps)
    print(f"linear_forward: {t * 1e3:.1f} ms, {2 * rows * 512 * 512 / t * 1e-9:.1f} GFLOP/s")
    xg = x.clone().requires_grad_(True)
    dy = torch.randn(rows, 512)

    def lfb():
        lin.zero_grad(set_to_none=False)
        xg.grad = None
        with prec():
            y = lin(xg)
        y.float().backward(dy)

    t = timeit(lfb, args.reps)
    print(f"linear_forward_backward: {t * 1e3:.1f} ms, {6 * rows * 512 * 512 / t * 1e-9:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
