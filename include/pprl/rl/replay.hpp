#pragma once
// Replay of ragged point-cloud observations, laid out as the reference's [T, B] arrays: time slots of
// num_envs entries, each observation stored once (the next observation of step t is the observation of step
// t + 1 of the same environment; the last observation of an episode that ended is stored beside its step,
// since the slot after it holds the reset). The clouds' points live in one flat ring buffer with per-entry
// offsets, in the order of time around the ring; xyz is float, colour is float or uint8 by a policy. The
// capacity is given in transitions and the memory in bytes: when either is reached the oldest time slot is
// dropped. Sampling is uniform with replacement over the stored transitions, from the buffer's own seeded
// generator. Every step is checked before anything is stored (a refused step changes nothing), and a buffer
// restored from a checkpoint is checked against every invariant the sampling and the writing rely on (see
// check()) before it replaces the buffer's contents.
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

/// Colours stored as float (exact); a non-finite colour is an error, as a non-finite coordinate is.
struct FloatColour {
  using type = float;
  static type encode(float c, Index point, int channel) {
    if (!std::isfinite(c))
      throw InvalidArgument(pprl::detail::cat("ReplayBuffer: point ", point, " has a non-finite colour channel ",
                                              channel));
    return c;
  }
  static float decode(type c) { return c; }
  /// Whether a stored value is one that encode() gives (checked when a buffer is restored).
  static bool valid(type c) { return std::isfinite(c); }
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
  static bool valid(type) { return true; }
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
    for (int e = 0; e < E_; ++e) check_obs(observations[static_cast<std::size_t>(e)], "observation", e);
    newest_ = 0;
    oldest_ = 0;
    for (int e = 0; e < E_; ++e) {  // the first slot starts clean (a restored buffer may hold old flags there)
      const auto j = static_cast<std::size_t>(e);
      final_start_[j] = -1;
      final_count_[j] = 0;
      flags_[j] = 0;
    }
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
    // everything is checked before anything changes: a refused step leaves the buffer as it was
    for (int e = 0; e < E_; ++e) {
      const auto& r = results[static_cast<std::size_t>(e)];
      for (int k = 0; k < A; ++k)
        require(std::isfinite(actions(e, k)), "ReplayBuffer::add: action ", k, " of environment ", e, " is not finite");
      require(std::isfinite(r.reward), "ReplayBuffer::add: reward of environment ", e, " is not finite");
      check_obs(r.observation, "observation", e);
      if (r.terminated || r.truncated) check_obs(final(e), "final observation", e);
    }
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
    for (int e = 0; e < E_; ++e) check_obs(observations[static_cast<std::size_t>(e)], "observation", e);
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
  /// Samples n transitions with replacement into out, a share of them (rows k with floor((k + 1) * share) >
  /// floor(k * share): spread evenly over the batch) uniformly from the absolute indices [first, last) that the
  /// buffer still holds (e.g. demonstrations at its start), the others uniformly from the whole buffer. When none
  /// of [first, last) is held any more, every row comes from the whole buffer. share 0 draws what sample() draws.
  void sample_with_share(std::int64_t n, Batch& out, std::int64_t first, std::int64_t last, double share) {
    require(size() > 0, "ReplayBuffer::sample_with_share: the buffer holds no transition yet");
    require(n > 0, "ReplayBuffer::sample_with_share: batch size must be positive, got ", n);
    require(share >= 0.0 && share <= 1.0, "ReplayBuffer::sample_with_share: the share must be in [0, 1], got ", share);
    require(first <= last, "ReplayBuffer::sample_with_share: the range [", first, ", ", last, ") is reversed");
    const std::int64_t all = oldest_ * E_, lo = std::max(first, all), hi = std::min(last, all + size());
    out.index.resize(static_cast<std::size_t>(n));
    for (std::int64_t k = 0; k < n; ++k) {
      const bool focus = hi > lo && std::floor(static_cast<double>(k + 1) * share) > std::floor(static_cast<double>(k) * share);
      out.index[static_cast<std::size_t>(k)] =
          focus ? lo + static_cast<std::int64_t>(rng_.below(static_cast<std::uint64_t>(hi - lo)))
                : all + static_cast<std::int64_t>(rng_.below(static_cast<std::uint64_t>(size())));
    }
    gather(out.index, out);
  }
  /// The absolute index (time * num_envs + env) the next add() gives environment 0's transition.
  std::int64_t next_index() const { return newest_ * E_; }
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
  const Rng& rng() const { return rng_; }
  /// Whether start() has been called (the newest slot holds the current observations).
  bool started() const { return newest_ >= 0; }

  /// Visits every array of the buffer as (name, vector), for checkpoints; Saved::for_each_array visits a saved
  /// buffer's arrays under the same names.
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
  /// Whether the named array has a fixed size (the point arrays grow, up to 3 x point_capacity() values).
  static bool fixed_size_array(const std::string& name) { return name != "xyz" && name != "colour"; }
  /// The number of values of the named array (of the point arrays, the most they hold).
  std::int64_t saved_size(const std::string& name) const {
    const std::int64_t n = T_ * E_;
    if (name == "states" || name == "final_states") return n * S;
    if (name == "actions") return n * A;
    if (name == "xyz") return 3 * static_cast<std::int64_t>(point_capacity_);
    if (name == "colour") return has_colour ? 3 * static_cast<std::int64_t>(point_capacity_) : 0;
    return n;
  }
  /// The buffer's counters: the oldest and newest time, the point ring's head, and the configuration they are
  /// of (the time slots, the environments and the point capacity, checked against the buffer's on a restore).
  struct Counters {
    std::int64_t oldest = 0, newest = -1, head = 0, slots = 0, envs = 0, point_capacity = 0;
    /// Each counter with its name (as the checkpoints save it: replay.counters.<name>).
    template <class F>
    void for_each(F&& f) {
      f("oldest", oldest);
      f("newest", newest);
      f("head", head);
      f("slots", slots);
      f("envs", envs);
      f("point_capacity", point_capacity);
    }
    bool operator==(const Counters&) const = default;
  };
  Counters counters() const { return {oldest_, newest_, head_, T_, E_, static_cast<std::int64_t>(point_capacity_)}; }

  /// A buffer's contents as a checkpoint holds them: the arrays, the counters and the sampling generator.
  struct Saved {
    std::vector<float> states, final_states, actions, rewards;
    std::vector<std::uint8_t> flags;
    std::vector<Index> obs_start;
    std::vector<std::int32_t> obs_count;
    std::vector<Index> final_start;
    std::vector<std::int32_t> final_count;
    std::vector<float> xyz;
    std::vector<colour_type> colour;
    Counters counters;
    Rng rng;
    template <class F>
    void for_each_array(F&& f) {
      f("states", states);
      f("final_states", final_states);
      f("actions", actions);
      f("rewards", rewards);
      f("flags", flags);
      f("obs_start", obs_start);
      f("obs_count", obs_count);
      f("final_start", final_start);
      f("final_count", final_count);
      f("xyz", xyz);
      f("colour", colour);
    }
  };
  /// A copy of the buffer's contents (check() accepts it).
  Saved saved() const {
    return Saved{states_,  final_states_, actions_, rewards_, flags_,     obs_start_, obs_count_,
                 final_start_, final_count_, xyz_,    colour_,  counters(), rng_};
  }
  /// Checks saved contents against this buffer's configuration and against every invariant that sampling and
  /// writing rely on; an IoError names the source, the array, the entry and what is wrong. The invariants:
  ///  - the arrays' sizes: T x E entries (times the state and action widths), at most 3 x point_capacity()
  ///    coordinates, a multiple of 3, and as many colour values (none without colour);
  ///  - the counters: this buffer's slots, environments and point capacity; 0 <= oldest <= newest < oldest + T
  ///    (or oldest 0 and newest -1 before start(), with no points); 0 <= head <= the stored points;
  ///  - every state, final state, action, reward and coordinate finite, every colour one the policy stores, every
  ///    flag in 0..3;
  ///  - the entries of slots outside [oldest, newest] hold no observation (start -1, count 0); for each step t
  ///    in [oldest, newest] and environment: an observation of 0 <= start, 0 <= count, start + count <= the
  ///    stored points (with clouds; start -1 and count 0 without), and a final observation exactly where the
  ///    step t < newest ended (flags & 3: the next observation is then the final one, otherwise the observation
  ///    of step t + 1), in bounds likewise; the newest step has flags 0 and no final observation;
  ///  - the point ring's order: the points of the stored observations, read around the ring from the head, do
  ///    not overlap, do not cross the head, and belong to ever newer steps (so that a new cloud only overwrites
  ///    the oldest steps' points, which are dropped first);
  ///  - the generator's state is not the degenerate all-zero one.
  void check(const Saved& s, const std::string& source) const {
    auto fail = [&](const char* name, const auto&... parts) {
      throw IoError(pprl::detail::cat(source, ": replay tensor '", name, "' ", parts...));
    };
    const auto n = static_cast<std::size_t>(T_ * E_);
    auto size_is = [&](const char* name, std::size_t got, std::size_t want) {
      if (got != want) fail(name, "has ", got, " values, expected ", want);
    };
    size_is("states", s.states.size(), n * S);
    size_is("final_states", s.final_states.size(), n * S);
    size_is("actions", s.actions.size(), n * A);
    size_is("rewards", s.rewards.size(), n);
    size_is("flags", s.flags.size(), n);
    size_is("obs_start", s.obs_start.size(), n);
    size_is("obs_count", s.obs_count.size(), n);
    size_is("final_start", s.final_start.size(), n);
    size_is("final_count", s.final_count.size(), n);
    const auto cap = static_cast<std::size_t>(point_capacity_);
    if (s.xyz.size() % 3 != 0 || s.xyz.size() > 3 * cap)
      fail("xyz", "has ", s.xyz.size(), " values, expected a multiple of 3 up to 3 x ", cap, " (the point capacity)");
    size_is("colour", s.colour.size(), has_colour ? s.xyz.size() : 0);
    const auto stored = static_cast<Index>(s.xyz.size() / 3);
    // the counters
    const Counters& c = s.counters;
    if (c.slots != T_ || c.envs != E_)
      fail("counters.slots", "and 'counters.envs' describe a buffer of ", c.slots, " time slots of ", c.envs,
           " environments, this one has ", T_, " of ", E_);
    if (c.point_capacity != static_cast<std::int64_t>(point_capacity_))
      fail("counters.point_capacity", "describes a buffer with room for ", c.point_capacity, " points, this one has "
           "room for ", point_capacity_, " (another memory bound)");
    const std::int64_t oldest = c.oldest, newest = c.newest, head = c.head;
    if (newest < 0) {
      if (newest != -1 || oldest != 0)
        fail("counters.newest", "is ", newest, " with 'counters.oldest' ", oldest,
             ": a buffer that has not started has -1 and 0");
      if (stored != 0) fail("xyz", "holds ", stored, " points, but the buffer has not started");
    } else if (oldest < 0 || oldest > newest || newest - oldest >= T_ || newest > max_time()) {
      fail("counters.oldest", "and 'counters.newest' are ", oldest, " and ", newest,
           ": expected 0 <= oldest <= newest < oldest + ", T_, " (the time slots), newest <= ", max_time());
    }
    if (head < 0 || head > stored)
      fail("counters.head", "puts the point ring's head at ", head, ", outside the ", stored, " stored points");
    if (CloudWidth == 0 && stored != 0) fail("xyz", "holds ", stored, " points, a buffer of states stores none");
    // the values
    auto finite = [&](const char* name, const std::vector<float>& v) {
      for (std::size_t i = 0; i < v.size(); ++i)
        if (!std::isfinite(v[i])) fail(name, "entry ", i, " is not finite (", v[i], ")");
    };
    finite("states", s.states);
    finite("final_states", s.final_states);
    finite("actions", s.actions);
    finite("rewards", s.rewards);
    finite("xyz", s.xyz);
    for (std::size_t i = 0; i < s.colour.size(); ++i)
      if (!Colour::valid(s.colour[i])) fail("colour", "entry ", i, " is not a colour (", +s.colour[i], ")");
    auto where = [&](std::size_t i) {
      return pprl::detail::cat("entry ", i, " (slot ", i / static_cast<std::size_t>(E_), ", env ",
                               i % static_cast<std::size_t>(E_), ")");
    };
    for (std::size_t i = 0; i < n; ++i)
      if (s.flags[i] > 3)
        fail("flags", where(i), " is ", +s.flags[i], ", flags are 0 to 3 (terminated 1 | truncated 2)");
    // the entries
    std::vector<std::int64_t> time_of(static_cast<std::size_t>(T_), -1);
    for (std::int64_t t = oldest; t <= newest; ++t) time_of[static_cast<std::size_t>(slot(t))] = t;
    auto absent = [&](const char* start_name, const char* count_name, std::size_t i, Index start,
                      std::int32_t count, const std::string& why) {
      if (start != -1) fail(start_name, where(i), " is ", start, ", expected -1: ", why);
      if (count != 0) fail(count_name, where(i), " is ", count, ", expected 0: ", why);
    };
    auto in_bounds = [&](const char* start_name, const char* count_name, std::size_t i, Index start,
                         std::int32_t count, const std::string& what) {
      if (start == -1) fail(start_name, where(i), " is -1: ", what, " is missing");
      if (start < 0) fail(start_name, where(i), " is ", start, ", a negative start for ", what);
      if (count < 0) fail(count_name, where(i), " is negative (", count, ")");
      if (start > stored || count > stored - start)
        fail(start_name, where(i), " and its '", count_name, "' point past the stored points (start ", start,
             ", count ", count, ", ", stored, " stored)");
    };
    for (std::size_t i = 0; i < n; ++i) {
      const std::int64_t t = time_of[i / static_cast<std::size_t>(E_)];
      if (t < 0) {
        const std::string why = "the slot holds no stored step";
        absent("obs_start", "obs_count", i, s.obs_start[i], s.obs_count[i], why);
        absent("final_start", "final_count", i, s.final_start[i], s.final_count[i], why);
        continue;
      }
      const std::string step = pprl::detail::cat("step ", t);
      if constexpr (CloudWidth == 0)
        absent("obs_start", "obs_count", i, s.obs_start[i], s.obs_count[i], "a buffer of states stores no points");
      else
        in_bounds("obs_start", "obs_count", i, s.obs_start[i], s.obs_count[i], "the observation of stored " + step);
      if (t == newest && s.flags[i] != 0)
        fail("flags", where(i), " is ", +s.flags[i], ", expected 0: ", step, " is the newest, without an action yet");
      const bool ended = t < newest && (s.flags[i] & 3) != 0;
      if constexpr (CloudWidth == 0) {
        absent("final_start", "final_count", i, s.final_start[i], s.final_count[i], "a buffer of states stores no points");
      } else {
        if (ended)
          in_bounds("final_start", "final_count", i, s.final_start[i], s.final_count[i],
                    pprl::detail::cat("the final observation of the episode that ended at ", step, " (flags ",
                                      +s.flags[i], ")"));
        else
          absent("final_start", "final_count", i, s.final_start[i], s.final_count[i],
                 t == newest ? step + " is the newest, which has no final observation"
                             : pprl::detail::cat("no episode ended at ", step, " (flags ", +s.flags[i], ")"));
      }
    }
    // the point ring's order: positions counted around the ring from the head (the oldest points come first)
    if constexpr (CloudWidth > 0) {
      struct Range {
        Index key, end;
        std::size_t i;
        bool final;
      };
      std::vector<Range> ranges;
      Index last = 0;  // where the points of the steps before end
      for (std::int64_t t = oldest; t <= newest; ++t) {
        ranges.clear();
        for (int e = 0; e < E_; ++e) {
          const auto i = static_cast<std::size_t>(slot(t) * E_ + e);
          for (const bool final : {false, true}) {
            const Index start = final ? s.final_start[i] : s.obs_start[i];
            const Index count = final ? s.final_count[i] : s.obs_count[i];
            if (count == 0) continue;
            if (start < head && start + count > head)
              fail(final ? "final_start" : "obs_start", where(i), " of step ", t, " crosses the point ring's head (start ",
                   start, ", count ", count, ", head ", head, "), where the newest points end");
            const Index key = start >= head ? start - head : start + point_capacity_ - head;
            ranges.push_back({key, key + count, i, final});
          }
        }
        std::sort(ranges.begin(), ranges.end(), [](const Range& a, const Range& b) { return a.key < b.key; });
        const Index before = last;
        for (const auto& r : ranges) {
          if (r.key < last) {
            const Index start = r.final ? s.final_start[r.i] : s.obs_start[r.i];
            const Index count = r.final ? s.final_count[r.i] : s.obs_count[r.i];
            fail(r.final ? "final_start" : "obs_start", where(r.i), " of step ", t, " (start ", start, ", count ", count,
                 ", head ", head, ") ",
                 r.key < before ? "overlaps or precedes the points of an older step in the ring"
                                : "overlaps the points of another observation of its step");
          }
          last = r.end;
        }
      }
    }
    if (const char* why = s.rng.state().invalid_because()) fail("rng", "holds an invalid generator state: ", why);
  }
  /// Exchanges the buffer's contents with saved ones that check() accepted (the previous contents end up in s,
  /// so that a restore can be undone).
  void swap(Saved& s) noexcept {
    using std::swap;
    swap(states_, s.states);
    swap(final_states_, s.final_states);
    swap(actions_, s.actions);
    swap(rewards_, s.rewards);
    swap(flags_, s.flags);
    swap(obs_start_, s.obs_start);
    swap(obs_count_, s.obs_count);
    swap(final_start_, s.final_start);
    swap(final_count_, s.final_count);
    swap(xyz_, s.xyz);
    swap(colour_, s.colour);
    swap(oldest_, s.counters.oldest);
    swap(newest_, s.counters.newest);
    swap(head_, s.counters.head);
    swap(rng_, s.rng);
  }
  /// Checks saved contents and takes them (a refused state changes nothing).
  void restore(Saved s, const std::string& source) {
    check(s, source);
    swap(s);
  }

 private:
  std::int64_t slot(std::int64_t t) const { return t % T_; }
  // The largest newest time: absolute indices (time x num_envs + env) of the next step stay in range.
  std::int64_t max_time() const { return std::numeric_limits<std::int64_t>::max() / E_ - 2; }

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

  // Checks an observation before anything is stored: a finite state, a cloud within the memory bound with finite
  // coordinates and colours the policy can store.
  void check_obs(const Obs& o, const char* what, int e) const {
    for (int k = 0; k < S; ++k)
      require(std::isfinite(o.state[static_cast<std::size_t>(k)]), "ReplayBuffer: state value ", k, " of the ", what,
              " of environment ", e, " is not finite");
    if constexpr (CloudWidth > 0) {
      const auto cloud = o.cloud.view();
      const Index n = cloud.size();
      require(n <= point_capacity_, "ReplayBuffer: a cloud of ", n, " points exceeds the memory bound (room for ",
              point_capacity_, " points)");
      require(n < std::numeric_limits<std::int32_t>::max(), "ReplayBuffer: a cloud of ", n, " points is too large");
      for (Index p = 0; p < n; ++p) {
        const float* src = cloud.point(p);
        for (int k = 0; k < 3; ++k)
          require(std::isfinite(src[k]), "ReplayBuffer: point ", p, " of the ", what, " of environment ", e,
                  " has a non-finite coordinate ", k);
        if constexpr (has_colour)
          for (int k = 0; k < 3; ++k) (void)Colour::encode(src[3 + k], p, k);
      }
    }
  }

  // Writes a (checked) cloud at the ring's head, or at 0 when it does not fit before the end, whose unused points
  // are then given up, dropping the oldest time slots whose points it overwrites or gives up. t is the slot being
  // written, which must never be dropped.
  template <class V>
  std::pair<Index, Index> write_cloud(V cloud, std::int64_t t) {
    const Index n = cloud.size();
    Index h = head_, skip_lo = 0, skip_hi = 0;
    if (h + n > point_capacity_) {
      skip_lo = h;
      skip_hi = point_capacity_;
      h = 0;
    }
    make_room(t, h, h + n, skip_lo, skip_hi);
    require(!slot_overlaps(t, h, h + n) && !slot_overlaps(t, skip_lo, skip_hi), "ReplayBuffer: the memory bound (",
            point_capacity_, " points) is too small for one step of ", E_, " environments");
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
      for (int k = 0; k < 3; ++k) xyz_[static_cast<std::size_t>(3 * (h + p) + k)] = src[k];
      if constexpr (has_colour)
        for (int k = 0; k < 3; ++k) colour_[static_cast<std::size_t>(3 * (h + p) + k)] = Colour::encode(src[3 + k], p, k);
    }
    head_ = h + n;
    return {h, n};
  }
  // Drops the oldest slots (never t) with points in [lo, hi) or [lo2, hi2). The points are stored in the order of
  // time around the ring, so the slots in the way are the oldest ones with points (slots without points between
  // them go with them); the first slot with points out of the way ends the search.
  void make_room(std::int64_t t, Index lo, Index hi, Index lo2, Index hi2) {
    for (std::int64_t u = oldest_; u < t; ++u) {
      if (slot_overlaps(u, lo, hi) || slot_overlaps(u, lo2, hi2)) {
        while (oldest_ <= u) drop_oldest();
      } else if (slot_has_points(u)) {
        break;
      }
    }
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
  bool slot_has_points(std::int64_t t) const {
    const std::int64_t s = slot(t);
    for (int e = 0; e < E_; ++e) {
      const auto i = static_cast<std::size_t>(s * E_ + e);
      if (obs_count_[i] > 0 || final_count_[i] > 0) return true;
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
