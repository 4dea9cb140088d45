#pragma once
// Morton (z-order) codes of patch centres as the PointPatchRL+Aux reference computes them (docs/reference.md
// section 5.1): each coordinate is quantised in float32 to q = int32(round_half_even(2^20 * (p + 1))), masked to
// 21 bits (values outside [-1, 1) wrap, as in the reference), and the bits are interleaved with x least
// significant: code = S(qx) | S(qy) << 1 | S(qz) << 2. Patches are ordered by descending code; ties (equal codes)
// keep the lower index first (the reference's argsort leaves them arbitrary).
#include <algorithm>
#include <cfenv>
#include <cmath>
#include <cstdint>
#include <utility>
#include <vector>

#include "pprl/cloud/batch.hpp"

namespace pprl::kernels {

/// Spreads the low 21 bits of v so that bit i lands at bit 3i (the standard magic numbers).
constexpr std::uint64_t morton_spread(std::uint64_t v) {
  v &= 0x1FFFFFull;
  v = (v | v << 32) & 0x1F00000000FFFFull;
  v = (v | v << 16) & 0x1F0000FF0000FFull;
  v = (v | v << 8) & 0x100F00F00F00F00Full;
  v = (v | v << 4) & 0x10C30C30C30C30C3ull;
  v = (v | v << 2) & 0x1249249249249249ull;
  return v;
}

/// The reference's 21-bit quantisation of one coordinate (float32 arithmetic, round half to even).
inline std::uint64_t morton_quantise(float p) {
  const float t = (p + 1.0f) * 1048576.0f;  // 2^20 (p + 1), as float32
  const float r = std::nearbyint(t);        // the default rounding mode: ties to even, as torch.round
  // int32 conversion (out-of-range values saturate in practice; the reference's overflow is UB-free here),
  // then the low 21 bits of the two's complement value
  const double rd = static_cast<double>(r);
  const std::int64_t q = rd >= 2147483647.0 ? 2147483647 : rd <= -2147483648.0 ? -2147483648LL : static_cast<std::int64_t>(r);
  return static_cast<std::uint64_t>(q) & 0x1FFFFFull;
}

/// The Morton code of a point.
inline std::uint64_t morton_code(float x, float y, float z) {
  return morton_spread(morton_quantise(x)) | morton_spread(morton_quantise(y)) << 1 |
         morton_spread(morton_quantise(z)) << 2;
}

/// The order of n points (xyz rows with the given stride) by descending Morton code, lower index first on ties,
/// written into `order`. `keys` is scratch: both vectors grow only when n exceeds their capacity, so a caller
/// that keeps them allocates nothing in steady state (std::sort on (code, index) pairs sorts in place, where
/// std::stable_sort would take a temporary buffer from the heap on every call).
inline void morton_order(const float* xyz, Index n, std::vector<std::pair<std::uint64_t, Index>>& keys,
                         std::vector<Index>& order, Index stride = 3) {
  require(n >= 0, "morton_order: the point count is negative");
  require(fegetround() == FE_TONEAREST, "morton_order: the floating-point rounding mode must be round-to-nearest");
  keys.resize(static_cast<std::size_t>(n));
  for (Index i = 0; i < n; ++i)
    keys[i] = {morton_code(xyz[i * stride], xyz[i * stride + 1], xyz[i * stride + 2]), i};
  // descending code, then ascending index: a total order, so the result is that of a stable sort by code
  std::sort(keys.begin(), keys.end(), [](const auto& a, const auto& b) {
    return a.first != b.first ? a.first > b.first : a.second < b.second;
  });
  order.resize(static_cast<std::size_t>(n));
  for (Index i = 0; i < n; ++i) order[i] = keys[i].second;
}

/// The order of n points by descending Morton code, lower index first on ties (allocates its result).
inline std::vector<Index> morton_order(const float* xyz, Index n, Index stride = 3) {
  std::vector<std::pair<std::uint64_t, Index>> keys;
  std::vector<Index> order;
  morton_order(xyz, n, keys, order, stride);
  return order;
}

}  // namespace pprl::kernels
