#!/usr/bin/env python3
"""Summarises learning runs written by examples/train_pendulum, examples/dart/train (or any program using pprl's
Trainer), with the statistics of tools/eval_stats.py (the same as pprl::rl in include/pprl/rl/evaluation.hpp).

Each ROOT is one task's folder: runs ROOT/<name>_s<seed>/eval.csv (as scripts/learn_dart.sh writes them, the name
being the encoder) or copies ROOT/<name>_s<seed>.csv (as --copy writes them). The task is the run's run.conf
`task=` where there is one, else ROOT's folder name. Runs are grouped by task and name. For each group it prints:

- a Markdown table of the evaluations over training: at every evaluation step the mean over seeds of the mean
  return (or, with --metric success, of the success rate in %), with 2 seeds or more its 95 % stratified-bootstrap
  interval over seeds, and the per-seed values;
- "Final": per seed, the last evaluation's mean return with its 95 % bootstrap interval over the episodes (from
  eval.csv), its success rate with the 95 % Wilson interval over its episodes (k of n successes), the steps and
  the wall-clock;
- "Over runs": the mean over runs of the final success rate (and of the final return with --metric return) with
  its 95 % stratified-bootstrap percentile interval over runs (rliable's method, 50,000 resamples, seed 12345),
  and the interquartile mean with its interval when there are 5 or more runs;
- for each evaluation by examples/evaluate in ROOT, its --csv file (<name>_eval_<geometry>.csv as
  scripts/learn_dart.sh writes it; any other CSV with its columns, e.g. scripts/baselines_dart.sh's
  <task>_<policy>_held_out.csv, is grouped by its task and policy columns) or else its output saved as
  <name>_eval_<geometry>.txt: the same per run (success k of n with its Wilson interval) and over runs.

With several ROOTs (tasks) it ends with "Across tasks": per name present in more than one task, the mean over
tasks of the mean over runs of the final success rate (and of each evaluation geometry's success rate where every
task has one), with its stratified-bootstrap interval (runs resampled within each task), and the IQM of all runs
when there are 5 or more.

With --svg FILE it also draws the learning curves (mean over seeds, its 95 % interval over seeds as a band, each
seed faint) as an SVG file; with --copy DIR it copies every eval.csv to DIR/<name>_s<seed>.csv and every
evaluation output to DIR (DIR/<task>/ with several ROOTs); --metric success tabulates and plots the success rate
(in %) instead of the return. Needs numpy.

    python3 tools/summarize_runs.py runs/pendulum --svg bench/results/pendulum.svg --copy bench/results/pendulum
    python3 tools/summarize_runs.py runs/reach --metric success --svg bench/results/reach.svg
    python3 tools/summarize_runs.py bench/results/reach bench/results/push bench/results/open_drawer --metric success
"""
import argparse
import csv
import os
import re
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import eval_stats  # noqa: E402

LEVEL = 0.95
RESAMPLES = 50000
SEED = 12345


def read_conf(path):
    kv = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                if "=" in line:
                    k, v = line.rstrip("\n").split("=", 1)
                    kv[k] = v
    return kv


# examples/evaluate's line per run, in its current and its earlier form:
#   "<run> (<policy>): success 96.0% [95% Wilson 86.5, 98.9] over 50 episodes, mean return ..."
#   "<run> (<encoder>): success rate 96% [90, 100], mean return -3.1 [-3.9, -2.4] over 50 episodes"
# a count "(k of n" or "k/n" after the rate is used where the line has one, else round(rate * n / 100).
RUN_LINE = re.compile(r"^(?P<run>.+?) \((?P<policy>[^()]*)\): success(?: rate)? (?P<rate>[\d.]+) ?%(?P<rest>.*?)"
                      r" over (?P<n>\d+) episodes")
COUNT = re.compile(r"\((\d+) of (\d+)|(\d+)/(\d+)")
# its last line: "<task>, <geometry> geometries[, <policy> policy], <r> runs x <n> <mode> episodes...: success..."
SUMMARY_LINE = re.compile(r"^(?P<task>[^,]+), (?P<geo>.+?) geometries, (?:[^,]+ policy, )?(?P<runs>\d+) runs x "
                          r"(?P<n>\d+) (?P<mode>\w+) episodes[^:]*: success(?: rate| over runs)? (?P<rate>[\d.]+) ?%")
EVAL_CSV_COLUMNS = {"run", "seed", "task", "geometry", "episodes", "success_rate"}


def successes_of(rate_percent, n, rest=""):
    m = COUNT.search(rest)
    if m:
        k, total = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        if int(total) == n:
            return int(k)
    return int(round(float(rate_percent) * n / 100))


def run_seed(run):
    s = re.search(r"(?:_s|seed )(\d+)/?$", run)
    return int(s.group(1)) if s else None


def read_eval_text(path):
    """The runs of one evaluate output (stdout): a list of (seed or None, successes, episodes), and the mode."""
    runs, summary = [], None
    with open(path) as f:
        for line in f:
            m = RUN_LINE.match(line.strip())
            if m:
                n = int(m.group("n"))
                runs.append((run_seed(m.group("run")), successes_of(m.group("rate"), n, m.group("rest")), n))
                continue
            m = SUMMARY_LINE.match(line.strip())
            if m:
                summary = m
    if not runs and summary is not None and int(summary.group("runs")) == 1:
        n = int(summary.group("n"))  # an output of one run with only its summary line: the line is the run's
        runs.append((None, successes_of(summary.group("rate"), n), n))
    return runs, (summary.group("mode") if summary is not None else None)


def read_eval_csv(path):
    """The rows of one evaluate --csv file grouped: {(task, policy, geometry): [(seed, successes, episodes)]}."""
    out = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            n = int(row["episodes"])
            seed = int(row["seed"]) if row.get("seed", "").isdigit() else run_seed(row["run"])
            key = (row["task"], row.get("policy", "?"), row["geometry"])
            out.setdefault(key, []).append((seed, int(round(float(row["success_rate"]) * n)), n))
    return out


def new_group():
    return {"seeds": {}, "src": {}, "evals": {}}


def load(root):
    """{(task, name): {"seeds": {seed: eval.csv rows}, "src": {seed: path},
    "evals": {geometry: (runs [(seed, successes, episodes)], mode or None, [paths])}}}."""
    groups = {}
    default_task = os.path.basename(os.path.normpath(root))
    entries = sorted(os.listdir(root))
    eval_csvs = []
    for entry in entries:
        full = os.path.join(root, entry)
        m = re.fullmatch(r"(.+)_s(\d+)", entry)
        if m and os.path.isdir(full):
            path, conf = os.path.join(full, "eval.csv"), read_conf(os.path.join(full, "run.conf"))
        elif entry.endswith(".csv") and os.path.isfile(full):
            with open(full) as f:
                header = set(next(csv.reader(f), []))
            if EVAL_CSV_COLUMNS <= header:
                eval_csvs.append(entry)
                continue
            m = re.fullmatch(r"(.+)_s(\d+)\.csv", entry)
            path, conf = full, {}
        else:
            continue
        if not m or not os.path.exists(path):
            continue
        with open(path) as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        g = groups.setdefault((conf.get("task", default_task), m.group(1)), new_group())
        g["seeds"][int(m.group(2))] = rows
        g["src"][int(m.group(2))] = path
    # evaluation outputs: evaluate --csv files (exact counts), else its stdout saved as <name>_eval_<geometry>.txt
    covered = set()
    for entry in eval_csvs:
        m = re.fullmatch(r"(.+)_eval_(.+)\.csv", entry)
        for (task, policy, geo), runs in read_eval_csv(os.path.join(root, entry)).items():
            name = m.group(1) if m else policy
            key = (task, name)
            if not m and key not in groups:
                key = next((k for k in groups if k[1] == name), key)
            g = groups.setdefault(key, new_group())
            prev = g["evals"].get(geo, ([], None, []))
            g["evals"][geo] = (prev[0] + runs, prev[1], prev[2] + [os.path.join(root, entry)])
        covered.add(entry[:-4])
    for entry in entries:
        m = re.fullmatch(r"(.+)_eval_(.+)\.txt", entry)
        if not m or entry[:-4] in covered:
            continue
        runs, mode = read_eval_text(os.path.join(root, entry))
        if not runs:
            continue
        key = next((k for k in groups if k[1] == m.group(1)), (default_task, m.group(1)))
        g = groups.setdefault(key, new_group())
        g["evals"][m.group(2)] = (runs, mode, [os.path.join(root, entry)])
    # the mode of a CSV evaluation, from its stdout beside it
    for g in groups.values():
        for geo, (runs, mode, paths) in list(g["evals"].items()):
            if mode is None:
                for p in paths:
                    txt = p[:-4] + ".txt"
                    if p.endswith(".csv") and os.path.exists(txt):
                        mode = read_eval_text(txt)[1] or mode
                g["evals"][geo] = (runs, mode, paths)
    return groups


METRIC = "mean_return"  # or "success_rate" (--metric success)


def value(row):
    v = float(row[METRIC])
    return 100 * v if METRIC == "success_rate" else v


def fmt(x):
    return f"{x:.0f}"


def pct(e):
    """(mean, low, high) as 'mean % [low, high]' in percent."""
    return f"{100 * e[0]:.1f} % [{100 * e[1]:.1f}, {100 * e[2]:.1f}]"


def num(e):
    return f"{e[0]:.1f} [{e[1]:.1f}, {e[2]:.1f}]"


def final_success(row):
    """(successes, episodes) of an eval.csv row, or None without an episode count."""
    try:
        n = int(row["episodes"])
    except (KeyError, ValueError):
        return None
    return int(round(float(row["success_rate"]) * n)), n


def over_runs(scores, as_percent):
    """The mean over runs with its stratified-bootstrap interval, and the IQM from 5 runs, as text."""
    show = pct if as_percent else num
    if len(scores) == 1:
        return f"{show((scores[0], scores[0], scores[0])).split(' [')[0]} (one run: no interval over runs)"
    s = eval_stats.summarize_runs(scores, LEVEL, RESAMPLES, SEED)
    text = f"mean {show(s['mean'])}"
    if s["iqm"] is not None:
        text += f", IQM {show(s['iqm'])}"
    return text


def curve(seeds):
    """[(env steps, per-seed values in seed order, (mean, low, high) over seeds or None for one seed)]: the mean over
    runs at each evaluation step with its stratified-bootstrap interval over runs."""
    out = []
    for st in sorted({int(r["env_steps"]) for rows in seeds.values() for r in rows}):
        vals = [value(r) for s in sorted(seeds) for r in seeds[s] if int(r["env_steps"]) == st]
        est = eval_stats.mean_over_runs(vals, LEVEL, RESAMPLES, SEED) if len(vals) > 1 else None
        out.append((st, vals, est))
    return out


def group_label(key, several_tasks):
    return f"{key[0]}/{key[1]}" if several_tasks else key[1]


def table(groups):
    out = []
    several = len({k[0] for k in groups}) > 1
    for key, g in groups.items():
        seeds = g["seeds"]
        name = group_label(key, several)
        if seeds:
            out.append(f"\n**{name}** ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}: "
                       f"{', '.join(str(s) for s in sorted(seeds))})\n")
            label = "success rate (%)" if METRIC == "success_rate" else "mean return"
            band = len(seeds) > 1
            out.append(f"| env steps | {label} over seeds |{' 95 % CI over seeds |' if band else ''} per seed |")
            out.append("|---|---|---|---|" if band else "|---|---|---|")
            for st, vals, est in g["curve"]:
                ci = (f" [{fmt(est[1])}, {fmt(est[2])}] |" if est else " - |") if band else ""
                out.append(f"| {st:,} | {fmt(sum(vals) / len(vals))} |{ci} {' / '.join(fmt(v) for v in vals)} |")
            finals, rates, returns = [], [], []
            for s in sorted(seeds):
                last = seeds[s][-1]
                ks = final_success(last)
                if ks is not None:
                    w = eval_stats.wilson_interval(ks[0], ks[1], LEVEL)
                    success = f"success {pct(w)} ({ks[0]} of {ks[1]})"
                else:
                    success = f"success {100 * float(last['success_rate']):.0f} %"
                rates.append(float(last["success_rate"]))
                returns.append(float(last["mean_return"]))
                finals.append(f"seed {s}: return {float(last['mean_return']):.1f} [{float(last['return_ci_low']):.1f}, "
                              f"{float(last['return_ci_high']):.1f}], {success} "
                              f"at {int(last['env_steps']):,} steps, {float(last['wall_seconds']):.0f} s")
            episodes = seeds[sorted(seeds)[0]][-1].get("episodes", "?")
            out.append(f"\nFinal ({episodes} evaluation episodes; 95 % bootstrap CI over the episodes of the return, "
                       f"95 % Wilson CI of the success rate): " + "; ".join(finals) + ".")
            line = f"\nOver the {len(seeds)} run{'s' if len(seeds) > 1 else ''} (95 % stratified-bootstrap CI " \
                   f"over runs): final success rate {over_runs(rates, True)}"
            if METRIC == "mean_return":
                line += f"; final return {over_runs(returns, False)}"
            out.append(line + ".")
        for geo, (runs, mode, paths) in sorted(g["evals"].items()):
            if not seeds:
                out.append(f"\n**{name}**")
            what = f"{geo} geometries" + (f", {mode} episodes" if mode else "")
            per_run = "; ".join(f"{'seed ' + str(s) if s is not None else 'run'}: "
                                f"{pct(eval_stats.wilson_interval(k, n, LEVEL))} ({k} of {n})" for s, k, n in runs)
            out.append(f"\nEvaluation {', '.join(os.path.basename(p) for p in paths)} ({what}), success rate per "
                       f"run with its 95 % Wilson CI: {per_run}. Over the {len(runs)} run{'s' if len(runs) > 1 else ''}"
                       f" (95 % stratified-bootstrap CI over runs): {over_runs([k / n for _, k, n in runs], True)}.")
    if several:
        out.append(across_tasks(groups))
    return "\n".join(out)


def across_tasks(groups):
    """Per name present in several tasks: the stratified bootstrap over runs, stratified by task."""
    out = ["\n**Across tasks** (mean over tasks of the mean over runs, IQM of all runs from 5; 95 % stratified-"
           "bootstrap CI, runs resampled within each task)\n",
           "| name | scores | tasks | runs | mean | IQM |", "|---|---|---|---|---|---|"]
    names = sorted({k[1] for k in groups})
    rows = 0
    for name in names:
        keys = [k for k in groups if k[1] == name]
        if len(keys) < 2:
            continue
        sources = {"final success (training evaluations)": []}
        for k in keys:
            seeds = groups[k]["seeds"]
            sources["final success (training evaluations)"].append(
                [float(seeds[s][-1]["success_rate"]) for s in sorted(seeds)])
        geos = set.intersection(*(set(groups[k]["evals"]) for k in keys))
        for geo in sorted(geos):
            sources[f"success, {geo} geometries"] = [[kk / n for _, kk, n in groups[k]["evals"][geo][0]] for k in keys]
        for label, by_task in sources.items():
            if any(not t for t in by_task):
                continue
            total = sum(len(t) for t in by_task)
            mean = eval_stats.stratified_bootstrap(by_task, "mean", LEVEL, RESAMPLES, SEED)
            iqm = eval_stats.stratified_bootstrap(by_task, "iqm", LEVEL, RESAMPLES, SEED) if total >= 5 else None
            note = " (one run per task: no interval over runs)" if total == len(by_task) else ""
            out.append(f"| {name} | {label} | {', '.join(k[0] for k in keys)} | {total} | {pct(mean)}{note} | "
                       f"{pct(iqm) if iqm else '-'} |")
            rows += 1
    return "\n".join(out) if rows else ""


def svg(groups, path):
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"]
    W, H, L, R, T, B = 720, 420, 70, 170, 20, 50
    curves = {k: g for k, g in groups.items() if g["seeds"]}
    several = len({k[0] for k in curves}) > 1
    xmax = max(st for g in curves.values() for st, _, _ in g["curve"])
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
    for k, (key, g) in enumerate(curves.items()):
        c, seeds = colours[k % len(colours)], g["seeds"]
        band = [(st, est) for st, _, est in g["curve"] if est is not None]
        if len(band) > 1:  # the 95 % interval over runs of the mean
            pts = " ".join(f"{X(st):.1f},{Y(e[2]):.1f}" for st, e in band)
            back = " ".join(f"{X(st):.1f},{Y(e[1]):.1f}" for st, e in reversed(band))
            parts.append(f'<polygon points="{pts} {back}" fill="{c}" fill-opacity="0.15" stroke="none"/>')
        for rows in seeds.values():
            pts = " ".join(f"{X(int(r['env_steps'])):.1f},{Y(value(r)):.1f}" for r in rows)
            parts.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-opacity="0.3"/>')
        mean = [(st, sum(v) / len(v)) for st, v, _ in g["curve"]]
        pts = " ".join(f"{X(s):.1f},{Y(v):.1f}" for s, v in mean)
        parts.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="2.5"/>')
        parts.append(f'<line x1="{W - R + 12}" y1="{T + 14 + 18 * k}" x2="{W - R + 32}" y2="{T + 14 + 18 * k}" '
                     f'stroke="{c}" stroke-width="2.5"/>')
        parts.append(f'<text x="{W - R + 38}" y="{T + 18 + 18 * k}">{group_label(key, several)} ({len(seeds)})</text>')
    parts.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(parts) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("roots", nargs="+", metavar="root",
                    help="a task's folder of <name>_s<seed>/eval.csv runs (or <name>_s<seed>.csv copies)")
    ap.add_argument("--svg", help="write the learning curves to this SVG file")
    ap.add_argument("--copy", help="copy every eval.csv to this folder as <name>_s<seed>.csv, and the evaluation "
                                   "outputs <name>_eval_<geometry>.txt")
    ap.add_argument("--metric", choices=["return", "success"], default="return",
                    help="tabulate and plot the mean return (default) or the success rate")
    args = ap.parse_args()
    global METRIC
    METRIC = "success_rate" if args.metric == "success" else "mean_return"
    groups = {}
    for root in args.roots:
        if not os.path.isdir(root):
            sys.exit(f"summarize_runs: {root} is not a folder")
        for key, g in load(root).items():
            if key not in groups:
                groups[key] = g
                continue
            old = groups[key]  # evaluation outputs in one root, the runs in another: one group
            if (old["seeds"] and g["seeds"]) or set(old["evals"]) & set(g["evals"]):
                sys.exit(f"summarize_runs: runs of {key[0]}/{key[1]} in more than one root")
            old["seeds"].update(g["seeds"])
            old["src"].update(g["src"])
            old["evals"].update(g["evals"])
    for g in groups.values():
        g["curve"] = curve(g["seeds"])
    if not any(g["seeds"] for g in groups.values()):
        sys.exit(f"summarize_runs: no <name>_s<seed>/eval.csv under {', '.join(args.roots)}")
    print(table(groups))
    if args.svg:
        svg(groups, args.svg)
    if args.copy:
        several = len(args.roots) > 1
        for (task, name), g in groups.items():
            dest = os.path.join(args.copy, task) if several else args.copy
            os.makedirs(dest, exist_ok=True)
            for s, src in g["src"].items():
                target = os.path.join(dest, f"{name}_s{s}.csv")
                if os.path.abspath(src) != os.path.abspath(target):
                    shutil.copy(src, target)
            for _, _, paths in g["evals"].values():
                for src in paths + [p[:-4] + ".txt" for p in paths if p.endswith(".csv")]:
                    target = os.path.join(dest, os.path.basename(src))
                    if os.path.exists(src) and os.path.abspath(src) != os.path.abspath(target):
                        shutil.copy(src, target)


if __name__ == "__main__":
    main()
