#pragma once
// The environment side of the RL layer: observations (a point cloud of CloudWidth values per point, xyz or
// xyz+rgb, plus a low-dimensional state of StateDim values; either may be absent at compile time by a width of
// 0), the Environment concept, batches of observations for the networks, and a vector of environments of one
// type that step together (optionally on threads) with automatic reset.
#include <array>
#include <bit>
#include <concepts>
#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"
#include "pprl/nn/tensor.hpp"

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

/// An environment whose complete dynamic state can be saved and restored (so that training resumes exactly).
template <class E>
concept CheckpointableEnvironment = Environment<E> && requires(E e, const E ce, std::span<const double> s) {
  { ce.save_state() } -> std::same_as<std::vector<double>>;
  e.load_state(s);
};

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
  std::vector<double> save_state() const
    requires CheckpointableEnvironment<E>
  {
    // the seed counter as its bit pattern: a 64-bit seed does not fit a double's 53-bit mantissa
    std::vector<double> out{static_cast<double>(envs_.size()), std::bit_cast<double>(next_seed_)};
    for (std::size_t i = 0; i < envs_.size(); ++i) {
      const auto s = envs_[i].save_state();
      out.push_back(returns_[i]);
      out.push_back(static_cast<double>(lengths_[i]));
      out.push_back(static_cast<double>(s.size()));
      out.insert(out.end(), s.begin(), s.end());
    }
    return out;
  }
  /// Restores what save_state saved and sets the current observations.
  void load_state(std::span<const double> s, std::vector<Obs> observations)
    requires CheckpointableEnvironment<E>
  {
    require<IoError>(s.size() >= 2 && static_cast<std::size_t>(s[0]) == envs_.size(),
                     "VectorEnv::load_state: the saved state is for ", s.empty() ? 0.0 : s[0],
                     " environments, this vector has ", envs_.size());
    require<IoError>(observations.size() == envs_.size(), "VectorEnv::load_state: ", observations.size(),
                     " observations for ", envs_.size(), " environments");
    next_seed_ = std::bit_cast<std::uint64_t>(s[1]);
    std::size_t p = 2;
    for (std::size_t i = 0; i < envs_.size(); ++i) {
      require<IoError>(p + 3 <= s.size(), "VectorEnv::load_state: the saved state is truncated at environment ", i);
      returns_[i] = s[p];
      lengths_[i] = static_cast<std::int64_t>(s[p + 1]);
      const auto n = static_cast<std::size_t>(s[p + 2]);
      p += 3;
      require<IoError>(p + n <= s.size(), "VectorEnv::load_state: the saved state is truncated at environment ", i);
      envs_[i].load_state(s.subspan(p, n));
      p += n;
      results_[i] = StepResult<Obs>{std::move(observations[i]), 0.0, false, false, false};
    }
    done_.assign(envs_.size(), 0);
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
