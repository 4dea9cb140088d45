#!/usr/bin/env python3
"""PyTorch peer timing of one PPRL+Aux encoder training step (the reference model of tools/gen_aux_fixtures.py).

The paper's setting: a batch of --batch (default 128) clouds of 800 points with colour (50 patches of 32 each),
state 47, embed 384, 3 shared encoder blocks + 3 decoder blocks, dropout 0.1 in the attention probabilities and
after the MLP's GELU in every block, train mode (BN batch statistics). One timed iteration:
  - zero_grad (set_to_none=False);
  - the RL embedding: tokenizer -> padding -1 -> 3 shared blocks without masks -> pooling (+) state_embedder,
    [B, 768] (gen_encoder_fixtures.Encoder.forward with padding_value=-1);
  - the aux reconstruction on the same patches with its own tokenizer call (gen_aux_fixtures.aux_forward:
    Morton order, random mask drawn with torch.randperm, causal + random attention masks, GPT encoder,
    relative-direction decoder, prediction head, Chamfer + colour loss, 0.5 CD + 0.1 MSE);
  - backward of (embedding * g).sum() + aux loss (g fixed random [B, 768]).
The patching (FPS from index 0 + kNN 32) is computed beforehand in NumPy and NOT timed, which favours PyTorch
(the reference runs torch_cluster's FPS/kNN each step). The Morton order and the masks are computed inside the
timed region, in torch, as the reference does. The weights are torch's default initialisation.
--aux-only times the reconstruction alone (its tokenizer call, blocks, head, loss, backward).
Prints each repetition and the median over --reps (after one warm-up iteration), then a parseable line
`torch_aux B=<batch> threads=<threads> aux_only=<0|1> median_s=<seconds>`.

    env -u OPENBLAS_L2_SIZE OPENBLAS_CORETYPE=Cooperlake OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 /usr/bin/python3 bench/torch_aux.py --threads 1 --reps 3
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

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch_encoder  # noqa: E402  (also puts tools/ on sys.path)
import gen_aux_fixtures as aux  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--aux-only", action="store_true",
                    help="time the reconstruction alone (no RL embedding), forward + backward of the aux loss")
    ap.add_argument("--bf16", action="store_true", help="torch.autocast(cpu, bfloat16) around the forwards")
    args = ap.parse_args()
    prec = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if args.bf16 else contextlib.nullcontext
    pinned = torch_threads.check(torch, args.threads)
    torch.manual_seed(0)
    B = args.batch
    model = aux.AuxModel(6, 47, dropout=0.1)
    model.train()
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == aux.PAPER_PARAMS_AUX, n_params
    pts, centres, centre_offsets, groups, state = torch_encoder.make_inputs(B, 2)
    g = torch.randn(B, 2 * aux.D)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, B {B}, params {n_params}, "
          f"patches {len(centres)} ({len(centres) // B} per cloud), dropout 0.1, train mode, "
          f"{'bf16 autocast' if args.bf16 else 'fp32'}")
    print(pinned)

    def step():
        model.zero_grad(set_to_none=False)
        with prec():
            r = aux.aux_forward(model, pts, centres, centre_offsets, groups)
            if not args.aux_only:
                emb, _ = model(pts, centres, centre_offsets, groups, state=state, padding_value=aux.PADDING)
        if args.aux_only:
            r["loss"].float().backward()
        else:
            ((emb.float() * g).sum() + r["loss"].float()).backward()
        return r["loss"].item()

    for i in range(args.warmup):
        t0 = time.perf_counter()
        loss = step()
        print(f"warm-up {i}: {time.perf_counter() - t0:.2f} s (aux loss {loss:.4f})", flush=True)
    ts = []
    for i in range(args.reps):
        t0 = time.perf_counter()
        loss = step()
        ts.append(time.perf_counter() - t0)
        print(f"rep {i}: {ts[-1]:.2f} s (aux loss {loss:.4f})", flush=True)
    med = statistics.median(ts)
    what = "aux loss alone" if args.aux_only else "RL embedding + aux loss"
    print(f"PPRL+Aux training step ({what}, forward + backward) B={B}: median {med:.2f} s over {args.reps} reps")
    print(f"torch_aux B={B} threads={args.threads} aux_only={int(args.aux_only)} median_s={med:.3f}")


if __name__ == "__main__":
    main()
