#!/usr/bin/env python3
"""Reference values for tests/test_evaluation.cpp, computed by code of its own, and a check of tools/eval_stats.py.

The expected numbers in tests/test_evaluation.cpp are the ones this script prints; run it to regenerate them:

    /usr/bin/python3 tools/check_evaluation_stats.py

Nothing here shares code with the C++ implementation (include/pprl/rl/evaluation.hpp) or with tools/eval_stats.py:

- the normal quantile by bisection on math.erfc (and compared with statistics.NormalDist);
- the Wilson interval as the two roots of its quadratic, (1 + z^2/n) p^2 - (2 k/n + z^2/n) p + (k/n)^2 = 0;
- the Clopper-Pearson interval by bisection on the binomial tail in exact rational arithmetic (fractions.Fraction,
  math.comb; every bisection midpoint is a dyadic rational, so each tail is exact);
- the interquartile mean as a 25 % trimmed mean (sorted, floor(n / 4) values dropped at each end);
- the stratified bootstrap distribution enumerated exactly: with n_t runs in task t there are prod_t n_t^n_t equally
  likely replicates (each task's runs resampled with replacement, the tasks apart); the statistic of each is an
  exact Fraction, and the percentile interval's limit as the number of resamples grows is the population
  quantile F^-1(q) = min{v : P(stat <= v) >= q} at q = (1 - level) / 2 and (1 + level) / 2. The script prints the
  distance ("margin") of q from the nearest step of the distribution function: when it is many standard errors of
  an empirical CDF of 50,000 resamples (sqrt(q (1 - q) / 50000) = 0.0007 at q = 0.025), a Monte-Carlo percentile
  interval of 50,000 resamples equals the exact one with near certainty (both neighbouring order statistics fall
  on the same atom).

It then checks tools/eval_stats.py (Wilson, Clopper-Pearson, IQM to 1e-9; its Monte-Carlo stratified bootstrap
against the exact intervals) and exits non-zero on a mismatch. Needs numpy (for eval_stats only).
"""
import itertools
import math
import os
import statistics
import sys
from fractions import Fraction

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- reference implementations

def ref_upper_normal_quantile(tail):
    """z with P(Z > z) = tail, by bisection on erfc (0.5 erfc(z / sqrt 2) is decreasing in z)."""
    lo, hi = -40.0, 40.0
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if 0.5 * math.erfc(mid / math.sqrt(2.0)) > tail:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def ref_wilson(k, n, level):
    z = ref_upper_normal_quantile((1 - level) / 2)
    ph = k / n
    a = 1 + z * z / n
    b = -(2 * ph + z * z / n)
    c = ph * ph
    disc = math.sqrt(max(0.0, b * b - 4 * a * c))
    # the numerically stable pair of roots
    q = -0.5 * (b - disc)  # b < 0, so -b + disc has no cancellation
    r1, r2 = q / a, (c / q if q != 0 else 0.0)
    return ph, min(r1, r2), max(r1, r2)


def exact_binom_tail_ge(k, n, p):
    """P(X >= k) for X ~ Binomial(n, p) with p a Fraction, exactly."""
    return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k, n + 1))


def ref_clopper_pearson(k, n, level):
    tail = Fraction(1 - level) / 2  # the float's exact value
    def solve(f, increasing):
        lo, hi = Fraction(0), Fraction(1)
        for _ in range(64):  # |hi - lo| = 2^-64
            mid = (lo + hi) / 2
            if (f(mid) < tail) == increasing:
                lo = mid
            else:
                hi = mid
        return float((lo + hi) / 2)
    low = 0.0 if k == 0 else solve(lambda p: exact_binom_tail_ge(k, n, p), True)          # P(X >= k) = tail
    high = 1.0 if k == n else solve(lambda p: 1 - exact_binom_tail_ge(k + 1, n, p), False)  # P(X <= k) = tail
    return k / n, low, high


def ref_trimmed(values):
    v = sorted(values)
    cut = len(v) // 4
    kept = v[cut:len(v) - cut]
    return sum(kept) / len(kept)


def ref_statistic(tasks, agg):
    if agg == "mean":
        return sum(sum(t) / len(t) for t in tasks) / len(tasks)
    return ref_trimmed([x for t in tasks for x in t])


def ref_exact_bootstrap(tasks, agg, level):
    """Exact percentile-interval limits of the stratified bootstrap; tasks hold Fractions."""
    per_task = [list(itertools.product(t, repeat=len(t))) for t in tasks]
    counts = {}
    total = 0
    for combo in itertools.product(*per_task):
        s = ref_statistic([list(c) for c in combo], agg)
        counts[s] = counts.get(s, 0) + 1
        total += 1
    atoms = sorted(counts)
    cdf, acc = [], 0
    for a in atoms:
        acc += counts[a]
        cdf.append(Fraction(acc, total))
    tail = Fraction(1 - level) / 2
    out, margin = [], 1.0
    for q in (tail, 1 - tail):
        out.append(next(a for a, F in zip(atoms, cdf) if F >= q))
        margin = min(margin, min(float(abs(F - q)) for F in cdf))
    return float(ref_statistic(tasks, agg)), float(out[0]), float(out[1]), total, len(atoms), margin


# ---------------------------------------------------------------- the cases

BINOMIAL_CASES = [(0, 10, 0.95), (10, 10, 0.95), (5, 10, 0.95), (1, 20, 0.95), (19, 20, 0.95), (20, 20, 0.95),
                  (37, 50, 0.95), (0, 1, 0.95), (3, 10, 0.90)]

IQM_CASES = [[4, 1, 3, 2], [5, 1, 4, 2, 3], [8, 1, 7, 2, 6, 3, 5, 4], [9, 1, 8, 2, 7, 3, 6, 4, 5],
             [1, 1, 2, 2, 2, 3, 100, -50], [0.5, 0.5, 0.5, 1, 1, 0, 0, 0.5, 0.5], [3], [2, 7], [1, 2, 9]]

# (name, scores by task as decimal strings, aggregate, level)
BOOTSTRAP_CASES = [
    ("one task, 3 runs, mean", [["0.2", "0.5", "0.9"]], "mean", 0.95),
    ("one task, 4 runs, mean", [["0.1", "0.4", "0.45", "1.0"]], "mean", 0.95),
    ("one task, 4 runs, mean, level 0.8", [["0.1", "0.4", "0.45", "1.0"]], "mean", 0.80),
    ("two tasks, 2 and 3 runs, mean", [["0.0", "1.0"], ["0.2", "0.3", "0.9"]], "mean", 0.95),
    ("one task, 5 runs, iqm", [["0.1", "0.3", "0.35", "0.8", "1.0"]], "iqm", 0.95),
    ("two tasks, 2 and 3 runs, iqm", [["0.0", "1.0"], ["0.2", "0.3", "0.9"]], "iqm", 0.95),
    ("stratified: task A zeros, task B ones, mean", [["0", "0"], ["1", "1"]], "mean", 0.95),
    ("stratified: task A zeros, task B ones, iqm", [["0", "0"], ["1", "1"]], "iqm", 0.95),
]


def main():
    failures = []
    print("// normal quantiles (bisection on erfc; statistics.NormalDist in brackets)")
    for p in (0.975, 0.95, 0.5, 0.025, 1e-10, 0.9):
        z = -ref_upper_normal_quantile(p) if p < 0.5 else ref_upper_normal_quantile(1 - p)
        if p == 0.5:
            z = 0.0
        nd = statistics.NormalDist().inv_cdf(p)
        print(f"//   p = {p!r}: {z!r}  [{nd!r}]")
        if abs(z - nd) > 1e-12 * max(1.0, abs(z)):
            failures.append(f"normal quantile {p}: bisection {z} vs NormalDist {nd}")

    print("\n// {successes, trials, level, wilson low, wilson high, clopper-pearson low, clopper-pearson high}")
    wilson, cp = {}, {}
    for k, n, level in BINOMIAL_CASES:
        _, wl, wh = ref_wilson(k, n, level)
        _, cl, ch = ref_clopper_pearson(k, n, level)
        wilson[(k, n, level)], cp[(k, n, level)] = (wl, wh), (cl, ch)
        print(f"{{{k}, {n}, {level}, {wl:.12g}, {wh:.12g}, {cl:.12g}, {ch:.12g}}},")
    # closed forms (hand work) for the ends
    z = ref_upper_normal_quantile(0.025)
    for n in (10, 20):
        hand = n / (n + z * z)  # Wilson low of n/n: (1 + z^2/(2n) - z^2/(2n)) / (1 + z^2/n)
        if abs(wilson[(n, n, 0.95)][0] - hand) > 1e-12:
            failures.append(f"Wilson {n}/{n} low {wilson[(n, n, 0.95)][0]} vs n/(n+z^2) {hand}")
    for n in (10, 1):
        hand = 1 - 0.025 ** (1 / n)
        if abs(cp[(0, n, 0.95)][1] - hand) > 1e-12:
            failures.append(f"Clopper-Pearson 0/{n} high {cp[(0, n, 0.95)][1]} vs 1-(alpha/2)^(1/n) {hand}")

    print("\n// interquartile means: {values} -> iqm (floor(n/4) dropped at each end)")
    iqms = []
    for v in IQM_CASES:
        m = ref_trimmed([Fraction(x) for x in v])
        iqms.append(float(m))
        print(f"//   {v} (n = {len(v)}, cut {len(v) // 4}): {float(m)!r} = {m}")

    print("\n// exact stratified bootstrap: case, point, low, high (replicates, distinct values, margin)")
    exact = []
    for name, tasks, agg, level in BOOTSTRAP_CASES:
        ft = [[Fraction(x) for x in t] for t in tasks]
        point, lo, hi, total, natoms, margin = ref_exact_bootstrap(ft, agg, level)
        exact.append((point, lo, hi))
        print(f"//   {name}: point {point!r}, [{lo!r}, {hi!r}]  ({total} replicates, {natoms} values, "
              f"margin {margin:.4f} = {margin / math.sqrt(0.025 * 0.975 / 50000):.1f} s.e.)")
        if margin < 0.003 and lo != hi:
            failures.append(f"{name}: margin {margin} too small for a Monte-Carlo comparison")

    # ------------------------------------------------------------ tools/eval_stats.py against the above
    import eval_stats as es
    for (k, n, level), (wl, wh) in wilson.items():
        m, lo, hi = es.wilson_interval(k, n, level)
        if abs(lo - wl) > 1e-9 or abs(hi - wh) > 1e-9 or m != k / n:
            failures.append(f"eval_stats.wilson_interval({k}, {n}, {level}) = {lo, hi}, reference {wl, wh}")
    for (k, n, level), (cl, ch) in cp.items():
        m, lo, hi = es.clopper_pearson_interval(k, n, level)
        if abs(lo - cl) > 1e-9 or abs(hi - ch) > 1e-9:
            failures.append(f"eval_stats.clopper_pearson_interval({k}, {n}, {level}) = {lo, hi}, reference {cl, ch}")
    for v, ref in zip(IQM_CASES, iqms):
        if abs(es.interquartile_mean(v) - ref) > 1e-12:
            failures.append(f"eval_stats.interquartile_mean({v}) = {es.interquartile_mean(v)}, reference {ref}")
    for (name, tasks, agg, level), (point, lo, hi) in zip(BOOTSTRAP_CASES, exact):
        ftasks = [[float(x) for x in t] for t in tasks]
        p2, lo2, hi2 = es.stratified_bootstrap(ftasks, agg, level, 50000, seed=7)
        if abs(p2 - point) > 1e-12 or abs(lo2 - lo) > 1e-9 or abs(hi2 - hi) > 1e-9:
            failures.append(f"eval_stats.stratified_bootstrap, {name}: {p2, lo2, hi2}, exact {point, lo, hi}")
    s = es.summarize_runs([0.2, 0.5, 0.9])
    if s["runs"] != 3 or s["iqm"] is not None:
        failures.append(f"eval_stats.summarize_runs with 3 runs: {s}")
    s = es.summarize_runs([0.1, 0.3, 0.35, 0.8, 1.0], resamples=50000, seed=3)
    if s["iqm"] is None or abs(s["iqm"][1] - exact[4][1]) > 1e-9 or abs(s["iqm"][2] - exact[4][2]) > 1e-9:
        failures.append(f"eval_stats.summarize_runs with 5 runs: {s}")

    print()
    if failures:
        print("FAILED:\n  " + "\n  ".join(failures))
        sys.exit(1)
    print("eval_stats.py agrees with the reference values (Wilson, Clopper-Pearson, IQM to 1e-9; Monte-Carlo "
          "stratified bootstrap, 50,000 resamples, equal to the exact intervals)")


if __name__ == "__main__":
    main()
