#!/usr/bin/env python3
"""Expected throughput of data-parallel SAC over R ranks, on paper, from measured figures.

An update over R ranks costs the rank's compute (measured on one rank, one thread, at the per-rank batch) plus its
collectives, which pprl does not overlap with compute: the two gradient all-reduces (encoder + critics, then the
actor: float32) and the small ones (BatchNorm moments and gradient sums, losses, the share check), modelled as

  ring all-reduce of m bytes:       2 (R - 1) alpha + 2 (R - 1) / R * m / bandwidth
  recursive doubling of m bytes:    ceil(log2 R) (alpha + m / bandwidth)

taking the cheaper of the two for each call (what Open MPI's tuned component picks, roughly: recursive doubling
for small messages, ring for large ones), with alpha the per-message latency of the network. Weak scaling: every
rank keeps its share of the batch, so the global batch grows with R; throughput = R * share / T(R) rows per
second, efficiency = T(1) / T(R). Strong scaling: the global batch stays at GLOBAL (the paper's 512) and each rank
takes GLOBAL / R rows, its compute taken as proportional to its rows (compute_ms * rows / share); updates per second
= 1 / T(R), efficiency = T(1) / (R T(R)).

Usage: allreduce_model.py FIGURES.json  (a list of {"agent", "share", "compute_ms", "grad_values": [critic, actor],
"small_calls", "small_bytes"}); prints a Markdown table per agent.
"""
import json
import math
import sys

NETWORKS = [  # (name, bandwidth in bytes/s, per-message latency in s)
    ("10 Gbit/s Ethernet (TCP, 25 us)", 10e9 / 8, 25e-6),
    ("25 Gbit/s Ethernet (RoCE, 5 us)", 25e9 / 8, 5e-6),
    ("100 Gbit/s InfiniBand (1.5 us)", 100e9 / 8, 1.5e-6),
]
RANKS = [1, 2, 8, 64, 512]


def allreduce_seconds(m, R, bw, alpha):
    if R == 1:
        return 0.0
    ring = 2 * (R - 1) * alpha + 2 * (R - 1) / R * m / bw
    rd = math.ceil(math.log2(R)) * (alpha + m / bw)
    return min(ring, rd)


GLOBAL = 512


def update_seconds(f, R, bw, alpha, rows=None):
    t = f["compute_ms"] / 1e3 * (1.0 if rows is None else rows / f["share"])
    for values in f["grad_values"]:
        t += allreduce_seconds(4 * values, R, bw, alpha)
    per_small = f["small_bytes"] / max(1, f["small_calls"])
    t += f["small_calls"] * allreduce_seconds(per_small, R, bw, alpha)
    return t


def main():
    figures = json.load(open(sys.argv[1]))
    for f in figures:
        print(f"\n{f['agent']}: {f['share']} rows per rank, {f['compute_ms']:.1f} ms compute per update, gradients of "
              f"{f['grad_values'][0]:,} + {f['grad_values'][1]:,} floats, {f['small_calls']} small collectives")
        print("\n| network | " + " | ".join(f"R = {R}" for R in RANKS) + " | 50 % efficiency at |")
        print("|---|" + "---|" * len(RANKS) + "---|")
        for name, bw, alpha in NETWORKS:
            t1 = update_seconds(f, 1, bw, alpha)
            cells = []
            for R in RANKS:
                t = update_seconds(f, R, bw, alpha)
                cells.append(f"{R * f['share'] / t:,.0f} rows/s ({100 * t1 / t:.0f} %)")
            half = next((R for R in (2 ** k for k in range(1, 21)) if t1 / update_seconds(f, R, bw, alpha) < 0.5), None)
            print(f"| {name} | " + " | ".join(cells) + f" | {'> 1M ranks' if half is None else f'{half} ranks'} |")
        print(f"\nStrong scaling at a global batch of {GLOBAL} (each rank {GLOBAL} / R rows): updates/s (efficiency)\n")
        print("| network | " + " | ".join(f"R = {R}" for R in RANKS) + " | 50 % efficiency at |")
        print("|---|" + "---|" * len(RANKS) + "---|")
        for name, bw, alpha in NETWORKS:
            t1 = update_seconds(f, 1, bw, alpha, GLOBAL)
            cells = []
            for R in RANKS:
                t = update_seconds(f, R, bw, alpha, GLOBAL / R)
                cells.append(f"{1 / t:.3g} ({100 * t1 / (R * t):.0f} %)")
            half = next((R for R in (2 ** k for k in range(1, 10)) if t1 / (R * update_seconds(f, R, bw, alpha, GLOBAL / R)) < 0.5), None)
            print(f"| {name} | " + " | ".join(cells) + f" | {'beyond 512 ranks (1 row each)' if half is None else f'{half} ranks ({GLOBAL // half} rows each)'} |")


if __name__ == "__main__":
    main()
