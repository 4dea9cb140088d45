// The replay buffer returns exactly what was stored (ragged clouds, next observations across episode ends,
// eviction by capacity and by memory), samples uniformly from a seeded generator, reports its memory, and
// refuses bad input; the environment vector resets automatically and keeps the final observations.
#include <doctest/doctest.h>

#include <map>

#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/replay.hpp"

using namespace pprl;
using namespace pprl::rl;

namespace {

using Obs6 = Observation<6, 2>;

// A random observation with a random cloud of [lo, hi] points whose colours are multiples of 1/255.
Obs6 random_obs(Rng& rng, int lo, int hi) {
  Obs6 o;
  const int n = lo + static_cast<int>(rng.below(static_cast<std::uint64_t>(hi - lo + 1)));
  for (int i = 0; i < n; ++i) {
    float p[6];
    for (int k = 0; k < 3; ++k) p[k] = static_cast<float>(rng.uniform(-2, 2));
    for (int k = 3; k < 6; ++k) p[k] = static_cast<float>(rng.below(256)) / 255.0f;
    o.cloud.push_back(p);
  }
  o.state = {static_cast<float>(rng.normal()), static_cast<float>(rng.normal())};
  return o;
}

bool same(const Obs6& a, const ObsBatch<6, 2>& b, Eigen::Index row) {
  if (a.state[0] != b.states(row, 0) || a.state[1] != b.states(row, 1)) return false;
  const auto c = b.clouds.cloud(row);
  if (c.size() != a.cloud.size()) return false;
  for (Index i = 0; i < c.size(); ++i)
    for (int k = 0; k < 6; ++k)
      if (c(i, k) != a.cloud(i, k)) return false;
  return true;
}

struct Stored {
  Obs6 obs, next;
  float action[2];
  float reward;
  bool terminated, truncated;
};

// Drives a buffer with E environments for `steps` steps, episodes ending at random, and checks every stored
// transition against a plain record of what was added.
template <class Colour>
void run_exactness(std::int64_t capacity, std::size_t max_bytes, int E, int steps, std::uint64_t seed) {
  Rng rng(seed);
  ReplayBuffer<6, 2, 2, Colour> rb(capacity, E, max_bytes, seed);
  std::vector<Obs6> cur;
  for (int e = 0; e < E; ++e) cur.push_back(random_obs(rng, 5, 40));
  rb.start(std::span<const Obs6>(cur));
  std::map<std::int64_t, Stored> record;
  for (int t = 0; t < steps; ++t) {
    nn::Mat<float> actions(E, 2);
    std::vector<StepResult<Obs6>> results(static_cast<std::size_t>(E));
    std::vector<Obs6> finals(static_cast<std::size_t>(E));
    for (int e = 0; e < E; ++e) {
      actions(e, 0) = static_cast<float>(rng.uniform(-1, 1));
      actions(e, 1) = static_cast<float>(rng.uniform(-1, 1));
      auto& r = results[static_cast<std::size_t>(e)];
      r.reward = rng.normal();
      r.terminated = rng.uniform() < 0.05;
      r.truncated = !r.terminated && rng.uniform() < 0.05;
      Stored s{cur[static_cast<std::size_t>(e)], {}, {actions(e, 0), actions(e, 1)}, static_cast<float>(r.reward),
               r.terminated, r.truncated};
      if (r.terminated || r.truncated) {
        finals[static_cast<std::size_t>(e)] = random_obs(rng, 5, 40);
        s.next = finals[static_cast<std::size_t>(e)];
      }
      r.observation = random_obs(rng, 5, 40);
      if (!(r.terminated || r.truncated)) s.next = r.observation;
      record[static_cast<std::int64_t>(t) * E + e] = s;
      cur[static_cast<std::size_t>(e)] = r.observation;
    }
    rb.add(actions, results, [&](int e) -> const Obs6& { return finals[static_cast<std::size_t>(e)]; });
  }
  REQUIRE(rb.size() > 0);
  CHECK(rb.size() <= rb.capacity());
  CHECK(rb.memory_bytes() <= max_bytes);
  // every stored transition, in one gather
  std::vector<std::int64_t> all;
  const std::int64_t newest = static_cast<std::int64_t>(steps) * E;
  for (std::int64_t i = newest - rb.size(); i < newest; ++i) all.push_back(i);
  typename ReplayBuffer<6, 2, 2, Colour>::Batch b;
  rb.gather(all, b);
  for (std::size_t j = 0; j < all.size(); ++j) {
    const auto& s = record.at(all[j]);
    const auto r = static_cast<Eigen::Index>(j);
    INFO("transition ", all[j]);
    CHECK(same(s.obs, b.obs, r));
    CHECK(same(s.next, b.next_obs, r));
    CHECK(b.actions(r, 0) == s.action[0]);
    CHECK(b.actions(r, 1) == s.action[1]);
    CHECK(b.rewards(r, 0) == s.reward);
    CHECK(b.terminated(r, 0) == (s.terminated ? 1.0f : 0.0f));
    CHECK(b.truncated(r, 0) == (s.truncated ? 1.0f : 0.0f));
  }
  // the oldest dropped transition is refused
  if (newest - rb.size() > 0) {
    const std::int64_t gone = newest - rb.size() - 1;
    CHECK_THROWS_AS(rb.gather(std::span<const std::int64_t>(&gone, 1), b), InvalidArgument);
  }
  // the current observations are the newest slot
  const auto now = rb.newest_observations();
  for (int e = 0; e < E; ++e) {
    ObsBatch<6, 2> one;
    one.assign(std::vector<Obs6>{now[static_cast<std::size_t>(e)]});
    CHECK(same(cur[static_cast<std::size_t>(e)], one, 0));
  }
}

}  // namespace

TEST_CASE("replay: returns exactly what was stored, under capacity eviction") {
  run_exactness<FloatColour>(/*capacity*/ 60, std::size_t(64) << 20, /*E*/ 3, /*steps*/ 100, 1);
  run_exactness<Uint8Colour>(60, std::size_t(64) << 20, 3, 100, 2);
}

TEST_CASE("replay: returns exactly what was stored when the memory bound drops old slots") {
  // room for about 20 clouds of 22 points: the point ring wraps many times
  using R = ReplayBuffer<6, 2, 2, Uint8Colour>;
  const std::int64_t cap = 1000;
  const std::size_t bytes = R::fixed_bytes_per_entry() * static_cast<std::size_t>((cap / 2 + 1) * 2) + 500 * R::bytes_per_point();
  run_exactness<Uint8Colour>(cap, bytes, 2, 300, 3);
}

TEST_CASE("replay: uniform sampling with replacement from a seeded generator") {
  ReplayBuffer<0, 1, 1, FloatColour> rb(100, 1, 1 << 20, 42);
  std::vector<Observation<0, 1>> first{{{}, {0.0f}}};
  rb.start(std::span<const Observation<0, 1>>(first));
  for (int t = 0; t < 10; ++t) {
    nn::Mat<float> a(1, 1);
    a(0, 0) = static_cast<float>(t);
    std::vector<StepResult<Observation<0, 1>>> r(1);
    r[0].observation.state = {static_cast<float>(t + 1)};
    r[0].reward = t;
    rb.add(a, r, [&](int) -> const Observation<0, 1>& { return r[0].observation; });
  }
  CHECK(rb.size() == 10);
  ReplayBuffer<0, 1, 1, FloatColour>::Batch b;
  std::vector<int> counts(10, 0);
  const int n = 20000;
  rb.sample(n, b);
  for (Eigen::Index i = 0; i < n; ++i) {
    const int t = static_cast<int>(b.actions(i, 0));
    CHECK(b.obs.states(i, 0) == static_cast<float>(t));  // obs of step t, next obs t + 1
    CHECK(b.next_obs.states(i, 0) == static_cast<float>(t + 1));
    ++counts[static_cast<std::size_t>(t)];
  }
  for (int c : counts) CHECK(std::abs(c - n / 10) < 5 * std::sqrt(n * 0.1 * 0.9));  // 5 sigma
  // the same seed gives the same indices
  ReplayBuffer<0, 1, 1, FloatColour> rb2 = rb;
  rb2.rng().reseed(7);
  rb.rng().reseed(7);
  ReplayBuffer<0, 1, 1, FloatColour>::Batch b1, b2;
  rb.sample(64, b1);
  rb2.sample(64, b2);
  CHECK(b1.index == b2.index);
}

TEST_CASE("replay: the paper's 500,000 transitions of 800-point xyz+rgb clouds fit in 8 GB") {
  using R = ReplayBuffer<6, 47, 12, Uint8Colour>;
  const std::size_t need = R::bytes_needed(500000, 800);
  CHECK(need < std::size_t(8) * 1000 * 1000 * 1000);
  MESSAGE("500k x 800 points xyz+rgb(uint8): ", static_cast<double>(need) / 1e9, " GB");
  // with float colours it would not
  CHECK(ReplayBuffer<6, 47, 12, FloatColour>::bytes_needed(500000, 800) > std::size_t(8) * 1000 * 1000 * 1000);
  // the buffer accepts that bound and holds only what it has been given
  R rb(500000, 8, std::size_t(8) * 1000 * 1000 * 1000, 0);
  CHECK(rb.point_capacity() >= 500000LL * 800);
  // the per-transition arrays are allocated up front, the points as they come
  CHECK(rb.memory_bytes() <= R::fixed_bytes_per_entry() * (500000 + 2 * 8));
  MESSAGE("empty buffer of that capacity holds ", static_cast<double>(rb.memory_bytes()) / 1e6, " MB");
}

TEST_CASE("replay: bad input is refused with a message") {
  ReplayBuffer<6, 2, 2, Uint8Colour> rb(10, 1, 1 << 20, 0);
  Rng rng(0);
  std::vector<Obs6> o{random_obs(rng, 5, 5)};
  nn::Mat<float> a = nn::Mat<float>::Zero(1, 2);
  std::vector<StepResult<Obs6>> r(1);
  r[0].observation = o[0];
  auto fin = [&](int) -> const Obs6& { return o[0]; };
  CHECK_THROWS_WITH_AS(rb.add(a, r, fin), doctest::Contains("start()"), InvalidArgument);
  rb.start(std::span<const Obs6>(o));
  CHECK_THROWS_WITH_AS(rb.start(std::span<const Obs6>(o)), doctest::Contains("already started"), InvalidArgument);
  nn::Mat<float> wrong = nn::Mat<float>::Zero(1, 3);
  CHECK_THROWS_AS(rb.add(wrong, r, fin), ShapeError);
  r[0].observation.cloud = PointCloud<6>();
  float bad[6] = {0, 0, 0, 1.5f, 0, 0};
  r[0].observation.cloud.push_back(bad);
  CHECK_THROWS_WITH_AS(rb.add(a, r, fin), doctest::Contains("outside [0, 1]"), InvalidArgument);
  r[0].observation = o[0];
  r[0].reward = std::nan("");
  CHECK_THROWS_WITH_AS(rb.add(a, r, fin), doctest::Contains("not finite"), InvalidArgument);
  ReplayBuffer<0, 1, 1> empty(10, 1, 1 << 20, 0);
  ReplayBuffer<0, 1, 1>::Batch b;
  CHECK_THROWS_WITH_AS(empty.sample(4, b), doctest::Contains("no transition"), InvalidArgument);
  CHECK_THROWS_AS((ReplayBuffer<6, 2, 2>(0, 1)), InvalidArgument);
  CHECK_THROWS_WITH_AS((ReplayBuffer<6, 2, 2>(1000000, 1, 1000)), doctest::Contains("bound"), InvalidArgument);
}

TEST_CASE("vector env: automatic reset keeps the final observation; threads give the same result") {
  auto run = [](int threads) {
    std::vector<Pendulum> envs(3);
    VectorEnv<Pendulum> v(std::move(envs), threads);
    v.reset(10);
    nn::Mat<float> a = nn::Mat<float>::Constant(3, 1, 0.3f);
    std::vector<float> trace;
    int ended = 0;
    for (int t = 0; t < 450; ++t) {
      const auto& r = v.step(a);
      for (std::size_t i = 0; i < 3; ++i) {
        trace.push_back(r[i].observation.state[2]);
        if (v.ended(i)) {
          ++ended;
          CHECK(r[i].truncated);
          // the final observation is the last state of the old episode, the observation the new episode's first
          CHECK(v.final_observation(i).state[2] != r[i].observation.state[2]);
          CHECK(v.env(i).dynamics().steps == 0);
        }
      }
    }
    CHECK(ended == 6);  // 450 steps: each environment ended twice (200 and 400)
    CHECK(v.episodes().empty());
    return trace;
  };
  CHECK(run(1) == run(2));
  std::vector<Pendulum> envs(2);
  VectorEnv<Pendulum> v(std::move(envs));
  v.reset(0);
  nn::Mat<float> nan = nn::Mat<float>::Constant(2, 1, std::nanf(""));
  CHECK_THROWS_WITH_AS(v.step(nan), doctest::Contains("not finite"), InvalidArgument);
  nn::Mat<float> wrong(3, 1);
  CHECK_THROWS_AS(v.step(wrong), ShapeError);
}

TEST_CASE("pendulum: Gymnasium's dynamics and reward") {
  Pendulum p;
  p.reset(3);
  auto& d = p.dynamics();
  d.theta = 0.5;
  d.theta_dot = -1.0;
  float a = 0.25f;  // torque 0.5
  const auto r = p.step(std::span<const float>(&a, 1));
  // hand-computed from gymnasium/envs/classic_control/pendulum.py
  const double cost = 0.25 + 0.1 * 1.0 + 0.001 * 0.25;
  const double dot = -1.0 + (15.0 * std::sin(0.5) + 3.0 * 0.5) * 0.05;
  CHECK(r.reward == doctest::Approx(-cost).epsilon(1e-12));
  CHECK(d.theta_dot == doctest::Approx(dot).epsilon(1e-12));
  CHECK(d.theta == doctest::Approx(0.5 + dot * 0.05).epsilon(1e-12));
  CHECK(r.observation.state[0] == doctest::Approx(std::cos(d.theta)));
  // speed clip at 8, torque clip at 2, angle normalisation to [-pi, pi)
  d.theta = 3.0;
  d.theta_dot = 7.9;
  a = 5.0f;
  const auto r2 = p.step(std::span<const float>(&a, 1));
  CHECK(d.theta_dot == 8.0);
  CHECK(r2.reward == doctest::Approx(-(std::pow(3.0, 2) + 0.1 * 7.9 * 7.9 + 0.001 * 4.0)));
  CHECK(PendulumDynamics::angle_normalize(3.5) == doctest::Approx(3.5 - 2 * std::numbers::pi));
  CHECK(PendulumDynamics::angle_normalize(-3.5) == doctest::Approx(-3.5 + 2 * std::numbers::pi));
  // truncation after 200 steps, never terminated; reset draws theta in [-pi, pi], thetadot in [-1, 1]
  Pendulum q;
  for (std::uint64_t s = 0; s < 50; ++s) {
    q.reset(s);
    CHECK(std::abs(q.dynamics().theta) <= std::numbers::pi);
    CHECK(std::abs(q.dynamics().theta_dot) <= 1.0);
  }
  float zero = 0;
  for (int t = 0; t < 199; ++t) CHECK_FALSE(q.step(std::span<const float>(&zero, 1)).truncated);
  const auto last = q.step(std::span<const float>(&zero, 1));
  CHECK(last.truncated);
  CHECK_FALSE(last.terminated);
}

TEST_CASE("point-cloud pendulum: ragged clouds on the rod and bob, jittered per episode, saved state resumes") {
  PointCloudPendulum env;
  const auto o = env.reset(5);
  CHECK(o.cloud.size() >= 40);
  CHECK(o.cloud.size() <= 56);
  // the red points lie on the bob's sphere around (sin theta, cos theta, 0) up to the camera jitter
  const double th = env.dynamics().theta;
  int red = 0;
  for (Index i = 0; i < o.cloud.size(); ++i)
    if (o.cloud(i, 3) == 1.0f) {
      ++red;
      const double dx = o.cloud(i, 0) - std::sin(th), dy = o.cloud(i, 1) - std::cos(th), dz = o.cloud(i, 2);
      CHECK(std::sqrt(dx * dx + dy * dy + dz * dz) < 0.15 + 0.05 * std::sqrt(3.0) + 0.1);
    }
  CHECK(red == o.cloud.size() / 2);
  // save, step, restore, step again: identical
  const auto s = env.save_state();
  float a = 0.7f;
  const auto r1 = env.step(std::span<const float>(&a, 1));
  env.load_state(s);
  const auto r2 = env.step(std::span<const float>(&a, 1));
  CHECK(r1.reward == r2.reward);
  CHECK(r1.observation.cloud.values() == r2.observation.cloud.values());
  CHECK_THROWS_AS(env.load_state(std::span<const double>(s.data(), 3)), IoError);
}
