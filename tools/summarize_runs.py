#!/usr/bin/env python3
"""Summarises learning runs written by examples/train_pendulum (or any program using pprl's Trainer).

Reads RUNS/<name>_s<seed>/eval.csv, groups the runs by name, and prints a Markdown table of the mean evaluation
return at every evaluation step (mean over seeds, with the per-seed values), the final return per seed and the
wall-clock per run. With --svg FILE it also draws the learning curves (mean over seeds, each seed faint) as an
SVG file; with --copy DIR it copies every eval.csv to DIR/<name>_s<seed>.csv; --metric success tabulates and
plots the success rate (in %) instead of the return. Standard library only.

    python3 tools/summarize_runs.py runs/pendulum --svg bench/results/pendulum.svg --copy bench/results/pendulum
    python3 tools/summarize_runs.py runs/reach --metric success --svg bench/results/reach.svg
"""
import argparse
import csv
import os
import re
import shutil
import sys


def load(root):
    runs = {}
    for entry in sorted(os.listdir(root)):
        m = re.fullmatch(r"(.+)_s(\d+)", entry)
        path = os.path.join(root, entry, "eval.csv")
        if not m or not os.path.exists(path):
            continue
        with open(path) as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        runs.setdefault(m.group(1), {})[int(m.group(2))] = rows
    return runs


METRIC = "mean_return"  # or "success_rate" (--metric success)


def value(row):
    v = float(row[METRIC])
    return 100 * v if METRIC == "success_rate" else v


def fmt(x):
    return f"{x:.0f}"


def table(runs):
    out = []
    for name, seeds in runs.items():
        steps = sorted({int(r["env_steps"]) for rows in seeds.values() for r in rows})
        out.append(f"\n**{name}** ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}: "
                   f"{', '.join(str(s) for s in sorted(seeds))})\n")
        label = "success rate (%)" if METRIC == "success_rate" else "mean return"
        out.append(f"| env steps | {label} over seeds | per seed |")
        out.append("|---|---|---|")
        for st in steps:
            vals = []
            for s in sorted(seeds):
                for r in seeds[s]:
                    if int(r["env_steps"]) == st:
                        vals.append(value(r))
            if vals:
                out.append(f"| {st:,} | {fmt(sum(vals) / len(vals))} | {' / '.join(fmt(v) for v in vals)} |")
        finals = []
        for s in sorted(seeds):
            last = seeds[s][-1]
            finals.append(f"seed {s}: return {float(last['mean_return']):.1f} [{float(last['return_ci_low']):.1f}, "
                          f"{float(last['return_ci_high']):.1f}], success {100 * float(last['success_rate']):.0f} % "
                          f"at {int(last['env_steps']):,} steps, {float(last['wall_seconds']):.0f} s")
        episodes = seeds[sorted(seeds)[0]][-1].get("episodes", "?")
        out.append(f"\nFinal ({episodes} evaluation episodes, 95 % bootstrap CI of the return): " + "; ".join(finals) + ".")
    return "\n".join(out)


def svg(runs, path):
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"]
    W, H, L, R, T, B = 720, 420, 70, 170, 20, 50
    xmax = max(int(r["env_steps"]) for seeds in runs.values() for rows in seeds.values() for r in rows)
    if METRIC == "success_rate":
        ymin, ymax, ystep, ylabel = 0.0, 100.0, 20, "success rate (%)"
    else:
        ymin, ymax, ystep, ylabel = -1600.0, 0.0, 200, "mean evaluation return"
    X = lambda x: L + (W - L - R) * x / xmax
    Y = lambda y: T + (H - T - B) * (ymax - max(ymin, min(ymax, y))) / (ymax - ymin)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
             f'<rect width="{W}" height="{H}" fill="white"/>']
    for y in range(int(ymin), int(ymax) + 1, ystep):
        parts.append(f'<line x1="{L}" y1="{Y(y):.1f}" x2="{W - R}" y2="{Y(y):.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{L - 6}" y="{Y(y) + 4:.1f}" text-anchor="end">{y}</text>')
    for i in range(0, 6):
        x = xmax * i / 5
        parts.append(f'<text x="{X(x):.1f}" y="{H - B + 18}" text-anchor="middle">{int(x):,}</text>')
    parts.append(f'<text x="{(L + W - R) / 2}" y="{H - 10}" text-anchor="middle">environment steps</text>')
    parts.append(f'<text x="16" y="{(T + H - B) / 2}" transform="rotate(-90 16 {(T + H - B) / 2})" '
                 f'text-anchor="middle">{ylabel}</text>')
    parts.append(f'<rect x="{L}" y="{T}" width="{W - L - R}" height="{H - T - B}" fill="none" stroke="#444"/>')
    for k, (name, seeds) in enumerate(runs.items()):
        c = colours[k % len(colours)]
        for rows in seeds.values():
            pts = " ".join(f"{X(int(r['env_steps'])):.1f},{Y(value(r)):.1f}" for r in rows)
            parts.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-opacity="0.3"/>')
        steps = sorted({int(r["env_steps"]) for rows in seeds.values() for r in rows})
        mean = []
        for st in steps:
            v = [value(r) for rows in seeds.values() for r in rows if int(r["env_steps"]) == st]
            mean.append((st, sum(v) / len(v)))
        pts = " ".join(f"{X(s):.1f},{Y(v):.1f}" for s, v in mean)
        parts.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="2.5"/>')
        parts.append(f'<line x1="{W - R + 12}" y1="{T + 14 + 18 * k}" x2="{W - R + 32}" y2="{T + 14 + 18 * k}" '
                     f'stroke="{c}" stroke-width="2.5"/>')
        parts.append(f'<text x="{W - R + 38}" y="{T + 18 + 18 * k}">{name} ({len(seeds)})</text>')
    parts.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(parts) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="folder of <name>_s<seed>/eval.csv runs")
    ap.add_argument("--svg", help="write the learning curves to this SVG file")
    ap.add_argument("--copy", help="copy every eval.csv to this folder as <name>_s<seed>.csv")
    ap.add_argument("--metric", choices=["return", "success"], default="return",
                    help="tabulate and plot the mean return (default) or the success rate")
    args = ap.parse_args()
    global METRIC
    METRIC = "success_rate" if args.metric == "success" else "mean_return"
    runs = load(args.root)
    if not runs:
        sys.exit(f"summarize_runs: no <name>_s<seed>/eval.csv under {args.root}")
    print(table(runs))
    if args.svg:
        svg(runs, args.svg)
    if args.copy:
        os.makedirs(args.copy, exist_ok=True)
        for name, seeds in runs.items():
            for s in seeds:
                shutil.copy(os.path.join(args.root, f"{name}_s{s}", "eval.csv"), os.path.join(args.copy, f"{name}_s{s}.csv"))


if __name__ == "__main__":
    main()
