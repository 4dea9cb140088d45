#pragma once
// Evaluation of a policy and the statistics its numbers are reported with.
//
// One run: evaluate() plays episodes in fresh environments (seeded apart from training). The run's success rate is
// a binomial proportion over its episodes, reported with its Wilson score interval (wilson_interval; the exact
// clopper_pearson_interval is there too): a bootstrap over the episodes of a run that succeeded every time gives
// [100, 100], the Wilson interval of 20 successes in 20 episodes is [83.9, 100]. The mean return keeps the
// percentile bootstrap over the episodes (bootstrap_mean).
//
// Across runs (the paper's statistic, rliable's method): one score per run per task (e.g. each run's final
// success rate), summarised by the mean over runs (Aggregate::mean: the mean over tasks of the per-task means over
// runs, rliable's aggregate_mean) or the interquartile mean of all the scores pooled (Aggregate::iqm:
// scipy.stats.trim_mean(scores, 0.25), rliable's aggregate_iqm), with a 95 % stratified-bootstrap percentile
// interval (stratified_bootstrap): every replicate resamples, for each task on its own, as many runs as the task
// has, with replacement, so a run never moves from one task to another. summarize_runs gives the mean and, with 5
// or more runs, the IQM for the runs of one task.
//
// Percentile intervals (bootstrap_mean, stratified_bootstrap) are numpy's default ('linear') percentiles of the
// replicates, as rliable takes them through np.percentile: for sorted replicates x[0..N-1] and q in [0, 1],
// h = q (N - 1) and the quantile is x[floor h] + (h - floor h) (x[floor h + 1] - x[floor h]); the interval is
// [quantile((1 - level) / 2), quantile((1 + level) / 2)].
//
// tools/eval_stats.py implements the same statistics in Python for tools/summarize_runs.py; the expected values of
// tests/test_evaluation.cpp come from tools/check_evaluation_stats.py (its own reference code: exact rational
// binomial tails, exact enumeration of small bootstrap distributions).
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <functional>
#include <limits>
#include <numbers>
#include <numeric>
#include <optional>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/random.hpp"
#include "pprl/rl/distributions.hpp"
#include "pprl/core/parallel.hpp"
#include "pprl/rl/environment.hpp"

namespace pprl::rl {

/// A point estimate with a confidence interval [low, high].
struct Estimate {
  double mean = 0, low = 0, high = 0;
};

namespace detail {

/// numpy's default ('linear') percentile at q in [0, 1] of sorted, non-empty values.
inline double sorted_quantile(const std::vector<double>& sorted, double q) {
  const double pos = q * static_cast<double>(sorted.size() - 1);
  const auto lo = static_cast<std::size_t>(std::floor(pos));
  const auto hi = std::min(lo + 1, sorted.size() - 1);
  return sorted[lo] + (pos - static_cast<double>(lo)) * (sorted[hi] - sorted[lo]);
}

/// Sorts the replicates and sets e.low, e.high to their percentile interval at level.
inline void percentile_interval(std::vector<double>& replicates, double level, Estimate& e) {
  std::sort(replicates.begin(), replicates.end());
  e.low = sorted_quantile(replicates, (1.0 - level) / 2.0);
  e.high = sorted_quantile(replicates, 1.0 - (1.0 - level) / 2.0);
}

inline void require_binomial(const char* who, std::int64_t successes, std::int64_t trials, double level) {
  require(trials > 0, who, ": trials must be positive, got ", trials);
  require(successes >= 0 && successes <= trials, who, ": successes must be in [0, ", trials, "], got ", successes);
  require(level > 0.0 && level < 1.0, who, ": level must be in (0, 1), got ", level);
}

/// The continued fraction of the regularised incomplete beta function (modified Lentz), for x < (a+1)/(a+b+2).
inline double beta_continued_fraction(double a, double b, double x) {
  constexpr double tiny = 1e-300, eps = 1e-15;
  auto guard = [](double v) { return std::abs(v) < tiny ? tiny : v; };
  double c = 1.0, d = 1.0 / guard(1.0 - (a + b) * x / (a + 1.0)), h = d;
  for (int m = 1; m <= 100000; ++m) {
    const double md = m, m2 = 2.0 * md;
    double num = md * (b - md) * x / ((a + m2 - 1.0) * (a + m2));  // even step
    d = 1.0 / guard(1.0 + num * d);
    c = guard(1.0 + num / c);
    h *= d * c;
    num = -(a + md) * (a + b + md) * x / ((a + m2) * (a + m2 + 1.0));  // odd step
    d = 1.0 / guard(1.0 + num * d);
    c = guard(1.0 + num / c);
    const double del = d * c;
    h *= del;
    if (std::abs(del - 1.0) < eps) break;
  }
  return h;
}

/// The regularised incomplete beta function I_x(a, b) for a, b > 0 and x in [0, 1].
inline double incomplete_beta(double a, double b, double x) {
  if (x <= 0.0) return 0.0;
  if (x >= 1.0) return 1.0;
  const double log_front =
      std::lgamma(a + b) - std::lgamma(a) - std::lgamma(b) + a * std::log(x) + b * std::log1p(-x);
  if (x < (a + 1.0) / (a + b + 2.0)) return std::exp(log_front) * beta_continued_fraction(a, b, x) / a;
  return 1.0 - std::exp(log_front) * beta_continued_fraction(b, a, 1.0 - x) / b;
}

/// The p in (0, 1) where the increasing function f(p) crosses target, by bisection to a width of 2^-100.
template <class F>
double bisect_increasing(F&& f, double target) {
  double lo = 0.0, hi = 1.0;
  for (int i = 0; i < 100; ++i) {
    const double mid = 0.5 * (lo + hi);
    if (mid <= lo || mid >= hi) break;
    (f(mid) < target ? lo : hi) = mid;
  }
  return 0.5 * (lo + hi);
}

/// The interquartile mean of non-empty values, sorting them in place.
inline double iqm_in_place(std::vector<double>& values) {
  std::sort(values.begin(), values.end());
  const std::size_t cut = values.size() / 4;
  const auto first = values.begin() + static_cast<std::ptrdiff_t>(cut);
  const auto last = values.end() - static_cast<std::ptrdiff_t>(cut);
  return std::accumulate(first, last, 0.0) / static_cast<double>(values.size() - 2 * cut);
}

}  // namespace detail

/// The standard normal quantile Phi^-1(p) for p in (0, 1): Acklam's rational approximation (relative error
/// 1.2e-9) refined by two Halley steps on std::erfc, to about the double precision.
inline double normal_quantile(double p) {
  require(p > 0.0 && p < 1.0, "normal_quantile: p must be in (0, 1), got ", p);
  static constexpr std::array<double, 6> a{-3.969683028665376e+01, 2.209460984245205e+02, -2.759285104469687e+02,
                                           1.383577518672690e+02,  -3.066479806614716e+01, 2.506628277459239e+00};
  static constexpr std::array<double, 5> b{-5.447609879822406e+01, 1.615858368580409e+02, -1.556989798598866e+02,
                                           6.680131188771972e+01, -1.328068155288572e+01};
  static constexpr std::array<double, 6> c{-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e+00,
                                           -2.549732539343734e+00, 4.374664141464968e+00,  2.938163982698783e+00};
  static constexpr std::array<double, 4> d{7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00,
                                           3.754408661907416e+00};
  constexpr double p_low = 0.02425;
  auto tail = [&](double q) {  // the lower tail, q = sqrt(-2 log p)
    return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) /
           ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0);
  };
  double x;
  if (p < p_low) {
    x = tail(std::sqrt(-2.0 * std::log(p)));
  } else if (p <= 1.0 - p_low) {
    const double q = p - 0.5, r = q * q;
    x = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q /
        (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0);
  } else {
    x = -tail(std::sqrt(-2.0 * std::log1p(-p)));
  }
  for (int step = 0; step < 2; ++step) {  // Halley on Phi(x) - p, Phi(x) = erfc(-x / sqrt 2) / 2
    const double e = 0.5 * std::erfc(-x / std::numbers::sqrt2) - p;
    const double u = e * std::sqrt(2.0 * std::numbers::pi) * std::exp(0.5 * x * x);
    x -= u / (1.0 + 0.5 * x * u);
  }
  return x;
}

/// A success rate successes / trials with its Wilson score interval at level (z = Phi^-1((1 + level) / 2)):
/// (p + z^2/(2n) -+ z sqrt(p (1 - p) / n + z^2 / (4 n^2))) / (1 + z^2 / n), exactly 0 at 0 successes and 1 at
/// trials. Throws InvalidArgument for trials <= 0, successes outside [0, trials], level outside (0, 1).
inline Estimate wilson_interval(std::int64_t successes, std::int64_t trials, double level = 0.95) {
  detail::require_binomial("wilson_interval", successes, trials, level);
  const double n = static_cast<double>(trials), p = static_cast<double>(successes) / n;
  const double z = -normal_quantile((1.0 - level) / 2.0), z2 = z * z;
  const double denom = 1.0 + z2 / n;
  const double centre = (p + z2 / (2.0 * n)) / denom;
  const double half = z * std::sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom;
  Estimate e;
  e.mean = p;
  e.low = successes == 0 ? 0.0 : std::max(0.0, centre - half);
  e.high = successes == trials ? 1.0 : std::min(1.0, centre + half);
  return e;
}

/// A success rate successes / trials with its exact (Clopper-Pearson) interval at level, alpha = 1 - level:
/// low = the alpha/2 quantile of Beta(x, n - x + 1) (0 at x = 0), high = the 1 - alpha/2 quantile of
/// Beta(x + 1, n - x) (1 at x = n), by bisection on the regularised incomplete beta function. Throws as
/// wilson_interval.
inline Estimate clopper_pearson_interval(std::int64_t successes, std::int64_t trials, double level = 0.95) {
  detail::require_binomial("clopper_pearson_interval", successes, trials, level);
  const double x = static_cast<double>(successes), n = static_cast<double>(trials), tail = (1.0 - level) / 2.0;
  Estimate e;
  e.mean = x / n;
  e.low = successes == 0 ? 0.0
                         : detail::bisect_increasing([&](double p) { return detail::incomplete_beta(x, n - x + 1, p); },
                                                     tail);
  e.high = successes == trials
               ? 1.0
               : detail::bisect_increasing([&](double p) { return detail::incomplete_beta(x + 1, n - x, p); },
                                           1.0 - tail);
  return e;
}

/// rliable's interquartile mean, scipy.stats.trim_mean(values, 0.25): sorts, drops floor(n / 4) values at each
/// end and averages the rest (the plain mean for n < 4). Throws InvalidArgument for no values.
inline double interquartile_mean(std::vector<double> values) {
  require(!values.empty(), "interquartile_mean: no values");
  return detail::iqm_in_place(values);
}

/// The mean of values and its percentile-bootstrap confidence interval (level 0.95: the 2.5 % and 97.5 %
/// percentiles, as defined at the top of this file, of the means of `resamples` resamples with replacement),
/// from a seeded generator.
inline Estimate bootstrap_mean(const std::vector<double>& values, double level = 0.95, int resamples = 10000,
                               std::uint64_t seed = 12345) {
  require(!values.empty(), "bootstrap_mean: no values");
  require(level > 0.0 && level < 1.0, "bootstrap_mean: level must be in (0, 1), got ", level);
  require(resamples > 0, "bootstrap_mean: resamples must be positive");
  Estimate e;
  e.mean = std::accumulate(values.begin(), values.end(), 0.0) / static_cast<double>(values.size());
  Rng rng(seed);
  std::vector<double> means(static_cast<std::size_t>(resamples));
  const auto n = values.size();
  for (auto& m : means) {
    double s = 0;
    for (std::size_t i = 0; i < n; ++i) s += values[rng.below(n)];
    m = s / static_cast<double>(n);
  }
  detail::percentile_interval(means, level, e);
  return e;
}

/// The statistic of scores over runs and tasks: the mean (over tasks of the per-task means over runs, rliable's
/// aggregate_mean; with equal run counts the mean of all the scores) or the interquartile mean of all the scores
/// pooled (rliable's aggregate_iqm).
enum class Aggregate { mean, iqm };

namespace detail {

inline double aggregate(const std::vector<std::vector<double>>& by_task, Aggregate agg, std::vector<double>& pool) {
  if (agg == Aggregate::mean) {
    double s = 0;
    for (const auto& t : by_task) s += std::accumulate(t.begin(), t.end(), 0.0) / static_cast<double>(t.size());
    return s / static_cast<double>(by_task.size());
  }
  pool.clear();
  for (const auto& t : by_task) pool.insert(pool.end(), t.begin(), t.end());
  return iqm_in_place(pool);
}

}  // namespace detail

/// The statistic agg of scores_by_task ([task][run]: one score per run, e.g. its final success rate; tasks may
/// have different run counts) with its stratified-bootstrap percentile interval (rliable's get_interval_estimates
/// with StratifiedBootstrap, method 'percentile'): each of `resamples` replicates draws, for every task on its
/// own, as many of its runs as it has, uniformly with replacement, from Rng(seed) (replicate by replicate, task
/// by task, run by run); the interval is the percentile interval of the replicates' statistics as defined at the
/// top of this file. mean is the statistic of the original scores. Throws InvalidArgument for no tasks, a task
/// without runs, a score that is not finite, level outside (0, 1) or resamples <= 0.
inline Estimate stratified_bootstrap(const std::vector<std::vector<double>>& scores_by_task,
                                     Aggregate agg = Aggregate::mean, double level = 0.95, int resamples = 50000,
                                     std::uint64_t seed = 12345) {
  require(!scores_by_task.empty(), "stratified_bootstrap: no tasks");
  for (std::size_t t = 0; t < scores_by_task.size(); ++t) {
    require(!scores_by_task[t].empty(), "stratified_bootstrap: task ", t, " has no runs");
    for (double v : scores_by_task[t])
      require(std::isfinite(v), "stratified_bootstrap: task ", t, " has a score that is not finite: ", v);
  }
  require(level > 0.0 && level < 1.0, "stratified_bootstrap: level must be in (0, 1), got ", level);
  require(resamples > 0, "stratified_bootstrap: resamples must be positive, got ", resamples);
  std::vector<double> pool;
  Estimate e;
  e.mean = detail::aggregate(scores_by_task, agg, pool);
  Rng rng(seed);
  std::vector<std::vector<double>> sample = scores_by_task;
  std::vector<double> replicates(static_cast<std::size_t>(resamples));
  for (auto& r : replicates) {
    for (std::size_t t = 0; t < sample.size(); ++t) {
      const auto& src = scores_by_task[t];
      for (auto& v : sample[t]) v = src[rng.below(src.size())];
    }
    r = detail::aggregate(sample, agg, pool);
  }
  detail::percentile_interval(replicates, level, e);
  return e;
}

/// The mean over the runs of one task with its bootstrap percentile interval (stratified_bootstrap of one task).
inline Estimate mean_over_runs(const std::vector<double>& run_scores, double level = 0.95, int resamples = 50000,
                               std::uint64_t seed = 12345) {
  return stratified_bootstrap({run_scores}, Aggregate::mean, level, resamples, seed);
}

/// The interquartile mean over the runs of one task with its bootstrap percentile interval.
inline Estimate iqm_over_runs(const std::vector<double>& run_scores, double level = 0.95, int resamples = 50000,
                              std::uint64_t seed = 12345) {
  return stratified_bootstrap({run_scores}, Aggregate::iqm, level, resamples, seed);
}

/// The runs of one task summarised: their number, the mean over runs and, with 5 or more runs, the IQM, each
/// with its bootstrap percentile interval over runs.
struct RunsSummary {
  int runs = 0;
  Estimate mean;
  std::optional<Estimate> iqm;  ///< present when runs >= 5
};

/// Summarises one score per run (e.g. each run's final success rate). Throws InvalidArgument for no runs.
inline RunsSummary summarize_runs(const std::vector<double>& run_scores, double level = 0.95, int resamples = 50000,
                                  std::uint64_t seed = 12345) {
  require(!run_scores.empty(), "summarize_runs: no runs");
  RunsSummary s;
  s.runs = static_cast<int>(run_scores.size());
  s.mean = mean_over_runs(run_scores, level, resamples, seed);
  if (s.runs >= 5) s.iqm = iqm_over_runs(run_scores, level, resamples, seed);
  return s;
}

/// The outcome of an evaluation: the mean return with its percentile-bootstrap interval over the episodes, the
/// success rate with its Wilson interval over the episodes, and the per-episode returns and successes (0 or 1).
struct EvalResult {
  Estimate ret, success;
  std::vector<double> returns, successes;
};

/// The result of episodes with these returns and successes (any nonzero value: a success): the returns'
/// bootstrap_mean and the successes' wilson_interval.
template <class Flag>
EvalResult summarize_episodes(std::vector<double> returns, const std::vector<Flag>& successes) {
  require(!returns.empty() && returns.size() == successes.size(), "summarize_episodes: ", returns.size(),
          " returns and ", successes.size(), " successes (expected as many, at least one)");
  EvalResult out;
  out.returns = std::move(returns);
  std::int64_t succeeded = 0;
  for (auto s : successes) {
    const bool ok = s != Flag{};
    out.successes.push_back(ok ? 1.0 : 0.0);
    succeeded += ok ? 1 : 0;
  }
  out.ret = bootstrap_mean(out.returns);
  out.success = wilson_interval(succeeded, static_cast<std::int64_t>(out.successes.size()));
  return out;
}

/// Runs `episodes` episodes, one in each of `episodes` environments made by make_env and stepped together,
/// seeded seed, seed + 1, ...; act(obs_batch, actions) chooses the actions. An episode counts as a success when
/// any of its steps reported success. ret: bootstrap_mean of the returns; success: wilson_interval of the
/// successes over the episodes.
template <Environment Env, class ActFn>
EvalResult evaluate(const std::function<Env()>& make_env, int episodes, std::uint64_t seed, ActFn&& act) {
  require(episodes > 0, "evaluate: episodes must be positive, got ", episodes);
  using Obs = typename Env::Obs;
  std::vector<Env> envs;
  for (int i = 0; i < episodes; ++i) envs.push_back(make_env());
  std::vector<Obs> obs;
  for (int i = 0; i < episodes; ++i) obs.push_back(envs[static_cast<std::size_t>(i)].reset(seed + static_cast<std::uint64_t>(i)));
  std::vector<char> done(static_cast<std::size_t>(episodes), 0), success(static_cast<std::size_t>(episodes), 0);
  std::vector<double> ret(static_cast<std::size_t>(episodes), 0.0);
  ObsBatch<Obs::cloud_width, Obs::state_dim> batch;
  nn::Mat<float> actions;
  std::vector<std::size_t> live;
  for (;;) {
    live.clear();
    for (std::size_t i = 0; i < envs.size(); ++i)
      if (!done[i]) live.push_back(i);
    if (live.empty()) break;
    batch.clear();
    batch.states.resize(static_cast<Eigen::Index>(live.size()), Obs::state_dim);
    for (auto i : live) batch.push_back(obs[i]);
    actions.resize(static_cast<Eigen::Index>(live.size()), Env::action_dim);
    act(batch, nn::Out<float>(actions));
    // the episodes' environments step on the team's threads (each its own; the results do not depend on it)
    parallel_for(static_cast<std::int64_t>(live.size()), 0, [&](std::int64_t jj) {
      const auto j = static_cast<std::size_t>(jj);
      const auto i = live[j];
      std::array<float, Env::action_dim> a{};
      for (int k = 0; k < Env::action_dim; ++k) a[static_cast<std::size_t>(k)] = actions(static_cast<Eigen::Index>(j), k);
      auto r = envs[i].step(std::span<const float>(a));
      ret[i] += r.reward;
      if (r.success) success[i] = 1;
      if (r.terminated || r.truncated) done[i] = 1;
      obs[i] = std::move(r.observation);
    });
  }
  return summarize_episodes(std::move(ret), success);
}

}  // namespace pprl::rl
