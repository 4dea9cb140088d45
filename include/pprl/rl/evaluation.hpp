#pragma once
// Evaluation of a policy: episodes in fresh environments (seeded apart from training), mean return and
// success rate with 95 % percentile-bootstrap confidence intervals (the paper's metric).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <numeric>
#include <vector>

#include "pprl/core/random.hpp"
#include "pprl/rl/distributions.hpp"
#include "pprl/rl/environment.hpp"

namespace pprl::rl {

/// A mean with a confidence interval.
struct Estimate {
  double mean = 0, low = 0, high = 0;
};

/// The mean of values and its percentile-bootstrap confidence interval (level 0.95: the 2.5 % and 97.5 %
/// quantiles of the means of `resamples` resamples with replacement), from a seeded generator.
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
  std::sort(means.begin(), means.end());
  auto quantile = [&](double q) {
    const double pos = q * static_cast<double>(means.size() - 1);
    const auto lo = static_cast<std::size_t>(std::floor(pos));
    const auto hi = std::min(lo + 1, means.size() - 1);
    return means[lo] + (pos - static_cast<double>(lo)) * (means[hi] - means[lo]);
  };
  e.low = quantile((1.0 - level) / 2.0);
  e.high = quantile(1.0 - (1.0 - level) / 2.0);
  return e;
}

/// The outcome of an evaluation.
struct EvalResult {
  Estimate ret, success;
  std::vector<double> returns, successes;
};

/// Runs `episodes` episodes, one in each of `episodes` environments made by make_env and stepped together,
/// seeded seed, seed + 1, ...; act(obs_batch, actions) chooses the actions. An episode counts as a success when
/// any of its steps reported success.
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
    for (std::size_t j = 0; j < live.size(); ++j) {
      const auto i = live[j];
      std::array<float, Env::action_dim> a{};
      for (int k = 0; k < Env::action_dim; ++k) a[static_cast<std::size_t>(k)] = actions(static_cast<Eigen::Index>(j), k);
      auto r = envs[i].step(std::span<const float>(a));
      ret[i] += r.reward;
      if (r.success) success[i] = 1;
      if (r.terminated || r.truncated) done[i] = 1;
      obs[i] = std::move(r.observation);
    }
  }
  EvalResult out;
  out.returns = ret;
  for (auto s : success) out.successes.push_back(s ? 1.0 : 0.0);
  out.ret = bootstrap_mean(out.returns);
  out.success = bootstrap_mean(out.successes);
  return out;
}

}  // namespace pprl::rl
