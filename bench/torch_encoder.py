#!/usr/bin/env python3
"""PyTorch peer of bench/bench_encoder.cpp: the reference encoder built from torch.nn (tools/gen_encoder_fixtures.py's
model: PyG-equivalent tokenizer, 3 reference blocks, sequence pooling, state projection), 800 points with colour,
50 patches, state 47. Batch-1 forward (eval, no_grad) and forward+backward of the embedding at batch 128 / 512
(train). The patches (FPS + kNN) are computed beforehand in numpy and NOT timed, which favours PyTorch (pprl's
figures include its FPS and kNN). Medians.

    env -u OPENBLAS_L2_SIZE OPENBLAS_CORETYPE=Cooperlake OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 /usr/bin/python3 bench/torch_encoder.py --threads 1
"""
import argparse
import contextlib
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch_threads  # noqa: E402

THREADS = torch_threads.pin_threads(torch_threads.threads_from_argv())  # before torch loads OpenBLAS

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
import gen_encoder_fixtures as ref  # noqa: E402


def make_inputs(B, seed):
    rs = np.random.RandomState(seed)
    pts = np.concatenate([np.concatenate([rs.uniform(-1, 1, (800, 3)), rs.uniform(0, 1, (800, 3))], 1)
                          for _ in range(B)]).astype(np.float32)
    offsets = np.arange(B + 1, dtype=np.int64) * 800
    # a timing peer needs a valid patching, not the fixtures' float32/float64 agreement (near-ties occur at B 512)
    centres, centre_offsets, groups, _ = ref.patching(pts, offsets, cross_check=False)
    return (torch.from_numpy(pts), torch.from_numpy(centres), torch.from_numpy(centre_offsets),
            torch.from_numpy(groups), torch.randn(B, 47))


def timeit(fn, reps, warmup=1):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batches", type=int, nargs="*", default=[128, 512])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--bf16", action="store_true", help="torch.autocast(cpu, bfloat16) around the forwards")
    args = ap.parse_args()

    def prec():
        return torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()

    pinned = torch_threads.check(torch, args.threads)
    torch.manual_seed(0)
    model = ref.Encoder(6, 47)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {'bf16 autocast' if args.bf16 else 'fp32'}")
    print(pinned)
    inp = make_inputs(1, 1)
    model.eval()
    # eval + no_grad takes nn.MultiheadAttention's fused fast path, which fails under autocast in torch 1.13
    # ("expected scalar type BFloat16"): in bf16 the batch-1 forward keeps grad mode on (eval mode, same maths)
    with (contextlib.nullcontext() if args.bf16 else torch.no_grad()), prec():
        t = timeit(lambda: model(*inp[:4], state=inp[4]), 20, warmup=3)
    print(f"encoder_forward_batch1: {t * 1e3:.2f} ms")
    model.train()
    for B in args.batches:
        inp = make_inputs(B, 2)
        g = torch.randn(B, 768)

        def fb():
            model.zero_grad(set_to_none=False)
            with prec():
                out, _ = model(*inp[:4], state=inp[4])
            out.float().backward(g)

        reps = args.reps if B <= 128 else 1
        t = timeit(fb, reps, warmup=1 if B <= 128 else 0)
        print(f"encoder_forward_backward B={B}: {t * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
