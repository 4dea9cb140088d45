// The statistics evaluations are reported with (pprl/rl/evaluation.hpp): the normal quantile, the Wilson and
// Clopper-Pearson intervals of a success rate, the interquartile mean, the stratified bootstrap over runs and
// summarize_runs, and evaluate()'s use of them. Every expected number comes from tools/check_evaluation_stats.py
// (its own code: bisection on erfc, the Wilson quadratic's roots, exact rational binomial tails, exact enumeration
// of the bootstrap distributions of small inputs) or from a closed form worked out by hand, never from the code
// under test; run `/usr/bin/python3 tools/check_evaluation_stats.py` to regenerate them.
#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <span>
#include <vector>

#include "pprl/rl/evaluation.hpp"

using namespace pprl;
using namespace pprl::rl;

namespace {

constexpr double not_a_number = std::numeric_limits<double>::quiet_NaN();
constexpr double z975 = 1.959963984540054;  // Phi^-1(0.975)

// {successes, trials, level, Wilson low, Wilson high, Clopper-Pearson low, Clopper-Pearson high}, printed by
// tools/check_evaluation_stats.py (12 significant digits).
struct BinomialCase {
  std::int64_t k, n;
  double level, wilson_low, wilson_high, cp_low, cp_high;
};
constexpr BinomialCase binomial_cases[] = {
    {0, 10, 0.95, 0, 0.277532799863, 0, 0.308497107819},
    {10, 10, 0.95, 0.722467200137, 1, 0.691502892181, 1},
    {5, 10, 0.95, 0.236593090513, 0.763406909487, 0.187086028447, 0.812913971553},
    {1, 20, 0.95, 0.0088814488008, 0.236131193447, 0.00126508949795, 0.248732762772},
    {19, 20, 0.95, 0.763868806553, 0.991118551199, 0.751267237228, 0.998734910502},
    {20, 20, 0.95, 0.838874841947, 1, 0.831566529017, 1},
    {37, 50, 0.95, 0.604468427352, 0.841284725064, 0.596552321272, 0.853699415603},
    {0, 1, 0.95, 0, 0.793450685623, 0, 0.975},
    {3, 10, 0.9, 0.126876583903, 0.55830020413, 0.0872644339142, 0.606624216105},
};

// The exact limits of the stratified bootstrap's percentile interval, by enumeration of every equally likely
// replicate (tools/check_evaluation_stats.py; "margin" there: how far the quantile levels are from a step of the
// distribution function, at least 5.9 standard errors of a 50,000-resample empirical CDF in every case).
struct BootstrapCase {
  const char* name;
  std::vector<std::vector<double>> scores;
  Aggregate agg;
  double level, point, low, high;
};
const std::vector<BootstrapCase> bootstrap_cases = {
    {"one task, 3 runs, mean (27 replicates)", {{0.2, 0.5, 0.9}}, Aggregate::mean, 0.95, 0.5333333333333333, 0.2,
     0.9},
    {"one task, 4 runs, mean (256 replicates)", {{0.1, 0.4, 0.45, 1.0}}, Aggregate::mean, 0.95, 0.4875, 0.1875, 0.85},
    {"one task, 4 runs, mean, level 0.8", {{0.1, 0.4, 0.45, 1.0}}, Aggregate::mean, 0.80, 0.4875, 0.2625, 0.7125},
    {"two tasks, 2 and 3 runs, mean (4 x 27 replicates)", {{0.0, 1.0}, {0.2, 0.3, 0.9}}, Aggregate::mean, 0.95,
     0.48333333333333334, 0.11666666666666667, 0.85},
    {"one task, 5 runs, iqm (3125 replicates)", {{0.1, 0.3, 0.35, 0.8, 1.0}}, Aggregate::iqm, 0.95,
     0.48333333333333334, 0.16666666666666666, 0.9333333333333333},
    {"two tasks, 2 and 3 runs, iqm (4 x 27 replicates)", {{0.0, 1.0}, {0.2, 0.3, 0.9}}, Aggregate::iqm, 0.95,
     0.4666666666666667, 0.13333333333333333, 0.9333333333333333},
};

// A one-step environment for evaluate(): episode `seed` returns reward seed and succeeds when seed is even (or
// always).
struct CoinEnv {
  using Obs = Observation<0, 1>;
  static constexpr int action_dim = 1;
  bool always = false;
  std::uint64_t seed = 0;
  Obs reset(std::uint64_t s) {
    seed = s;
    return Obs{{}, {static_cast<float>(s)}};
  }
  StepResult<Obs> step(std::span<const float>) {
    StepResult<Obs> r;
    r.observation = Obs{{}, {0.0f}};
    r.reward = static_cast<double>(seed);
    r.terminated = true;
    r.success = always || seed % 2 == 0;
    return r;
  }
};

}  // namespace

TEST_CASE("normal_quantile matches the bisection on erfc and statistics.NormalDist") {
  CHECK(normal_quantile(0.975) == doctest::Approx(z975).epsilon(1e-14));
  CHECK(normal_quantile(0.025) == doctest::Approx(-z975).epsilon(1e-14));
  CHECK(normal_quantile(0.95) == doctest::Approx(1.6448536269514722).epsilon(1e-14));
  CHECK(normal_quantile(0.9) == doctest::Approx(1.2815515655446008).epsilon(1e-14));
  CHECK(normal_quantile(1e-10) == doctest::Approx(-6.361340902404056).epsilon(1e-13));
  CHECK(std::abs(normal_quantile(0.5)) < 1e-15);
  for (double p : {0.001, 0.02, 0.3, 0.6, 0.97, 0.999}) {
    CHECK(normal_quantile(p) == doctest::Approx(-normal_quantile(1 - p)).epsilon(1e-12));
    // the round trip through Phi(x) = erfc(-x / sqrt 2) / 2
    CHECK(0.5 * std::erfc(-normal_quantile(p) / std::sqrt(2.0)) == doctest::Approx(p).epsilon(1e-14));
  }
  CHECK_THROWS_AS(normal_quantile(0.0), InvalidArgument);
  CHECK_THROWS_AS(normal_quantile(1.0), InvalidArgument);
  CHECK_THROWS_AS(normal_quantile(not_a_number), InvalidArgument);
}

TEST_CASE("Wilson and Clopper-Pearson intervals match the reference values") {
  for (const auto& c : binomial_cases) {
    CAPTURE(c.k);
    CAPTURE(c.n);
    CAPTURE(c.level);
    const auto w = wilson_interval(c.k, c.n, c.level);
    const auto cp = clopper_pearson_interval(c.k, c.n, c.level);
    CHECK(w.mean == static_cast<double>(c.k) / static_cast<double>(c.n));
    CHECK(cp.mean == w.mean);
    CHECK(std::abs(w.low - c.wilson_low) < 1e-9);
    CHECK(std::abs(w.high - c.wilson_high) < 1e-9);
    CHECK(std::abs(cp.low - c.cp_low) < 1e-9);
    CHECK(std::abs(cp.high - c.cp_high) < 1e-9);
    CHECK(w.low <= w.mean);
    CHECK(w.mean <= w.high);
    // k successes of n and n - k failures of n give mirrored intervals
    const auto wm = wilson_interval(c.n - c.k, c.n, c.level);
    const auto cpm = clopper_pearson_interval(c.n - c.k, c.n, c.level);
    CHECK(std::abs(wm.low - (1 - w.high)) < 1e-12);
    CHECK(std::abs(cpm.high - (1 - cp.low)) < 1e-12);
  }
}

TEST_CASE("interval ends worked out by hand") {
  const double z2 = z975 * z975;
  for (std::int64_t n : {1, 10, 20, 50, 1000}) {
    CAPTURE(n);
    const double nd = static_cast<double>(n);
    // Wilson of n/n: centre (1 + z^2/2n) / (1 + z^2/n), half-width (z^2/2n) / (1 + z^2/n), so low = n / (n + z^2)
    const auto all = wilson_interval(n, n);
    CHECK(all.low == doctest::Approx(nd / (nd + z2)).epsilon(1e-12));
    CHECK(all.high == 1.0);
    const auto none = wilson_interval(0, n);
    CHECK(none.low == 0.0);
    CHECK(none.high == doctest::Approx(z2 / (nd + z2)).epsilon(1e-12));
    // Clopper-Pearson of 0/n: (1 - p)^n = alpha/2, so high = 1 - (alpha/2)^(1/n); of n/n: low = (alpha/2)^(1/n)
    const auto cp0 = clopper_pearson_interval(0, n);
    CHECK(cp0.low == 0.0);
    CHECK(cp0.high == doctest::Approx(1 - std::pow(0.025, 1 / nd)).epsilon(1e-10));
    const auto cpn = clopper_pearson_interval(n, n);
    CHECK(cpn.low == doctest::Approx(std::pow(0.025, 1 / nd)).epsilon(1e-10));
    CHECK(cpn.high == 1.0);
  }
  // the case: 20 of 20 is not [1, 1]
  const auto w = wilson_interval(20, 20);
  CHECK(w.low == doctest::Approx(0.8389).epsilon(1e-4));
  CHECK(w.low < 0.84);
  // Clopper-Pearson of 1/2 at level 0.5: low solves 1 - (1 - p)^2 = 0.25, high solves 1 - p^2 = 0.25
  const auto half = clopper_pearson_interval(1, 2, 0.5);
  CHECK(half.low == doctest::Approx(1 - std::sqrt(0.75)).epsilon(1e-12));
  CHECK(half.high == doctest::Approx(std::sqrt(0.75)).epsilon(1e-12));
}

TEST_CASE("Wilson and Clopper-Pearson reject bad arguments") {
  for (auto f : {+[](std::int64_t k, std::int64_t n, double l) { return wilson_interval(k, n, l); },
                 +[](std::int64_t k, std::int64_t n, double l) { return clopper_pearson_interval(k, n, l); }}) {
    CHECK_THROWS_AS(f(0, 0, 0.95), InvalidArgument);
    CHECK_THROWS_AS(f(0, -3, 0.95), InvalidArgument);
    CHECK_THROWS_AS(f(-1, 10, 0.95), InvalidArgument);
    CHECK_THROWS_AS(f(11, 10, 0.95), InvalidArgument);
    CHECK_THROWS_AS(f(5, 10, 0.0), InvalidArgument);
    CHECK_THROWS_AS(f(5, 10, 1.0), InvalidArgument);
    CHECK_THROWS_AS(f(5, 10, 1.5), InvalidArgument);
    CHECK_THROWS_AS(f(5, 10, not_a_number), InvalidArgument);
    CHECK_NOTHROW(f(10, 10, 0.5));
  }
}

TEST_CASE("interquartile_mean drops floor(n/4) values at each end") {
  CHECK(interquartile_mean({4, 1, 3, 2}) == 2.5);                    // n 4, cut 1: mean of 2, 3
  CHECK(interquartile_mean({5, 1, 4, 2, 3}) == 3.0);                 // n 5, cut 1: mean of 2, 3, 4
  CHECK(interquartile_mean({8, 1, 7, 2, 6, 3, 5, 4}) == 4.5);        // n 8, cut 2: mean of 3..6
  CHECK(interquartile_mean({9, 1, 8, 2, 7, 3, 6, 4, 5}) == 5.0);     // n 9, cut 2: mean of 3..7
  CHECK(interquartile_mean({1, 1, 2, 2, 2, 3, 100, -50}) == 1.75);   // ties, outliers dropped: mean of 1, 2, 2, 2
  CHECK(interquartile_mean({0.5, 0.5, 0.5, 1, 1, 0, 0, 0.5, 0.5}) == 0.5);  // ties across the cut
  CHECK(interquartile_mean({3}) == 3.0);                             // n < 4: the plain mean
  CHECK(interquartile_mean({2, 7}) == 4.5);
  CHECK(interquartile_mean({1, 2, 9}) == 4.0);
  CHECK_THROWS_AS(interquartile_mean({}), InvalidArgument);
}

TEST_CASE("the stratified bootstrap matches the exactly enumerated bootstrap distribution") {
  for (const auto& c : bootstrap_cases) {
    CAPTURE(c.name);
    for (std::uint64_t seed : {12345ull, 1ull, 2ull}) {
      CAPTURE(seed);
      const auto e = stratified_bootstrap(c.scores, c.agg, c.level, 50000, seed);
      CHECK(e.mean == doctest::Approx(c.point).epsilon(1e-14));
      CHECK(std::abs(e.low - c.low) < 1e-9);
      CHECK(std::abs(e.high - c.high) < 1e-9);
    }
  }
  // the point estimates are the plain mean (of per-task means) and the IQM of the pooled scores
  CHECK(stratified_bootstrap({{0.2, 0.5, 0.9}}).mean == doctest::Approx((0.2 + 0.5 + 0.9) / 3));
  CHECK(stratified_bootstrap({{0.0, 1.0}, {0.2, 0.3, 0.9}}).mean == doctest::Approx((0.5 + 1.4 / 3) / 2));
  CHECK(stratified_bootstrap({{0.0, 1.0}, {0.2, 0.3, 0.9}}, Aggregate::iqm).mean ==
        doctest::Approx(interquartile_mean({0.0, 1.0, 0.2, 0.3, 0.9})));
  CHECK(mean_over_runs({0.1, 0.4, 0.45, 1.0}).mean == doctest::Approx(0.4875));
  CHECK(iqm_over_runs({0.1, 0.3, 0.35, 0.8, 1.0}).mean == doctest::Approx((0.3 + 0.35 + 0.8) / 3));
  const auto m = mean_over_runs({0.1, 0.4, 0.45, 1.0});
  CHECK(std::abs(m.low - 0.1875) < 1e-9);
  CHECK(std::abs(m.high - 0.85) < 1e-9);
  const auto q = iqm_over_runs({0.1, 0.3, 0.35, 0.8, 1.0});
  CHECK(std::abs(q.low - 0.16666666666666666) < 1e-9);
  CHECK(std::abs(q.high - 0.9333333333333333) < 1e-9);
}

TEST_CASE("the stratified bootstrap never moves a run between tasks") {
  // task A all zeros, task B all ones: every replicate's mean (and IQM) is exactly 0.5
  for (auto agg : {Aggregate::mean, Aggregate::iqm}) {
    const auto e = stratified_bootstrap({{0.0, 0.0}, {1.0, 1.0}}, agg);
    CHECK(e.mean == 0.5);
    CHECK(e.low == 0.5);
    CHECK(e.high == 0.5);
  }
  // the same four scores as one task spread out (resamples of 4 runs from {0, 0, 1, 1})
  const auto pooled = stratified_bootstrap({{0.0, 0.0, 1.0, 1.0}});
  CHECK(pooled.low == 0.0);
  CHECK(pooled.high == 1.0);
}

TEST_CASE("the stratified bootstrap: identical scores, seeds, bad input") {
  const auto same = stratified_bootstrap({{0.7, 0.7, 0.7}});
  CHECK(same.low == same.high);
  CHECK(same.mean == doctest::Approx(0.7));
  CHECK(same.low == doctest::Approx(0.7));
  const auto same2 = stratified_bootstrap({{0.3, 0.3}, {0.3, 0.3, 0.3}}, Aggregate::iqm);
  CHECK(same2.low == same2.high);
  CHECK(same2.low == doctest::Approx(0.3));
  const auto one = mean_over_runs({0.42});
  CHECK(one.mean == 0.42);
  CHECK(one.low == 0.42);
  CHECK(one.high == 0.42);

  std::vector<double> v;
  Rng r(9);
  for (int i = 0; i < 12; ++i) v.push_back(r.uniform());
  const auto a = mean_over_runs(v, 0.95, 2000, 77), b = mean_over_runs(v, 0.95, 2000, 77);
  CHECK(a.low == b.low);
  CHECK(a.high == b.high);
  const auto c = mean_over_runs(v, 0.95, 2000, 78);
  CHECK((c.low != a.low || c.high != a.high));
  CHECK(a.low < a.mean);
  CHECK(a.mean < a.high);

  CHECK_THROWS_AS(stratified_bootstrap({}), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{}}), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{1.0}, {}}), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{1.0, not_a_number}}), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{1.0}}, Aggregate::mean, 0.0), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{1.0}}, Aggregate::mean, 1.0), InvalidArgument);
  CHECK_THROWS_AS(stratified_bootstrap({{1.0}}, Aggregate::mean, 0.95, 0), InvalidArgument);
  CHECK_THROWS_AS(mean_over_runs({}), InvalidArgument);
  CHECK_THROWS_AS(iqm_over_runs({}), InvalidArgument);
}

TEST_CASE("summarize_runs: the mean over runs, and the IQM from 5 runs") {
  const auto four = summarize_runs({0.1, 0.4, 0.45, 1.0});
  CHECK(four.runs == 4);
  CHECK(!four.iqm.has_value());
  CHECK(four.mean.mean == doctest::Approx(0.4875));
  CHECK(std::abs(four.mean.low - 0.1875) < 1e-9);
  CHECK(std::abs(four.mean.high - 0.85) < 1e-9);
  const auto five = summarize_runs({0.1, 0.3, 0.35, 0.8, 1.0});
  CHECK(five.runs == 5);
  REQUIRE(five.iqm.has_value());
  CHECK(five.iqm->mean == doctest::Approx(0.48333333333333334));
  CHECK(std::abs(five.iqm->low - 0.16666666666666666) < 1e-9);
  CHECK(std::abs(five.iqm->high - 0.9333333333333333) < 1e-9);
  CHECK(five.mean.mean == doctest::Approx(0.51));
  const auto direct = mean_over_runs({0.1, 0.3, 0.35, 0.8, 1.0});
  CHECK(five.mean.low == direct.low);
  CHECK(five.mean.high == direct.high);
  CHECK_THROWS_AS(summarize_runs({}), InvalidArgument);
}

TEST_CASE("evaluate: the success rate of a run is its Wilson interval, the return a bootstrap over episodes") {
  auto act = [](const auto&, nn::Out<float> a) { a.setZero(); };
  const auto half = evaluate<CoinEnv>([] { return CoinEnv{}; }, 10, 0, act);
  REQUIRE(half.successes.size() == 10);
  REQUIRE(half.returns.size() == 10);
  for (std::size_t i = 0; i < 10; ++i) {
    CHECK(half.successes[i] == (i % 2 == 0 ? 1.0 : 0.0));
    CHECK(half.returns[i] == static_cast<double>(i));
  }
  CHECK(half.success.mean == 0.5);
  CHECK(std::abs(half.success.low - 0.236593090513) < 1e-9);  // Wilson of 5/10 (check_evaluation_stats.py)
  CHECK(std::abs(half.success.high - 0.763406909487) < 1e-9);
  const auto boot = bootstrap_mean(half.returns);
  CHECK(half.ret.mean == 4.5);
  CHECK(half.ret.low == boot.low);
  CHECK(half.ret.high == boot.high);
  // every episode a success: [83.9, 100] for 20 episodes, not the bootstrap's [100, 100]
  const auto all = evaluate<CoinEnv>([] { return CoinEnv{true}; }, 20, 0, act);
  CHECK(all.success.mean == 1.0);
  CHECK(std::abs(all.success.low - 0.838874841947) < 1e-9);
  CHECK(all.success.high == 1.0);
  CHECK(bootstrap_mean(all.successes).low == 1.0);
}

TEST_CASE("summarize_episodes: the returns' bootstrap mean and the successes' Wilson interval; sizes must agree") {
  const std::vector<double> returns{-1.0, 2.0, 3.0, 0.5};
  const auto a = summarize_episodes(returns, std::vector<char>{1, 0, 1, 1});
  const auto b = summarize_episodes(returns, std::vector<double>{1.0, 0.0, 1.0, 1.0});  // summed over ranks
  CHECK(a.success.mean == doctest::Approx(0.75));
  CHECK(a.success.low == wilson_interval(3, 4).low);
  CHECK(a.success.high == wilson_interval(3, 4).high);
  CHECK(a.ret.mean == doctest::Approx(1.125));
  CHECK(a.ret.low == b.ret.low);
  CHECK(a.successes == std::vector<double>{1, 0, 1, 1});
  CHECK(b.successes == a.successes);
  CHECK_THROWS_AS(summarize_episodes(returns, std::vector<char>{1, 0}), InvalidArgument);
  CHECK_THROWS_AS(summarize_episodes({}, std::vector<char>{}), InvalidArgument);
}
