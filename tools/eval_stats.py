"""Statistics for reporting evaluations, the Python side of include/pprl/rl/evaluation.hpp.

One run: its success rate over its evaluation episodes is a binomial proportion, reported with the Wilson score
interval (`wilson_interval`) or the exact Clopper-Pearson interval (`clopper_pearson_interval`). A bootstrap over
the episodes of a run that succeeded every time gives [100, 100]; these do not (Wilson of 20/20: [83.9, 100]).

Across runs (the paper's statistic, rliable's method): one score per run per task, e.g. each run's final success
rate; the mean over runs (`Aggregate` "mean": the mean over tasks of the per-task means over runs, rliable's
aggregate_mean) or the interquartile mean of all scores pooled ("iqm": scipy.stats.trim_mean(scores, 0.25),
rliable's aggregate_iqm), with a stratified-bootstrap percentile interval (`stratified_bootstrap`): each replicate
resamples, within every task independently, as many runs as the task has, with replacement; the interval is the
(1 - level) / 2 and (1 + level) / 2 percentiles of the replicates, numpy's default ('linear') percentile: for
sorted replicates x[0..N-1], h = q (N - 1), x[floor h] + (h - floor h) (x[floor h + 1] - x[floor h]).

The C++ implementation (pprl::rl, evaluation.hpp) is independent of this one (its own normal quantile, incomplete
beta function and generator); tests/test_evaluation.cpp checks it against numbers printed by
tools/check_evaluation_stats.py, which also checks this module against its own reference code. Needs numpy.

Every function returning an interval returns (mean, low, high) as a tuple of floats.
"""
import math
import statistics

import numpy as np

__all__ = ["normal_quantile", "wilson_interval", "clopper_pearson_interval", "interquartile_mean", "percentile",
           "stratified_bootstrap", "mean_over_runs", "iqm_over_runs", "summarize_runs"]


def _check_binomial(successes, trials, level):
    if int(trials) != trials or trials <= 0:
        raise ValueError(f"trials must be a positive integer, got {trials}")
    if int(successes) != successes or not 0 <= successes <= trials:
        raise ValueError(f"successes must be an integer in [0, {trials}], got {successes}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    return int(successes), int(trials)


def normal_quantile(p):
    """The standard normal quantile (Python's statistics.NormalDist, Wichura's AS241)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"normal_quantile: p must be in (0, 1), got {p}")
    return statistics.NormalDist().inv_cdf(p)


def wilson_interval(successes, trials, level=0.95):
    """successes / trials with its Wilson score interval at `level` (ends exactly 0 at 0 and 1 at trials)."""
    k, n = _check_binomial(successes, trials, level)
    z = -normal_quantile((1.0 - level) / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return p, low, high


def _log_binom_pmf(k, n, p):
    return (math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1) + k * math.log(p)
            + (n - k) * math.log1p(-p))


def _binom_cdf(k, n, p):
    """P(X <= k) for X ~ Binomial(n, p), 0 < p < 1, summed in log space (log-sum-exp)."""
    logs = [_log_binom_pmf(i, n, p) for i in range(k + 1)]
    m = max(logs)
    return math.exp(m) * math.fsum(math.exp(v - m) for v in logs)


def _bisect(f, target, increasing):
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if (f(mid) < target) == increasing:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson_interval(successes, trials, level=0.95):
    """successes / trials with its exact (Clopper-Pearson) interval at `level`, by bisection on the binomial CDF:
    low solves P(X >= k | p) = alpha / 2 (0 at k = 0), high solves P(X <= k | p) = alpha / 2 (1 at k = n)."""
    k, n = _check_binomial(successes, trials, level)
    tail = (1.0 - level) / 2.0
    low = 0.0 if k == 0 else _bisect(lambda p: 1.0 - _binom_cdf(k - 1, n, p), tail, increasing=True)
    high = 1.0 if k == n else _bisect(lambda p: _binom_cdf(k, n, p), tail, increasing=False)
    return k / n, low, high


def interquartile_mean(values):
    """rliable's IQM, scipy.stats.trim_mean(values, 0.25): sort, drop floor(n / 4) values at each end, average."""
    v = sorted(float(x) for x in values)
    if not v:
        raise ValueError("interquartile_mean: no values")
    cut = len(v) // 4
    return math.fsum(v[cut:len(v) - cut]) / (len(v) - 2 * cut)


def percentile(values, q):
    """numpy's default ('linear') percentile at q in [0, 1]: h = q (N - 1) on the sorted values, interpolated."""
    return float(np.percentile(np.asarray(values, dtype=float), 100.0 * q))


def _aggregate_rows(resampled, agg):
    """resampled: a list over tasks of [reps, runs_t] arrays; the statistic of each replicate (row)."""
    if agg == "mean":
        return np.mean(np.stack([r.mean(axis=1) for r in resampled], axis=1), axis=1)
    pooled = np.sort(np.concatenate(resampled, axis=1), axis=1)
    n = pooled.shape[1]
    cut = n // 4
    return pooled[:, cut:n - cut].mean(axis=1)


def _validate(scores_by_task):
    tasks = [np.asarray(t, dtype=float).ravel() for t in scores_by_task]
    if not tasks:
        raise ValueError("stratified_bootstrap: no tasks")
    for i, t in enumerate(tasks):
        if t.size == 0:
            raise ValueError(f"stratified_bootstrap: task {i} has no runs")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"stratified_bootstrap: task {i} has a score that is not finite")
    return tasks


def stratified_bootstrap(scores_by_task, agg="mean", level=0.95, resamples=50000, seed=12345):
    """The statistic `agg` ("mean" or "iqm") of scores_by_task ([task][run]; tasks may have different run counts)
    with its stratified-bootstrap percentile interval (runs resampled with replacement within each task)."""
    if agg not in ("mean", "iqm"):
        raise ValueError(f"stratified_bootstrap: agg must be 'mean' or 'iqm', got {agg!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"stratified_bootstrap: level must be in (0, 1), got {level}")
    if resamples <= 0:
        raise ValueError("stratified_bootstrap: resamples must be positive")
    tasks = _validate(scores_by_task)
    point = float(_aggregate_rows([t[None, :] for t in tasks], agg)[0])
    rng = np.random.default_rng(seed)
    reps = np.empty(resamples)
    chunk = max(1, 2_000_000 // sum(t.size for t in tasks))  # bounds the memory of one chunk of replicates
    for start in range(0, resamples, chunk):
        m = min(chunk, resamples - start)
        resampled = [t[rng.integers(0, t.size, size=(m, t.size))] for t in tasks]
        reps[start:start + m] = _aggregate_rows(resampled, agg)
    tail = (1.0 - level) / 2.0
    return point, percentile(reps, tail), percentile(reps, 1.0 - tail)


def mean_over_runs(run_scores, level=0.95, resamples=50000, seed=12345):
    """The mean over the runs of one task with its bootstrap percentile interval."""
    return stratified_bootstrap([run_scores], "mean", level, resamples, seed)


def iqm_over_runs(run_scores, level=0.95, resamples=50000, seed=12345):
    """The interquartile mean over the runs of one task with its bootstrap percentile interval."""
    return stratified_bootstrap([run_scores], "iqm", level, resamples, seed)


def summarize_runs(run_scores, level=0.95, resamples=50000, seed=12345):
    """{"runs": n, "mean": (mean, low, high), "iqm": (iqm, low, high) or None (fewer than 5 runs)}."""
    scores = list(run_scores)
    return {"runs": len(scores), "mean": mean_over_runs(scores, level, resamples, seed),
            "iqm": iqm_over_runs(scores, level, resamples, seed) if len(scores) >= 5 else None}
