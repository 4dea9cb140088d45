#pragma once
// The environment side of the RL layer: observations (a point cloud of CloudWidth values per point, xyz or
// xyz+rgb, plus a low-dimensional state of StateDim values; either may be absent at compile time by a width of
// 0), the Environment concept, batches of observations for the networks, and a vector of environments of one
// type that step together (optionally on threads) with automatic reset.
#include <array>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <span>
#include <string>
#include <variant>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"
#include "pprl/nn/tensor.hpp"
#include "pprl/rl/state_io.hpp"

namespace pprl::rl {

/// An empty stand-in for an absent part of an observation.
struct None {};

/// One observation: a cloud of CloudWidth floats per point (absent when 0) and a state (absent when 0).
template <int CloudWidth, int StateDim>
struct Observation {
  static_assert(CloudWidth == 0 || CloudWidth == 3 || CloudWidth == 6,
                "Observation: CloudWidth must be 0 (no cloud), 3 (xyz) or 6 (xyz+rgb)");
  static_assert(StateDim >= 0, "Observation: StateDim must be >= 0");
  static constexpr int cloud_width = CloudWidth;
  static constexpr int state_dim = StateDim;
  static constexpr bool has_cloud = CloudWidth > 0;
  static constexpr bool has_state = StateDim > 0;
  using Cloud = std::conditional_t<has_cloud, PointCloud<(CloudWidth > 0 ? CloudWidth : 3)>, None>;
  [[no_unique_address]] Cloud cloud{};
  std::array<float, StateDim> state{};
};

/// What one environment step returns.
template <class Obs>
struct StepResult {
  Obs observation;         ///< the next observation (after an automatic reset in a VectorEnv: see there)
  double reward = 0.0;
  bool terminated = false;  ///< a terminal state: no bootstrapping from the next observation
  bool truncated = false;   ///< the episode was cut (time limit): bootstrapping continues
  bool success = false;     ///< the task's success criterion holds at this step
};

/// An environment: reset(seed) gives the first observation, step(action) the next one with the reward and the
/// flags. Actions are in [-1, 1]^action_dim; the environment scales them to its own ranges.
template <class E>
concept Environment = requires(E e, std::uint64_t seed, std::span<const float> action) {
  typename E::Obs;
  { E::action_dim } -> std::convertible_to<int>;
  { e.reset(seed) } -> std::same_as<typename E::Obs>;
  { e.step(action) } -> std::same_as<StepResult<typename E::Obs>>;
};

/// An environment whose complete dynamic state can be saved and restored (so that training resumes exactly). Its
/// State is a value with named fields; State::write saves them through a StateWriter (one tensor per field, under
/// the writer's prefix) and State::read restores and checks them (an IoError naming the tensor when one is missing,
/// of another size or out of range). load_state(State) refuses a state it cannot take before changing anything.
template <class E>
concept CheckpointableEnvironment =
    Environment<E> && requires(E e, const E ce, const typename E::State s, const StateWriter& w, const StateReader& r) {
      { ce.save_state() } -> std::same_as<typename E::State>;
      e.load_state(s);
      s.write(w);
      { E::State::read(r) } -> std::same_as<typename E::State>;
    };

/// The saved state of a VectorEnv of n environments: the seed counter, each environment's running return, episode
/// length and own State. Written as <prefix>count, next_seed, returns, lengths and <prefix><i>.<field> per
/// environment.
template <CheckpointableEnvironment E>
struct VectorEnvState {
  std::uint64_t next_seed = 0;
  std::vector<double> returns;
  std::vector<std::int64_t> lengths;
  std::vector<typename E::State> envs;

  void write(const StateWriter& w) const {
    w.integer("count", static_cast<std::int64_t>(envs.size()));
    w.bits("next_seed", next_seed);
    w.reals("returns", returns);
    w.integers("lengths", lengths);
    for (std::size_t i = 0; i < envs.size(); ++i) envs[i].write(w.sub(std::to_string(i)));
  }
  /// Reads and checks the state of n environments (another count saved is an IoError).
  static VectorEnvState read(const StateReader& r, std::size_t n) {
    const auto count = r.integer("count", 0, std::int64_t(1) << 40);
    if (count != static_cast<std::int64_t>(n))
      r.fail("count", " is ", count, " environments, this vector has ", n);
    VectorEnvState s;
    s.next_seed = r.bits("next_seed");
    s.returns = r.reals("returns", count);
    s.lengths = r.integers("lengths", count, 0, std::int64_t(1) << 53);
    s.envs.reserve(n);
    for (std::size_t i = 0; i < n; ++i) s.envs.push_back(E::State::read(r.sub(std::to_string(i))));
    return s;
  }
};

namespace detail {
/// The saved state of a VectorEnv<E>: VectorEnvState<E>, or an empty stand-in when E cannot be saved.
template <class E>
struct vector_env_state {
  using type = std::monostate;
};
template <CheckpointableEnvironment E>
struct vector_env_state<E> {
  using type = VectorEnvState<E>;
};
}  // namespace detail

/// A batch of B observations for the networks: the clouds as one ragged CSR batch, the states as [B, StateDim].
template <int CloudWidth, int StateDim>
struct ObsBatch {
  static constexpr int cloud_width = CloudWidth;
  static constexpr int state_dim = StateDim;
  using Clouds = std::conditional_t<(CloudWidth > 0), CloudBatch<(CloudWidth > 0 ? CloudWidth : 3)>, None>;
  [[no_unique_address]] Clouds clouds{};
  nn::Mat<float> states;
  Eigen::Index batch = 0;

  Eigen::Index size() const { return batch; }
  /// Empties the batch, keeping the allocations.
  void clear() {
    if constexpr (CloudWidth > 0) clouds.clear();
    batch = 0;
  }
  /// Gathers observations (with their clouds copied into the flat buffer).
  template <class Range>
  void assign(const Range& observations) {
    clear();
    const auto n = static_cast<Eigen::Index>(std::size(observations));
    states.resize(n, StateDim);
    for (const auto& o : observations) push_back(o);
  }
  void push_back(const Observation<CloudWidth, StateDim>& o) {
    if (states.rows() <= batch) states.conservativeResize(std::max<Eigen::Index>(2 * batch, 1), StateDim);
    if constexpr (CloudWidth > 0) clouds.push_back(o.cloud.view());
    for (int k = 0; k < StateDim; ++k) states(batch, k) = o.state[static_cast<std::size_t>(k)];
    ++batch;
  }
  /// The states as exactly [B, StateDim] (the storage may hold more rows).
  auto state_rows() const { return states.topRows(batch); }
};

/// Evaluation episodes are seeded apart from training episodes. A run with seed s trains on episodes seeded
/// s, s + 1, s + 2, ... (VectorEnv below; Trainer starts it at its seed), numbers far below 2^63 for any run seed
/// below 2^62. Its evaluation episodes are seeded evaluation_seed(s, stream), evaluation_seed(s, stream) + 1, ...:
/// a splitmix64 hash of the run's seed and the stream (which evaluation: Trainer's during training, a held-out
/// evaluation afterwards, ...) with the top bit set, so that they never meet a training seed of such a run, differ
/// from run to run, and differ between streams.
inline std::uint64_t evaluation_seed(std::uint64_t run_seed, std::uint64_t stream) {
  auto mix = [](std::uint64_t z) {
    z += 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  };
  // top bit set; the low 32 bits cleared so that a stream's episodes (base + i) never run into the next hash
  return (mix(mix(run_seed) ^ (stream * 0xD6E8FEB86659FD93ull)) | (std::uint64_t(1) << 63)) & ~std::uint64_t(0xFFFFFFFF);
}

/// N environments of one type stepped together. step() resets an environment automatically when its episode
/// ends: the result then holds the first observation of the next episode, and final_observation(i) the last
/// observation of the episode that ended (needed to bootstrap a truncated episode). Episodes are seeded
/// seed, seed + 1, ... in the order they start, so a run is reproducible whatever the thread count.
template <Environment E>
class VectorEnv {
 public:
  using Env = E;
  using Obs = typename E::Obs;
  static constexpr int action_dim = E::action_dim;

  /// Takes the environments; threads 1 steps them in turn, 0 uses the default thread count.
  explicit VectorEnv(std::vector<E> envs, int threads = 1) : envs_(std::move(envs)), threads_(threads) {
    require(!envs_.empty(), "VectorEnv: give at least one environment");
    const auto n = envs_.size();
    results_.resize(n);
    final_.resize(n);
    returns_.assign(n, 0.0);
    lengths_.assign(n, 0);
  }

  std::size_t size() const { return envs_.size(); }
  E& env(std::size_t i) { return envs_[i]; }

  /// Resets every environment, seeding episode i with seed + i; returns the observations.
  const std::vector<StepResult<Obs>>& reset(std::uint64_t seed) {
    next_seed_ = seed;
    for (std::size_t i = 0; i < envs_.size(); ++i) {
      results_[i] = StepResult<Obs>{envs_[i].reset(next_seed_++), 0.0, false, false, false};
      returns_[i] = 0.0;
      lengths_[i] = 0;
    }
    return results_;
  }

  /// Steps every environment with its row of actions ([N, action_dim], values in [-1, 1]); resets those whose
  /// episode ended. Completed episodes are reported through episodes().
  const std::vector<StepResult<Obs>>& step(nn::In<float> actions) {
    require<ShapeError>(actions.rows() == static_cast<Eigen::Index>(envs_.size()) && actions.cols() == action_dim,
                        "VectorEnv::step: actions must be [", envs_.size(), " x ", action_dim, "], got [",
                        actions.rows(), " x ", actions.cols(), "]");
    for (Eigen::Index r = 0; r < actions.rows(); ++r)
      for (Eigen::Index k = 0; k < action_dim; ++k)
        require(std::isfinite(actions(r, k)), "VectorEnv::step: action ", k, " of environment ", r, " is not finite");
    done_.assign(envs_.size(), 0);
    parallel_for(static_cast<std::int64_t>(envs_.size()), threads_, [&](std::int64_t i) {
      const auto row = actions.row(i);
      std::array<float, action_dim> a{};
      for (int k = 0; k < action_dim; ++k) a[static_cast<std::size_t>(k)] = row(k);
      results_[static_cast<std::size_t>(i)] = envs_[static_cast<std::size_t>(i)].step(std::span<const float>(a));
    });
    finished_.clear();
    for (std::size_t i = 0; i < envs_.size(); ++i) {
      auto& r = results_[i];
      returns_[i] += r.reward;
      ++lengths_[i];
      if (r.terminated || r.truncated) {
        finished_.push_back({returns_[i], lengths_[i], r.success});
        final_[i] = std::move(r.observation);
        r.observation = envs_[i].reset(next_seed_++);
        returns_[i] = 0.0;
        lengths_[i] = 0;
        done_[i] = 1;
      }
    }
    return results_;
  }

  /// The last observation of the episode that ended at the last step in environment i (valid when it ended).
  const Obs& final_observation(std::size_t i) const { return final_[i]; }
  bool ended(std::size_t i) const { return done_.size() > i && done_[i]; }

  /// An episode completed in the last step.
  struct Episode {
    double ret;
    std::int64_t length;
    bool success;
  };
  const std::vector<Episode>& episodes() const { return finished_; }
  const std::vector<StepResult<Obs>>& current() const { return results_; }

  /// Saves the state of every environment, the running returns and the seed counter (needs
  /// CheckpointableEnvironment); the current observations are saved by the caller (the replay holds them).
  typename detail::vector_env_state<E>::type save_state() const
    requires CheckpointableEnvironment<E>
  {
    VectorEnvState<E> s{next_seed_, returns_, lengths_, {}};
    s.envs.reserve(envs_.size());
    for (const auto& e : envs_) s.envs.push_back(e.save_state());
    return s;
  }
  /// Restores what save_state saved and sets the current observations. The counts are checked first; an
  /// environment that refuses its state throws after the ones before it took theirs (the Trainer restores on a
  /// copy, or puts the vector's own saved state back).
  void load_state(const typename detail::vector_env_state<E>::type& s, std::vector<Obs> observations)
    requires CheckpointableEnvironment<E>
  {
    const auto n = envs_.size();
    require<IoError>(s.envs.size() == n && s.returns.size() == n && s.lengths.size() == n,
                     "VectorEnv::load_state: the saved state is for ", s.envs.size(), " environments (",
                     s.returns.size(), " returns, ", s.lengths.size(), " lengths), this vector has ", n);
    require<IoError>(observations.size() == n, "VectorEnv::load_state: ", observations.size(),
                     " observations for ", n, " environments");
    for (std::size_t i = 0; i < n; ++i)
      require<IoError>(std::isfinite(s.returns[i]) && s.lengths[i] >= 0, "VectorEnv::load_state: environment ", i,
                       "'s running return ", s.returns[i], " or episode length ", s.lengths[i], " is not valid");
    for (std::size_t i = 0; i < n; ++i) envs_[i].load_state(s.envs[i]);
    next_seed_ = s.next_seed;
    returns_ = s.returns;
    lengths_ = s.lengths;
    for (std::size_t i = 0; i < n; ++i)
      results_[i] = StepResult<Obs>{std::move(observations[i]), 0.0, false, false, false};
    done_.assign(n, 0);
  }

 private:
  std::vector<E> envs_;
  int threads_ = 1;
  std::vector<StepResult<Obs>> results_;
  std::vector<Obs> final_;
  std::vector<char> done_;
  std::vector<double> returns_;
  std::vector<std::int64_t> lengths_;
  std::vector<Episode> finished_;
  std::uint64_t next_seed_ = 0;
};

}  // namespace pprl::rl
