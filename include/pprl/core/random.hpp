#pragma once
// Seeded, platform-independent random numbers. The standard distributions differ between standard libraries,
// so pprl draws everything from its own generator (xoshiro256**, seeded by splitmix64) and its own transforms:
// the same seed gives the same clouds, masks and weights on every platform.
#include <array>
#include <bit>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numbers>

#include "pprl/core/error.hpp"

namespace pprl {

/// xoshiro256** generator with uniform, integer and normal draws.
class Rng {
  __extension__ typedef unsigned __int128 u128;

 public:
  using result_type = std::uint64_t;
  explicit Rng(std::uint64_t seed = 0) { reseed(seed); }

  /// Restarts the stream from a seed.
  void reseed(std::uint64_t seed) {
    for (auto& s : s_) {
      seed += 0x9E3779B97F4A7C15ull;
      std::uint64_t z = seed;
      z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
      z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
      s = z ^ (z >> 31);
    }
    has_spare_ = false;
  }

  static constexpr result_type min() { return 0; }
  static constexpr result_type max() { return std::numeric_limits<result_type>::max(); }

  /// Next raw 64-bit value.
  result_type operator()() {
    const std::uint64_t result = rotl(s_[1] * 5, 7) * 9;
    const std::uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return result;
  }

  /// Uniform double in [0, 1) with 53 random bits.
  double uniform() { return static_cast<double>((*this)() >> 11) * 0x1.0p-53; }
  /// Uniform value in [lo, hi).
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }

  /// Uniform integer in [0, n), unbiased (Lemire's multiply-and-reject). n must be > 0.
  std::uint64_t below(std::uint64_t n) {
    u128 m = static_cast<u128>((*this)()) * n;
    auto low = static_cast<std::uint64_t>(m);
    if (low < n) {
      const std::uint64_t threshold = (0 - n) % n;
      while (low < threshold) {
        m = static_cast<u128>((*this)()) * n;
        low = static_cast<std::uint64_t>(m);
      }
    }
    return static_cast<std::uint64_t>(m >> 64);
  }

  /// Standard normal draw (Box-Muller, the spare value is kept for the next call).
  double normal() {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    double u1 = 0.0;
    while (u1 <= 0.0) u1 = uniform();
    const double u2 = uniform();
    const double r = std::sqrt(-2.0 * std::log(u1));
    spare_ = r * std::sin(2.0 * std::numbers::pi * u2);
    has_spare_ = true;
    return r * std::cos(2.0 * std::numbers::pi * u2);
  }
  /// Normal draw with mean and standard deviation.
  double normal(double mean, double stddev) { return mean + stddev * normal(); }

  /// The full generator state, for checkpoints: set_state(state()) continues the stream exactly. As numbers
  /// (pack, unpack): the four words, the cached normal draw's bits and its flag, in that order.
  struct State {
    std::array<std::uint64_t, 4> words{};  ///< xoshiro256**'s state
    double spare = 0.0;                    ///< the second value of the last Box-Muller pair
    bool has_spare = false;                ///< whether the next normal() returns spare
    static constexpr std::size_t packed_size = 6;
    std::array<std::uint64_t, packed_size> pack() const {
      return {words[0], words[1], words[2], words[3], std::bit_cast<std::uint64_t>(spare), has_spare ? 1u : 0u};
    }
    /// The state of six packed numbers (a flag other than 0 or 1 makes it invalid: see invalid_because).
    static State unpack(const std::array<std::uint64_t, packed_size>& v) {
      State st;
      for (std::size_t i = 0; i < 4; ++i) st.words[i] = v[i];
      st.spare = std::bit_cast<double>(v[4]);
      st.has_spare = v[5] != 0;
      st.bad_flag_ = v[5] > 1;
      return st;
    }
    /// What makes a state one state() cannot give (nullptr: none): xoshiro's four words all zero (a fixed point
    /// that draws only zeros), a flag other than 0 or 1 (from unpack), a cached normal draw that is not finite.
    const char* invalid_because() const {
      if ((words[0] | words[1] | words[2] | words[3]) == 0) return "its four words are all zero (it would draw only zeros)";
      if (bad_flag_) return "its cached-draw flag is neither 0 nor 1";
      if (!std::isfinite(spare)) return "its cached normal draw is not finite";
      return nullptr;
    }
    bool valid() const { return invalid_because() == nullptr; }
    bool operator==(const State& o) const { return pack() == o.pack() && bad_flag_ == o.bad_flag_; }

   private:
    bool bad_flag_ = false;  // unpacked from a flag other than 0 or 1
  };
  State state() const {
    State st;
    for (std::size_t i = 0; i < 4; ++i) st.words[i] = s_[i];
    st.spare = spare_;
    st.has_spare = has_spare_;
    return st;
  }
  /// Restores a state (InvalidArgument, saying why, if it is not one state() can give).
  void set_state(const State& st) {
    if (const char* why = st.invalid_because()) throw InvalidArgument(detail::cat("Rng::set_state: not a generator state: ", why));
    for (std::size_t i = 0; i < 4; ++i) s_[i] = st.words[i];
    spare_ = st.spare;
    has_spare_ = st.has_spare;
  }

  /// Fisher-Yates shuffle of [first, last).
  template <class It>
  void shuffle(It first, It last) {
    const auto n = static_cast<std::uint64_t>(last - first);
    for (std::uint64_t i = n; i > 1; --i) {
      const auto j = below(i);
      using std::swap;
      swap(first[i - 1], first[j]);
    }
  }

 private:
  static constexpr std::uint64_t rotl(std::uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  std::uint64_t s_[4]{};
  double spare_ = 0.0;
  bool has_spare_ = false;
};

}  // namespace pprl
