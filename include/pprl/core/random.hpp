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

  /// The full generator state (four words, the cached normal draw and its flag as two more words), for
  /// checkpoints: set_state(state()) continues the stream exactly.
  std::array<std::uint64_t, 6> state() const {
    return {s_[0], s_[1], s_[2], s_[3], std::bit_cast<std::uint64_t>(spare_), has_spare_ ? 1u : 0u};
  }
  /// Whether a state is one state() can give: xoshiro's four words not all zero (the all-zero state is a fixed
  /// point that draws only zeros), the flag 0 or 1, the cached normal draw finite.
  static bool valid_state(const std::array<std::uint64_t, 6>& st) {
    return (st[0] | st[1] | st[2] | st[3]) != 0 && st[5] <= 1 && std::isfinite(std::bit_cast<double>(st[4]));
  }
  /// Restores a state (InvalidArgument if it is not valid_state()).
  void set_state(const std::array<std::uint64_t, 6>& st) {
    require(valid_state(st), "Rng::set_state: not a generator state (all-zero words, a flag other than 0 or 1, or "
            "a non-finite cached draw)");
    for (int i = 0; i < 4; ++i) s_[i] = st[static_cast<std::size_t>(i)];
    spare_ = std::bit_cast<double>(st[4]);
    has_spare_ = st[5] != 0;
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
