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

TEST_CASE("replay: a share of each batch from a range of indices (demonstrations), spread over the rows") {
  // 2 environments, 30 steps; capacity 40 transitions: the oldest 10 slots are dropped after step 20
  ReplayBuffer<0, 1, 1, FloatColour> rb(40, 2, 1 << 20, 5);
  using O = Observation<0, 1>;
  std::vector<O> first{{{}, {0.0f}}, {{}, {0.0f}}};
  rb.start(std::span<const O>(first));
  auto add_step = [&](int t) {
    CHECK(rb.next_index() == 2 * t);
    nn::Mat<float> a(2, 1);
    a(0, 0) = a(1, 0) = static_cast<float>(t);
    std::vector<StepResult<O>> r(2);
    r[0].observation.state = r[1].observation.state = {static_cast<float>(t + 1)};
    rb.add(a, r, [&](int e) -> const O& { return r[static_cast<std::size_t>(e)].observation; });
  };
  for (int t = 0; t < 15; ++t) add_step(t);
  ReplayBuffer<0, 1, 1, FloatColour>::Batch b;
  const int n = 4000;
  rb.sample_with_share(n, b, 0, 10, 0.25);  // steps 0-4 (indices 0-9) are "demonstrations"
  int focus_rows = 0, early = 0;
  for (int k = 0; k < n; ++k) {
    const bool focus = (k + 1) / 4 > k / 4;  // floor((k + 1) / 4) > floor(k / 4): every fourth row
    const auto idx = b.index[static_cast<std::size_t>(k)];
    CHECK(static_cast<int>(b.actions(k, 0)) == idx / 2);  // what the index holds
    if (focus) {
      ++focus_rows;
      CHECK(idx >= 0);
      CHECK(idx < 10);
    } else if (idx < 10) {
      ++early;  // the other rows draw from all 30 transitions, a third of them early
    }
  }
  CHECK(focus_rows == n / 4);
  const double expect = 0.75 * n / 3.0;
  CHECK(std::abs(early - expect) < 5 * std::sqrt(0.75 * n * (1.0 / 3) * (2.0 / 3)));
  // share 0 draws exactly what sample() draws
  auto copy = rb;
  ReplayBuffer<0, 1, 1, FloatColour>::Batch b1, b2;
  rb.sample(64, b1);
  copy.sample_with_share(64, b2, 0, 10, 0.0);
  CHECK(b1.index == b2.index);
  // once the range has been dropped, every row comes from what is held
  for (int t = 15; t < 30; ++t) add_step(t);
  rb.sample_with_share(200, b, 0, 10, 1.0);
  for (auto idx : b.index) CHECK(idx >= 20);
  rb.sample_with_share(200, b, 16, 24, 1.0);  // partly dropped: the part that is held
  for (auto idx : b.index) {
    CHECK(idx >= 20);
    CHECK(idx < 24);
  }
  CHECK_THROWS_WITH_AS(rb.sample_with_share(8, b, 0, 10, 1.5), doctest::Contains("share must be in [0, 1]"),
                       InvalidArgument);
  CHECK_THROWS_WITH_AS(rb.sample_with_share(8, b, 10, 0, 0.5), doctest::Contains("reversed"), InvalidArgument);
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
  // a state it cannot take is refused, and the environment goes on as it was
  auto bad = s;
  bad.camera_rotation[2] = std::nan("");
  CHECK_THROWS_WITH_AS(env.load_state(bad), doctest::Contains("camera's rotation is not finite"), IoError);
  bad = s;
  bad.dynamics.steps = -1;
  CHECK_THROWS_WITH_AS(env.load_state(bad), doctest::Contains("step count -1"), IoError);
  bad = s;
  bad.rng = Rng::State{};
  CHECK_THROWS_WITH_AS(env.load_state(bad), doctest::Contains("generator state is not valid"), IoError);
  const auto r3 = env.step(std::span<const float>(&a, 1));
  env.load_state(s);
  const auto r4 = env.step(std::span<const float>(&a, 1));
  CHECK(r3.reward != r1.reward);  // it had gone on from r2's state, not from a refused one
  CHECK(r4.reward == r1.reward);
}

namespace {

// An observation whose points carry where they belong: x = the step, y = the environment, z = 1 for a final
// observation; colours multiples of 1/255. Between lo and hi points (lo may be 0: empty clouds are stored too).
Obs6 marked_obs(Rng& rng, std::int64_t t, int e, bool final, int lo, int hi) {
  Obs6 o;
  const int n = lo + static_cast<int>(rng.below(static_cast<std::uint64_t>(hi - lo + 1)));
  for (int i = 0; i < n; ++i) {
    float p[6] = {static_cast<float>(t), static_cast<float>(e), final ? 1.0f : 0.0f, 0, 0, 0};
    for (int k = 3; k < 6; ++k) p[k] = static_cast<float>(rng.below(256)) / 255.0f;
    o.cloud.push_back(p);
  }
  o.state = {static_cast<float>(t), static_cast<float>(rng.normal())};
  return o;
}

template <class S>
bool same_saved(const S& a, const S& b) {
  return a.states == b.states && a.final_states == b.final_states && a.actions == b.actions &&
         a.rewards == b.rewards && a.flags == b.flags && a.obs_start == b.obs_start && a.obs_count == b.obs_count &&
         a.final_start == b.final_start && a.final_count == b.final_count && a.xyz == b.xyz && a.colour == b.colour &&
         a.counters == b.counters && a.rng.state() == b.rng.state();
}

// Drives a buffer of E environments for `steps` steps with ragged clouds of lo..hi points, episodes ending at
// random (probability p_end) and a restart every restart_every steps (twice in a row now and then); after every
// step the buffer's own contents pass check() and every stored transition is what was added.
template <class R>
void run_ring(R& rb, int E, int steps, int lo, int hi, double p_end, int restart_every, std::uint64_t seed,
              bool verify_each_step = true) {
  Rng rng(seed);
  std::vector<Obs6> cur;
  for (int e = 0; e < E; ++e) cur.push_back(marked_obs(rng, 0, e, false, lo, hi));
  rb.start(std::span<const Obs6>(cur));
  std::map<std::int64_t, Stored> record;
  std::int64_t t = 0;  // the newest time
  auto verify = [&] {
    REQUIRE_NOTHROW(rb.check(rb.saved(), "ring"));
    std::vector<std::int64_t> all;
    for (std::int64_t i = t * E - rb.size(); i < t * E; ++i) all.push_back(i);
    if (all.empty()) return;
    typename R::Batch b;
    rb.gather(all, b);
    for (std::size_t j = 0; j < all.size(); ++j) {
      const auto& s = record.at(all[j]);
      const auto r = static_cast<Eigen::Index>(j);
      INFO("step ", t, ": transition ", all[j]);
      REQUIRE(same(s.obs, b.obs, r));
      REQUIRE(same(s.next, b.next_obs, r));
      REQUIRE(b.truncated(r, 0) == (s.truncated ? 1.0f : 0.0f));
      REQUIRE(b.terminated(r, 0) == (s.terminated ? 1.0f : 0.0f));
    }
    const auto now = rb.newest_observations();
    for (int e = 0; e < E; ++e) {
      ObsBatch<6, 2> one;
      one.assign(std::vector<Obs6>{now[static_cast<std::size_t>(e)]});
      REQUIRE(same(cur[static_cast<std::size_t>(e)], one, 0));
    }
  };
  for (int step = 0; step < steps; ++step) {
    if (restart_every > 0 && step % restart_every == restart_every - 1) {
      const int times = rng.uniform() < 0.3 ? 2 : 1;
      for (int k = 0; k < times; ++k) {
        for (int e = 0; e < E; ++e) {  // the last step's episodes that had not ended are cut there
          const auto key = (t - 1) * E + e;
          if (t > 0 && record.count(key) && !record[key].terminated && !record[key].truncated) {
            record[key].truncated = true;
            record[key].next = cur[static_cast<std::size_t>(e)];
          }
        }
        for (int e = 0; e < E; ++e) cur[static_cast<std::size_t>(e)] = marked_obs(rng, t, e, false, lo, hi);
        rb.restart(std::span<const Obs6>(cur));
      }
      if (verify_each_step) verify();
    }
    nn::Mat<float> actions(E, 2);
    std::vector<StepResult<Obs6>> results(static_cast<std::size_t>(E));
    std::vector<Obs6> finals(static_cast<std::size_t>(E));
    for (int e = 0; e < E; ++e) {
      actions(e, 0) = static_cast<float>(rng.uniform(-1, 1));
      actions(e, 1) = static_cast<float>(t);
      auto& r = results[static_cast<std::size_t>(e)];
      r.reward = static_cast<double>(t);
      r.terminated = rng.uniform() < p_end / 2;
      r.truncated = !r.terminated && rng.uniform() < p_end / 2;
      Stored s{cur[static_cast<std::size_t>(e)], {}, {actions(e, 0), actions(e, 1)}, static_cast<float>(r.reward),
               r.terminated, r.truncated};
      if (r.terminated || r.truncated) s.next = finals[static_cast<std::size_t>(e)] = marked_obs(rng, t, e, true, lo, hi);
      r.observation = marked_obs(rng, t + 1, e, false, lo, hi);
      if (!(r.terminated || r.truncated)) s.next = r.observation;
      record[t * E + e] = s;
      cur[static_cast<std::size_t>(e)] = r.observation;
    }
    rb.add(actions, results, [&](int e) -> const Obs6& { return finals[static_cast<std::size_t>(e)]; });
    ++t;
    if (verify_each_step || step == steps - 1) verify();
  }
}

using Ring = ReplayBuffer<6, 2, 2, Uint8Colour>;
std::size_t ring_bytes(std::int64_t capacity, int E, std::int64_t points) {
  return Ring::fixed_bytes_per_entry() * static_cast<std::size_t>((capacity / E + 1) * E) +
         static_cast<std::size_t>(points) * Ring::bytes_per_point();
}

}  // namespace

TEST_CASE("replay: the point ring never overwrites the points of a stored step (ragged clouds, restarts)") {
  // clouds of 0..30 points in rings of 90..400 points: the ring wraps at ever other positions, leaving unused
  // ends of different lengths (the old writer dropped only while the oldest step overlapped the new cloud, and
  // overwrote newer steps' points when an older step's points sat in the ring's unused end, or had no points)
  int runs = 0;
  for (const int E : {1, 3})
    for (const std::int64_t points : {90, 150, 400})
      for (std::uint64_t seed = 0; seed < 3; ++seed) {
        INFO("E ", E, ", ", points, " points, seed ", seed);
        Ring rb(200, E, ring_bytes(200, E, points), seed);
        run_ring(rb, E, 150, E == 1 ? 0 : 1, 30 / E, 0.1, 37, 100 + seed);
        ++runs;
      }
  CHECK(runs == 18);
  // a point capacity of exactly one step of the largest clouds still works
  Ring tight(50, 2, ring_bytes(50, 2, 60), 1);
  run_ring(tight, 2, 100, 30, 30, 0.0, 0, 7);
}

TEST_CASE("replay: a saved buffer is checked before it is restored; each broken invariant is refused by name") {
  // a buffer whose point ring has wrapped, with finals and restarts; memory drops slots long before the capacity
  Ring source(40, 2, ring_bytes(40, 2, 150), 5);
  run_ring(source, 2, 60, 3, 12, 0.25, 23, 11, /*verify_each_step=*/false);
  const Ring::Saved good = source.saved();
  const std::int64_t oldest = good.counters.oldest, newest = good.counters.newest, head = good.counters.head;
  const std::int64_t T = good.counters.slots;
  const auto stored = static_cast<Index>(good.xyz.size() / 3);
  REQUIRE(oldest > 1);
  REQUIRE(newest - oldest + 2 < T);  // dead slots exist, and room to move the counters
  auto entry = [&](std::int64_t t, int e) { return static_cast<std::size_t>((t % T) * 2 + e); };
  std::size_t ended = 0, running = 0, dead = entry(newest + 1, 0);
  bool found_ended = false, found_running = false;
  for (std::int64_t t = oldest; t < newest; ++t)
    for (int e = 0; e < 2; ++e) {
      const auto i = entry(t, e);
      if ((good.flags[i] & 3) && !found_ended) ended = i, found_ended = true;
      if (!(good.flags[i] & 3) && !found_running) running = i, found_running = true;
    }
  REQUIRE(found_ended);
  REQUIRE(found_running);
  REQUIRE(good.final_start[ended] >= 0);
  REQUIRE(good.obs_count[running] > 0);
  const auto newest0 = entry(newest, 0), oldest0 = entry(oldest, 0);
  REQUIRE(good.obs_count[oldest0] > 0);

  // the target holds another buffer's contents, which a refused state must leave exactly as they are
  Ring target(40, 2, ring_bytes(40, 2, 150), 6);
  run_ring(target, 2, 30, 3, 12, 0.25, 0, 12, false);
  const Ring::Saved before = target.saved();
  REQUIRE_NOTHROW(target.check(good, "good"));
  int refused = 0;
  auto refuse = [&](const std::string& what, const std::string& needle, auto&& damage) {
    Ring::Saved bad = good;
    damage(bad);
    INFO(what);
    CHECK_THROWS_WITH_AS(target.restore(bad, "state.safetensors"), doctest::Contains(needle.c_str()), IoError);
    CHECK(same_saved(target.saved(), before));
    ++refused;
  };
  // indices and counts
  refuse("an out-of-range start", "'obs_start'", [&](auto& s) { s.obs_start[running] = stored + 7; });
  refuse("a start past the end of the points with its count", "point past the stored points",
         [&](auto& s) { s.obs_start[running] = stored - s.obs_count[running] + 1; });
  refuse("a live observation without points", "'obs_start'", [&](auto& s) { s.obs_start[running] = -1; });
  refuse("a negative count", "'obs_count'", [&](auto& s) { s.obs_count[running] = -3; });
  refuse("a count past the stored points", "point past the stored points",
         [&](auto& s) { s.obs_count[running] = static_cast<std::int32_t>(stored - s.obs_start[running] + 1); });
  refuse("a huge start (no overflow)", "'obs_start'",
         [&](auto& s) { s.obs_start[running] = std::numeric_limits<Index>::max(); });
  refuse("an observation in a slot of no stored step", "holds no stored step", [&](auto& s) { s.obs_start[dead] = 0; });
  refuse("a final count past the points", "'final_start'",
         [&](auto& s) { s.final_count[ended] = static_cast<std::int32_t>(stored - s.final_start[ended] + 1); });
  // counters, and counters that disagree with the arrays
  refuse("newest past the time ring", "'counters.oldest'", [&](auto& s) { s.counters.newest = oldest + T; });
  refuse("oldest after newest", "'counters.oldest'", [&](auto& s) { s.counters.oldest = newest + 1; });
  refuse("a negative oldest", "'counters.oldest'", [&](auto& s) { s.counters.oldest = -4; });
  refuse("the head past the stored points", "'counters.head'", [&](auto& s) { s.counters.head = stored + 1; });
  refuse("another number of slots", "'counters.slots'", [&](auto& s) { s.counters.slots = T + 1; });
  refuse("another point capacity", "'counters.point_capacity'", [&](auto& s) { s.counters.point_capacity += 1; });
  refuse("a time near overflow", "'counters.oldest'", [&](auto& s) {
    s.counters.newest = std::numeric_limits<std::int64_t>::max() - 1;
    s.counters.oldest = s.counters.newest - 2;
  });
  refuse("oldest one earlier than the arrays say", "'obs_start'", [&](auto& s) { s.counters.oldest = oldest - 1; });
  refuse("newest one later than the arrays say", "'obs_start'", [&](auto& s) { s.counters.newest = newest + 1; });
  refuse("a head inside the newest points", "crosses the point ring's head", [&](auto& s) {
    const auto i = s.obs_count[newest0] > 1 ? newest0 : entry(newest, 1);
    REQUIRE(s.obs_count[i] > 1);
    s.counters.head = s.obs_start[i] + 1;
  });
  // the links between a step and its next observation
  refuse("a final observation where no episode ended", "'final_start'", [&](auto& s) { s.flags[ended] = 0; });
  refuse("an ended episode without its final observation", "'final_start'", [&](auto& s) { s.flags[running] = 2; });
  refuse("a flag value the buffer never writes", "'flags'", [&](auto& s) { s.flags[running] = 9; });
  refuse("the newest step flagged", "'flags'", [&](auto& s) { s.flags[newest0] = 1; });
  refuse("a final observation of the newest step", "'final_start'", [&](auto& s) {
    s.final_start[newest0] = 0;
    s.final_count[newest0] = 1;
  });
  // the ring's order: a newer observation moved onto an older step's points
  refuse("points shared with an older step", "older step in the ring", [&](auto& s) {
    s.obs_start[newest0] = s.obs_start[oldest0];
    s.obs_count[newest0] = s.obs_count[oldest0];
  });
  refuse("two observations of a step on the same points", "another observation of its step", [&](auto& s) {
    s.obs_start[entry(newest, 1)] = s.obs_start[newest0];
    s.obs_count[entry(newest, 1)] = s.obs_count[newest0];
  });
  // values
  refuse("a non-finite state", "'states'", [&](auto& s) { s.states[3] = std::nanf(""); });
  refuse("a non-finite final state", "'final_states'",
         [&](auto& s) { s.final_states[1] = std::numeric_limits<float>::infinity(); });
  refuse("a non-finite action", "'actions'", [&](auto& s) { s.actions[2] = std::nanf(""); });
  refuse("a non-finite reward", "'rewards'", [&](auto& s) { s.rewards[0] = -std::numeric_limits<float>::infinity(); });
  refuse("a non-finite coordinate", "'xyz'", [&](auto& s) { s.xyz[5] = std::nanf(""); });
  refuse("coordinates not in threes", "'xyz'", [&](auto& s) { s.xyz.pop_back(); });
  refuse("more coordinates than the capacity", "'xyz'",
         [&](auto& s) { s.xyz.resize(3 * static_cast<std::size_t>(target.point_capacity() + 1)); });
  refuse("colours for other points", "'colour'", [&](auto& s) { s.colour.resize(s.colour.size() - 3); });
  refuse("a short array", "'rewards'", [&](auto& s) { s.rewards.pop_back(); });
  CHECK(refused == 34);
  (void)head;

  // a valid state restores exactly and then samples and continues as the original
  target.restore(good, "good");
  CHECK(same_saved(target.saved(), good));
  Ring::Batch b1, b2;
  source.sample(64, b1);
  target.sample(64, b2);
  CHECK(b1.index == b2.index);
  CHECK(b1.obs.clouds.values() == b2.obs.clouds.values());
  CHECK(b1.next_obs.clouds.values() == b2.next_obs.clouds.values());
  CHECK(b1.rewards == b2.rewards);
}

TEST_CASE("replay: the checks of buffers of states, of buffers not started and of float colours") {
  using R = ReplayBuffer<0, 1, 1, FloatColour>;
  R rb(10, 1, 1 << 20, 0);
  R::Saved fresh = rb.saved();
  CHECK_NOTHROW(rb.check(fresh, "fresh"));  // not started: oldest 0, newest -1
  auto bad = fresh;
  bad.counters.oldest = 1;
  CHECK_THROWS_WITH_AS(rb.check(bad, "f"), doctest::Contains("'counters."), IoError);
  bad = fresh;
  bad.obs_start[0] = 0;
  CHECK_THROWS_WITH_AS(rb.check(bad, "f"), doctest::Contains("'obs_start'"), IoError);
  std::vector<Observation<0, 1>> first{{{}, {0.5f}}};
  rb.start(std::span<const Observation<0, 1>>(first));
  nn::Mat<float> a = nn::Mat<float>::Zero(1, 1);
  std::vector<StepResult<Observation<0, 1>>> r(1);
  r[0].observation.state = {1.0f};
  r[0].truncated = true;
  rb.add(a, r, [&](int) -> const Observation<0, 1>& { return r[0].observation; });
  const R::Saved one = rb.saved();
  CHECK_NOTHROW(rb.check(one, "one"));
  bad = one;
  bad.xyz = {0.0f, 0.0f, 0.0f};
  CHECK_THROWS_WITH_AS(rb.check(bad, "s"), doctest::Contains("'xyz'"), IoError);
  bad = one;
  bad.final_start[0] = 0;  // a buffer of states keeps no points, not even for final observations
  CHECK_THROWS_WITH_AS(rb.check(bad, "s"), doctest::Contains("'final_start'"), IoError);
  bad = one;
  bad.counters.newest = 11;  // more steps than the 11 time slots (within them, the states of a buffer of states are
                         // all finite values, whichever steps the counters name)
  CHECK_THROWS_WITH_AS(rb.check(bad, "s"), doctest::Contains("'counters."), IoError);
  bad = one;
  bad.flags[1] = 1;  // the newest step has no action yet
  CHECK_THROWS_WITH_AS(rb.check(bad, "s"), doctest::Contains("'flags'"), IoError);

  // float colours: a non-finite colour is refused on writing and on restoring
  using F = ReplayBuffer<6, 2, 2, FloatColour>;
  F fc(20, 1, 1 << 20, 0);
  Rng rng(3);
  std::vector<Obs6> o{random_obs(rng, 5, 5)};
  fc.start(std::span<const Obs6>(o));
  F::Saved s = fc.saved();
  CHECK_NOTHROW(fc.check(s, "c"));
  s.colour[4] = std::nanf("");
  CHECK_THROWS_WITH_AS(fc.check(s, "c"), doctest::Contains("'colour'"), IoError);
  F fc2(20, 1, 1 << 20, 0);
  o[0].cloud.point(2)[4] = std::numeric_limits<float>::infinity();
  CHECK_THROWS_WITH_AS(fc2.start(std::span<const Obs6>(o)), doctest::Contains("non-finite colour"), InvalidArgument);
}

TEST_CASE("replay: a refused step changes nothing (actions, rewards, observations and final observations)") {
  Ring rb(40, 2, ring_bytes(40, 2, 150), 5);
  run_ring(rb, 2, 20, 3, 12, 0.25, 0, 11, false);
  const auto before = rb.saved();
  Rng rng(9);
  nn::Mat<float> actions = nn::Mat<float>::Zero(2, 2);
  std::vector<StepResult<Obs6>> results(2);
  std::vector<Obs6> finals(2);
  for (int e = 0; e < 2; ++e) {
    results[static_cast<std::size_t>(e)].observation = marked_obs(rng, 20, e, false, 3, 12);
    finals[static_cast<std::size_t>(e)] = marked_obs(rng, 19, e, true, 3, 12);
  }
  auto fin = [&](int e) -> const Obs6& { return finals[static_cast<std::size_t>(e)]; };
  actions(1, 1) = std::nanf("");
  CHECK_THROWS_WITH_AS(rb.add(actions, results, fin), doctest::Contains("action 1 of environment 1"), InvalidArgument);
  CHECK(same_saved(rb.saved(), before));
  actions(1, 1) = 0.0f;
  results[1].reward = std::numeric_limits<double>::infinity();
  CHECK_THROWS_WITH_AS(rb.add(actions, results, fin), doctest::Contains("reward"), InvalidArgument);
  CHECK(same_saved(rb.saved(), before));
  results[1].reward = 0.0;
  results[1].truncated = true;
  finals[1].cloud.point(0)[1] = std::nanf("");  // the second environment's final observation
  CHECK_THROWS_WITH_AS(rb.add(actions, results, fin), doctest::Contains("final observation of environment 1"),
                       InvalidArgument);
  CHECK(same_saved(rb.saved(), before));
  finals[1].state[0] = std::nanf("");
  finals[1].cloud.point(0)[1] = 0.0f;
  CHECK_THROWS_WITH_AS(rb.add(actions, results, fin), doctest::Contains("not finite"), InvalidArgument);
  CHECK(same_saved(rb.saved(), before));
  finals[1].state[0] = 0.0f;
  results[1].observation.cloud.point(1)[3] = 2.0f;  // a colour Uint8Colour cannot store
  CHECK_THROWS_WITH_AS(rb.add(actions, results, fin), doctest::Contains("outside [0, 1]"), InvalidArgument);
  CHECK(same_saved(rb.saved(), before));
  results[1].observation.cloud.point(1)[3] = 1.0f;
  CHECK_NOTHROW(rb.add(actions, results, fin));
  CHECK_NOTHROW(rb.check(rb.saved(), "after"));
  CHECK_FALSE(same_saved(rb.saved(), before));
}
