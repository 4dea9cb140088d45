#pragma once
// Replay of ragged point-cloud observations, laid out as the reference's [T, B] arrays: time slots of
// num_envs entries, each observation stored once (the next observation of step t is the observation of step
// t + 1 of the same environment; the last observation of an episode that ended is stored beside its step,
// since the slot after it holds the reset). The clouds' points live in one flat ring buffer with per-entry
// offsets; xyz is float, colour is float or uint8 by a policy. The capacity is given in transitions and the
// memory in bytes: when either is reached the oldest time slot is dropped. Sampling is uniform with
// replacement over the stored transitions, from the buffer's own seeded generator.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <span>
#include <string>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/random.hpp"
#include "pprl/rl/environment.hpp"

namespace pprl::rl {

/// Colours stored as float (exact).
struct FloatColour {
  using type = float;
  static type encode(float c, Index, int) { return c; }
  static float decode(type c) { return c; }
};
/// Colours in [0, 1] stored as one byte each (round(255 c)); a colour outside [0, 1] is an error (the reference
/// feeds rgb / 255). Decoding gives k / 255, so colours that are multiples of 1/255 come back exactly.
struct Uint8Colour {
  using type = std::uint8_t;
  static type encode(float c, Index point, int channel) {
    if (!(c >= 0.0f && c <= 1.0f))
      throw InvalidArgument(pprl::detail::cat("ReplayBuffer: point ", point, " has colour channel ", channel, " = ", c,
                                              ", outside [0, 1] (Uint8Colour stores colours in [0, 1])"));
    return static_cast<type>(std::lround(c * 255.0f));
  }
  static float decode(type c) { return static_cast<float>(c) / 255.0f; }
};

/// A sampled batch of transitions.
template <int CloudWidth, int StateDim, int ActionDim>
struct TransitionBatch {
  ObsBatch<CloudWidth, StateDim> obs, next_obs;
  nn::Mat<float> actions;                 ///< [B, A]
  nn::Mat<float> rewards;                 ///< [B, 1]
  nn::Mat<float> terminated, truncated;   ///< [B, 1] as 0/1
  std::vector<std::int64_t> index;        ///< the (time, env) slot of each sample, as time * num_envs + env
  Eigen::Index size() const { return actions.rows(); }
};

/// Replay buffer for observations Observation<CloudWidth, StateDim> and actions of ActionDim.
template <int CloudWidth, int StateDim, int ActionDim, class Colour = Uint8Colour>
class ReplayBuffer {
 public:
  using Obs = Observation<CloudWidth, StateDim>;
  using Batch = TransitionBatch<CloudWidth, StateDim, ActionDim>;
  using colour_type = typename Colour::type;
  static constexpr bool has_colour = CloudWidth == 6;
  static constexpr int S = StateDim, A = ActionDim;

  /// capacity: transitions kept (rounded up to whole time slots of num_envs); max_bytes: bound on the memory the
  /// buffer may hold (its arrays grow as needed up to it); seed: the sampling generator.
  ReplayBuffer(std::int64_t capacity, int num_envs, std::size_t max_bytes = std::size_t(8) << 30,
               std::uint64_t seed = 0)
      : E_(num_envs), rng_(seed), max_bytes_(max_bytes) {
    require(capacity > 0, "ReplayBuffer: capacity must be positive, got ", capacity);
    require(num_envs > 0, "ReplayBuffer: num_envs must be positive, got ", num_envs);
    T_ = (capacity + num_envs - 1) / num_envs + 1;  // + 1: the newest slot holds observations without an action yet
    const std::size_t fixed = fixed_bytes_per_slot() * static_cast<std::size_t>(T_);
    require(fixed < max_bytes_, "ReplayBuffer: ", capacity, " transitions need ", fixed,
            " bytes before any point, over the bound of ", max_bytes_, " bytes");
    if constexpr (CloudWidth > 0) {
      point_capacity_ = static_cast<Index>((max_bytes_ - fixed) / bytes_per_point());
      require(point_capacity_ > 0, "ReplayBuffer: no room for points within ", max_bytes_, " bytes");
    }
    const auto n = static_cast<std::size_t>(T_ * E_);
    states_.assign(n * S, 0.0f);
    final_states_.assign(n * S, 0.0f);
    actions_.assign(n * A, 0.0f);
    rewards_.assign(n, 0.0f);
    flags_.assign(n, 0);
    obs_start_.assign(n, -1);
    obs_count_.assign(n, 0);
    final_start_.assign(n, -1);
    final_count_.assign(n, 0);
  }

  /// Bytes per stored point (xyz as float, colour by the policy).
  static constexpr std::size_t bytes_per_point() {
    return 3 * sizeof(float) + (has_colour ? 3 * sizeof(colour_type) : 0);
  }
  /// Bytes per (time, env) entry besides the points (states, final states, action, reward, flags, offsets).
  static constexpr std::size_t fixed_bytes_per_entry() {
    return (2 * S + A + 1) * sizeof(float) + 1 + 2 * (sizeof(Index) + sizeof(std::int32_t));
  }
  std::size_t fixed_bytes_per_slot() const { return fixed_bytes_per_entry() * static_cast<std::size_t>(E_); }
  /// Bytes a buffer of this many transitions of clouds of this many points needs (to size max_bytes).
  static std::size_t bytes_needed(std::int64_t transitions, std::int64_t points_per_obs) {
    return static_cast<std::size_t>(transitions) * (fixed_bytes_per_entry() +
                                                    static_cast<std::size_t>(points_per_obs) * bytes_per_point());
  }

  /// Stores the first observations of every environment (call once, before add()).
  void start(std::span<const Obs> observations) {
    require<ShapeError>(static_cast<int>(observations.size()) == E_, "ReplayBuffer::start: ", observations.size(),
                        " observations for ", E_, " environments");
    require(newest_ < 0, "ReplayBuffer::start: the buffer has already started");
    newest_ = 0;
    oldest_ = 0;
    write_observations(0, [&](int e) -> const Obs& { return observations[static_cast<std::size_t>(e)]; });
  }
  /// Convenience for a VectorEnv's results.
  void start(const std::vector<StepResult<Obs>>& results) {
    std::vector<Obs> obs;
    for (const auto& r : results) obs.push_back(r.observation);
    start(std::span<const Obs>(obs));
  }

  /// Records one step of every environment: the actions taken in the current observations ([E, A]), the
  /// rewards and flags, and the next observations (results[e].observation, which is the first observation of a
  /// new episode where the episode ended); final(e) gives the last observation of an episode that ended.
  template <class FinalFn>
  void add(nn::In<float> actions, const std::vector<StepResult<Obs>>& results, FinalFn&& final) {
    require(newest_ >= 0, "ReplayBuffer::add: call start() with the first observations first");
    require<ShapeError>(actions.rows() == E_ && actions.cols() == A && static_cast<int>(results.size()) == E_,
                        "ReplayBuffer::add: expected [", E_, " x ", A, "] actions and ", E_, " results, got [",
                        actions.rows(), " x ", actions.cols(), "] and ", results.size());
    const std::int64_t t = newest_;
    // the next slot: drop the oldest when the time ring is full
    if (newest_ + 1 - oldest_ >= T_) drop_oldest();
    newest_ = t + 1;
    const std::int64_t cur = slot(t), nxt = slot(t + 1);
    for (int e = 0; e < E_; ++e) {  // clear the reused slot's entries before writing
      const auto j = static_cast<std::size_t>(nxt * E_ + e);
      obs_start_[j] = -1;
      obs_count_[j] = 0;
      final_start_[j] = -1;
      final_count_[j] = 0;
      flags_[j] = 0;
    }
    for (int e = 0; e < E_; ++e) {
      const auto i = static_cast<std::size_t>(cur * E_ + e);
      const auto& r = results[static_cast<std::size_t>(e)];
      require(std::isfinite(r.reward), "ReplayBuffer::add: reward of environment ", e, " is not finite");
      for (int k = 0; k < A; ++k) actions_[i * A + static_cast<std::size_t>(k)] = actions(e, k);
      rewards_[i] = static_cast<float>(r.reward);
      flags_[i] = static_cast<std::uint8_t>((r.terminated ? 1 : 0) | (r.truncated ? 2 : 0));
      if (r.terminated || r.truncated) {
        const Obs& f = final(e);
        for (int k = 0; k < S; ++k) final_states_[i * S + static_cast<std::size_t>(k)] = f.state[static_cast<std::size_t>(k)];
        if constexpr (CloudWidth > 0) {
          const auto [start, n] = write_cloud(f.cloud.view(), t);
          final_start_[i] = start;
          final_count_[i] = static_cast<std::int32_t>(n);
        }
      }
    }
    write_observations(t + 1, [&](int e) -> const Obs& { return results[static_cast<std::size_t>(e)].observation; });
  }

  /// Restarts every environment's episode without an action (resuming a run whose environments cannot be
  /// restored): the current observations become the final observations of the last stored step, which is marked
  /// truncated where its episode had not ended, and the new first observations take their place.
  void restart(std::span<const Obs> observations) {
    require(newest_ >= 0, "ReplayBuffer::restart: the buffer has not started");
    require<ShapeError>(static_cast<int>(observations.size()) == E_, "ReplayBuffer::restart: ", observations.size(),
                        " observations for ", E_, " environments");
    const std::int64_t t = newest_;
    if (t > oldest_) {
      const std::int64_t prev = slot(t - 1), cur = slot(t);
      for (int e = 0; e < E_; ++e) {
        const auto i = static_cast<std::size_t>(prev * E_ + e), j = static_cast<std::size_t>(cur * E_ + e);
        if (flags_[i] & 3) continue;  // that episode ended at t - 1: the current observation starts a new one
        flags_[i] |= 2;
        for (int k = 0; k < S; ++k) final_states_[i * S + static_cast<std::size_t>(k)] = states_[j * S + static_cast<std::size_t>(k)];
        final_start_[i] = obs_start_[j];  // the points stay where they are, now owned by slot t - 1
        final_count_[i] = obs_count_[j];
      }
    }
    const std::int64_t cur = slot(t);
    for (int e = 0; e < E_; ++e) {
      const auto j = static_cast<std::size_t>(cur * E_ + e);
      obs_start_[j] = -1;
      obs_count_[j] = 0;
    }
    write_observations(t, [&](int e) -> const Obs& { return observations[static_cast<std::size_t>(e)]; });
  }
  void restart(const std::vector<StepResult<Obs>>& results) {
    std::vector<Obs> obs;
    for (const auto& r : results) obs.push_back(r.observation);
    restart(std::span<const Obs>(obs));
  }

  /// Transitions stored (those whose action is known).
  std::int64_t size() const { return newest_ < 0 ? 0 : (newest_ - oldest_) * E_; }
  std::int64_t capacity() const { return (T_ - 1) * E_; }
  int num_envs() const { return E_; }
  /// The current observations (the newest slot), in environment order.
  std::vector<Obs> newest_observations() const {
    std::vector<Obs> out;
    for (int e = 0; e < E_; ++e) out.push_back(read_obs(newest_, e, false));
    return out;
  }

  /// Memory the buffer holds now, in bytes (its arrays' capacities).
  std::size_t memory_bytes() const {
    return states_.capacity() * sizeof(float) + final_states_.capacity() * sizeof(float) +
           actions_.capacity() * sizeof(float) + rewards_.capacity() * sizeof(float) + flags_.capacity() +
           (obs_start_.capacity() + final_start_.capacity()) * sizeof(Index) +
           (obs_count_.capacity() + final_count_.capacity()) * sizeof(std::int32_t) +
           xyz_.capacity() * sizeof(float) + colour_.capacity() * sizeof(colour_type);
  }
  std::size_t max_bytes() const { return max_bytes_; }
  Index point_capacity() const { return point_capacity_; }

  /// Samples n transitions uniformly with replacement into out.
  void sample(std::int64_t n, Batch& out) {
    require(size() > 0, "ReplayBuffer::sample: the buffer holds no transition yet");
    require(n > 0, "ReplayBuffer::sample: batch size must be positive, got ", n);
    out.index.resize(static_cast<std::size_t>(n));
    for (auto& idx : out.index) idx = oldest_ * E_ + static_cast<std::int64_t>(rng_.below(static_cast<std::uint64_t>(size())));
    gather(out.index, out);
  }
  /// Gathers the transitions of the given absolute indices (time * num_envs + env) into out.
  void gather(std::span<const std::int64_t> indices, Batch& out) const {
    const auto n = static_cast<Eigen::Index>(indices.size());
    out.obs.clear();
    out.next_obs.clear();
    out.obs.states.resize(n, S);
    out.next_obs.states.resize(n, S);
    out.actions.resize(n, A);
    out.rewards.resize(n, 1);
    out.terminated.resize(n, 1);
    out.truncated.resize(n, 1);
    for (Eigen::Index b = 0; b < n; ++b) {
      const std::int64_t idx = indices[static_cast<std::size_t>(b)];
      const std::int64_t t = idx / E_;
      const int e = static_cast<int>(idx % E_);
      require(t >= oldest_ && t < newest_, "ReplayBuffer::gather: transition ", idx, " is not stored");
      const auto i = static_cast<std::size_t>(slot(t) * E_ + e);
      for (int k = 0; k < A; ++k) out.actions(b, k) = actions_[i * A + static_cast<std::size_t>(k)];
      out.rewards(b, 0) = rewards_[i];
      out.terminated(b, 0) = (flags_[i] & 1) ? 1.0f : 0.0f;
      out.truncated(b, 0) = (flags_[i] & 2) ? 1.0f : 0.0f;
      append_obs(out.obs, i, false, b);
      if (flags_[i] & 3)
        append_obs(out.next_obs, i, true, b);
      else
        append_obs(out.next_obs, static_cast<std::size_t>(slot(t + 1) * E_ + e), false, b);
    }
    out.obs.batch = n;
    out.next_obs.batch = n;
  }

  Rng& rng() { return rng_; }

  /// Visits every array of the buffer as (name, pointer, element count) and the counters, for checkpoints.
  /// load_arrays() restores what this wrote.
  template <class F>
  void for_each_array(F&& f) {
    f("states", states_);
    f("final_states", final_states_);
    f("actions", actions_);
    f("rewards", rewards_);
    f("flags", flags_);
    f("obs_start", obs_start_);
    f("obs_count", obs_count_);
    f("final_start", final_start_);
    f("final_count", final_count_);
    f("xyz", xyz_);
    f("colour", colour_);
  }
  /// Whether the named array has a fixed size (the point arrays grow).
  static bool fixed_size_array(const std::string& name) { return name != "xyz" && name != "colour";
  }
  /// Counters: oldest and newest time, the point ring's head and tail, the time ring's size and the number of
  /// environments (checked on load).
  std::vector<std::int64_t> counters() const {
    return {oldest_, newest_, head_, T_, E_, static_cast<std::int64_t>(point_capacity_)};
  }
  /// Checks saved counters against this buffer's configuration (IoError when they do not fit).
  void check_counters(std::span<const std::int64_t> c) const {
    require<IoError>(c.size() == 6, "ReplayBuffer: saved counters have ", c.size(), " values, expected 6");
    require<IoError>(c[3] == T_ && c[4] == E_, "ReplayBuffer: the saved buffer has ", c[3], " time slots of ", c[4],
                     " environments, this one ", T_, " of ", E_);
    require<IoError>(c[5] == static_cast<std::int64_t>(point_capacity_), "ReplayBuffer: the saved buffer holds ",
                     c[5], " points, this one ", point_capacity_, " (another memory bound)");
    require<IoError>(c[0] >= 0 && c[1] >= c[0] && c[1] - c[0] < T_ && c[2] >= 0 && c[2] <= point_capacity_,
                     "ReplayBuffer: the saved counters are inconsistent");
  }
  void set_counters(std::span<const std::int64_t> c) {
    check_counters(c);
    oldest_ = c[0];
    newest_ = c[1];
    head_ = c[2];
  }

 private:
  std::int64_t slot(std::int64_t t) const { return t % T_; }

  template <class Get>
  void write_observations(std::int64_t t, Get&& get) {
    const std::int64_t s = slot(t);
    for (int e = 0; e < E_; ++e) {
      const Obs& o = get(e);
      const auto i = static_cast<std::size_t>(s * E_ + e);
      for (int k = 0; k < S; ++k) {
        require(std::isfinite(o.state[static_cast<std::size_t>(k)]), "ReplayBuffer: state value ", k,
                " of environment ", e, " is not finite");
        states_[i * S + static_cast<std::size_t>(k)] = o.state[static_cast<std::size_t>(k)];
      }
      if constexpr (CloudWidth > 0) {
        const auto [start, n] = write_cloud(o.cloud.view(), t);
        obs_start_[i] = start;
        obs_count_[i] = static_cast<std::int32_t>(n);
      }
    }
  }

  // Writes a cloud at the ring's head (wrapping to 0 when it does not fit before the end), dropping the oldest
  // time slots whose points it would overwrite. t is the slot being written, which must never be dropped.
  template <class V>
  std::pair<Index, Index> write_cloud(V cloud, std::int64_t t) {
    const Index n = cloud.size();
    require(n <= point_capacity_, "ReplayBuffer: a cloud of ", n, " points exceeds the memory bound (room for ",
            point_capacity_, " points)");
    require(n < std::numeric_limits<std::int32_t>::max(), "ReplayBuffer: a cloud of ", n, " points is too large");
    Index h = head_;
    if (h + n > point_capacity_) h = 0;
    while (oldest_ < t && slot_overlaps(oldest_, h, h + n)) drop_oldest();
    require(!slot_overlaps(t, h, h + n), "ReplayBuffer: the memory bound (", point_capacity_,
            " points) is too small for one step of ", E_, " environments");
    const auto need = static_cast<std::size_t>(h + n);
    if (xyz_.size() < 3 * need) {
      const std::size_t grown = std::min<std::size_t>(static_cast<std::size_t>(point_capacity_),
                                                      std::max<std::size_t>(need, xyz_.size() / 3 * 2));
      xyz_.reserve(3 * grown);  // exactly: resize alone may double the capacity past the memory bound
      xyz_.resize(3 * grown);
      if constexpr (has_colour) {
        colour_.reserve(3 * grown);
        colour_.resize(3 * grown);
      }
    }
    for (Index p = 0; p < n; ++p) {
      const float* src = cloud.point(p);
      for (int k = 0; k < 3; ++k) {
        require(std::isfinite(src[k]), "ReplayBuffer: point ", p, " has a non-finite coordinate ", k);
        xyz_[static_cast<std::size_t>(3 * (h + p) + k)] = src[k];
      }
      if constexpr (has_colour)
        for (int k = 0; k < 3; ++k) colour_[static_cast<std::size_t>(3 * (h + p) + k)] = Colour::encode(src[3 + k], p, k);
    }
    head_ = h + n;
    return {h, n};
  }
  bool slot_overlaps(std::int64_t t, Index lo, Index hi) const {
    if (hi <= lo) return false;
    const std::int64_t s = slot(t);
    for (int e = 0; e < E_; ++e) {
      const auto i = static_cast<std::size_t>(s * E_ + e);
      if (obs_start_[i] >= 0 && obs_start_[i] < hi && obs_start_[i] + obs_count_[i] > lo) return true;
      if (final_start_[i] >= 0 && final_start_[i] < hi && final_start_[i] + final_count_[i] > lo) return true;
    }
    return false;
  }
  void drop_oldest() {
    const std::int64_t s = slot(oldest_);
    for (int e = 0; e < E_; ++e) {
      const auto i = static_cast<std::size_t>(s * E_ + e);
      obs_start_[i] = final_start_[i] = -1;
      obs_count_[i] = final_count_[i] = 0;
    }
    ++oldest_;
  }

  void append_obs(ObsBatch<CloudWidth, StateDim>& ob, std::size_t i, bool final, Eigen::Index row) const {
    const auto& st = final ? final_states_ : states_;
    for (int k = 0; k < S; ++k) ob.states(row, k) = st[i * S + static_cast<std::size_t>(k)];
    if constexpr (CloudWidth > 0) {
      const Index start = final ? final_start_[i] : obs_start_[i];
      const Index n = final ? final_count_[i] : obs_count_[i];
      float* dst = ob.clouds.append_cloud(n);
      for (Index p = 0; p < n; ++p) {
        for (int k = 0; k < 3; ++k) dst[p * CloudWidth + k] = xyz_[static_cast<std::size_t>(3 * (start + p) + k)];
        if constexpr (has_colour)
          for (int k = 0; k < 3; ++k)
            dst[p * CloudWidth + 3 + k] = Colour::decode(colour_[static_cast<std::size_t>(3 * (start + p) + k)]);
      }
    }
  }
  Obs read_obs(std::int64_t t, int e, bool final) const {
    ObsBatch<CloudWidth, StateDim> ob;
    ob.states.resize(1, S);
    append_obs(ob, static_cast<std::size_t>(slot(t) * E_ + e), final, 0);
    Obs o;
    for (int k = 0; k < S; ++k) o.state[static_cast<std::size_t>(k)] = ob.states(0, k);
    if constexpr (CloudWidth > 0) o.cloud = typename Obs::Cloud(ob.clouds.cloud(0));
    return o;
  }

  int E_;
  std::int64_t T_ = 0;
  Rng rng_;
  std::size_t max_bytes_;
  Index point_capacity_ = 0;
  std::int64_t oldest_ = 0, newest_ = -1;
  Index head_ = 0;
  std::vector<float> states_, final_states_, actions_, rewards_;
  std::vector<std::uint8_t> flags_;
  std::vector<Index> obs_start_, final_start_;
  std::vector<std::int32_t> obs_count_, final_count_;
  std::vector<float> xyz_;
  std::vector<colour_type> colour_;
};

}  // namespace pprl::rl
