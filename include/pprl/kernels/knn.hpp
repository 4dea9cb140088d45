#pragma once
// k nearest neighbours of query points (the patch centres) in a cloud: brute-force SIMD distances and a
// threshold-filtered top-k selection. Neighbours come out sorted by squared distance, ties by lower index, the
// query point itself included when it belongs to the cloud (PointPatchRL groups, sec. 3.1 of the paper).
//
// Selection: candidates are (distance, index) keys; a float distance is non-negative, so its bit pattern orders
// like the value and the key packs into one uint64 (distance bits high, index low) whose integer order is exactly
// "by distance, then by index". A SIMD compare against the current k-th best distance drops almost every point;
// the few that pass are appended to a small buffer, which is cut back to the best K (nth_element) when it fills.
// Points are visited in index order, so a later point tying the k-th distance can never displace it.
#include <algorithm>
#include <bit>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "pprl/core/parallel.hpp"
#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/simd.hpp"

namespace pprl::kernels {

/// What to do with a cloud of fewer than K points.
enum class ShortCloud {
  error,           ///< throw pprl::InvalidArgument (the default, as the reference asserts)
  repeat_nearest,  ///< list all n points by distance, then repeat that list from the nearest until K are filled
};

namespace detail {
/// Sortable (distance, index) key. float: packed uint64; double: a lexicographic pair.
template <class T>
struct KnnKey;
template <>
struct KnnKey<float> {
  using type = std::uint64_t;
  static type make(float d, Index i) {
    return (static_cast<std::uint64_t>(std::bit_cast<std::uint32_t>(d)) << 32) | static_cast<std::uint32_t>(i);
  }
  static float dist(type k) { return std::bit_cast<float>(static_cast<std::uint32_t>(k >> 32)); }
  static Index index(type k) { return static_cast<Index>(k & 0xFFFFFFFFu); }
};
struct DoubleKey {
  double d;
  Index i;
  friend bool operator<(const DoubleKey& a, const DoubleKey& b) { return a.d < b.d || (a.d == b.d && a.i < b.i); }
};
template <>
struct KnnKey<double> {
  using type = DoubleKey;
  static type make(double d, Index i) { return {d, i}; }
  static double dist(type k) { return k.d; }
  static Index index(type k) { return k.i; }
};
}  // namespace detail

/// Reusable per-thread state of the selection: the candidate keys, the distances of the current query, and a
/// threshold hint carried from one query to the next (queries of one cloud have similar k-th distances). The
/// hint only decides how much work the filter does, never the result.
template <class T>
struct KnnScratch {
  std::vector<typename detail::KnnKey<T>::type> keys;
  AlignedVector<T> dist;
  T hint = std::numeric_limits<T>::infinity();
};

namespace detail {
// Appends the keys of lanes set in `bits` (lane distances in d, first index j).
template <class Key, class T>
inline void append_lanes(std::uint64_t bits, const T* d, Index j, typename Key::type* keys, Index& count) {
  while (bits) {
    const int l = std::countr_zero(bits);
    bits &= bits - 1;
    keys[count++] = Key::make(d[l], j + l);
  }
}
}  // namespace detail

/// The K nearest points of soa to the query (qx, qy, qz): writes K local indices (and, if dist is not null,
/// K squared distances) in ascending (distance, index) order. With fewer than K points, follows `short_cloud`.
///
/// One fused pass computes and stores the distances and keeps the points closer than the threshold hint; if
/// fewer than K pass, the stored distances are filtered again with a four times larger threshold, up to
/// infinity. Whenever the candidate buffer fills, it is cut back to the best K and the threshold tightened.
template <int K, class T, class A>
void knn_query(const SoaXyz<T, A>& soa, T qx, T qy, T qz, Index* out, T* dist, KnnScratch<T>& scratch,
               ShortCloud short_cloud = ShortCloud::error) {
  static_assert(K >= 1, "knn: K must be at least 1");
  using B = xsimd::batch<T, A>;
  using Key = detail::KnnKey<T>;
  constexpr Index L = SoaXyz<T, A>::lanes;
  constexpr Index capacity = 4 * K + 4 * L;  // K survivors plus a few batches of candidates before each cut
  constexpr T inf = std::numeric_limits<T>::infinity();
  const Index n = soa.n;
  require(n > 0, "knn: the cloud has no points");
  require(n >= K || short_cloud == ShortCloud::repeat_nearest, "knn: the cloud has ", n, " points, fewer than k = ",
          K);
  auto& keys = scratch.keys;
  if (keys.size() < static_cast<std::size_t>(capacity)) keys.resize(static_cast<std::size_t>(capacity));
  if (scratch.dist.size() < static_cast<std::size_t>(soa.padded)) scratch.dist.resize(static_cast<std::size_t>(soa.padded));
  T* dbuf = scratch.dist.data();
  const T* x = soa.x.data();
  const T* y = soa.y.data();
  const T* z = soa.z.data();

  Index count = 0;
  T tau = n > K ? scratch.hint : inf;
  // A finite threshold keeps d < tau: enough when at least K pass (then the K-th best is below tau). With an
  // infinite one every real point is a candidate, even at infinite distance.
  bool strict = tau < inf;
  auto cut = [&]() {
    std::nth_element(keys.begin(), keys.begin() + (K - 1), keys.begin() + count);
    count = K;
    tau = Key::dist(keys[K - 1]);  // later points tying it have larger indices: strict from now on
    strict = true;
  };
  auto last_mask = [&](Index j) -> std::uint64_t {
    return j + L > n ? (std::uint64_t(1) << (n - j)) - 1 : ~std::uint64_t(0);
  };

  const B cx(qx), cy(qy), cz(qz);
  B tau_b(tau);
  for (Index j = 0; j < n; j += L) {
    const B d = squared_distance(B::load_aligned(x + j) - cx, B::load_aligned(y + j) - cy, B::load_aligned(z + j) - cz);
    d.store_aligned(dbuf + j);
    std::uint64_t bits = strict ? bitmask(d < tau_b) : bitmask(d <= tau_b);
    if (bits == 0) continue;
    bits &= last_mask(j);
    detail::append_lanes<Key>(bits, dbuf + j, j, keys.data(), count);
    if (count > capacity - L) {
      cut();
      tau_b = B(tau);
    }
  }
  while (count < std::min<Index>(K, n)) {  // the hint was too tight: widen it over the stored distances
    count = 0;
    tau = tau > T(0) && tau < inf / T(4) ? tau * T(4) : inf;
    strict = tau < inf;
    tau_b = B(tau);
    for (Index j = 0; j < n; j += L) {
      const B d = B::load_aligned(dbuf + j);
      std::uint64_t bits = strict ? bitmask(d < tau_b) : bitmask(d <= tau_b);
      if (bits == 0) continue;
      bits &= last_mask(j);
      detail::append_lanes<Key>(bits, dbuf + j, j, keys.data(), count);
      if (count > capacity - L) {
        cut();
        tau_b = B(tau);
      }
    }
  }
  const Index kept = std::min<Index>(count, K);
  if (count > kept) std::nth_element(keys.begin(), keys.begin() + (kept - 1), keys.begin() + count);
  std::sort(keys.begin(), keys.begin() + kept);
  if (kept == K) scratch.hint = T(2) * Key::dist(keys[K - 1]);
  for (Index s = 0; s < K; ++s) {
    const auto& key = keys[s % kept];  // repeat_nearest: cycle from the nearest
    out[s] = Key::index(key);
    if (dist) dist[s] = Key::dist(key);
  }
}

/// The K nearest neighbours of each centre, for a whole ragged batch. `centres` holds global indices into the
/// batch (as fps_batch returns them); the result holds, per centre, K global point indices sorted by distance.
/// `dist` (optional) receives the matching squared distances.
template <int K, class T = float, class A = DefaultArch, int Width, class S>
std::vector<Index> knn_batch(CloudBatchView<Width, S> batch, const RaggedIndices& centres,
                             ShortCloud short_cloud = ShortCloud::error,
                             std::type_identity_t<std::vector<T>>* dist = nullptr, int num_threads = 0) {
  validate_structure(batch);
  require(centres.size() == batch.size(), "knn_batch: ", centres.size(), " centre lists for ", batch.size(),
          " clouds");
  for (Index b = 0; b < batch.size(); ++b) {
    const Index n = batch.cloud_size(b);
    require(n >= K || short_cloud == ShortCloud::repeat_nearest, "knn_batch: cloud ", b, " has ", n,
            " points, fewer than k = ", K);
    for (Index c = centres.offsets[b]; c < centres.offsets[b + 1]; ++c) {
      const Index g = centres.values[c];
      require(g >= batch.offsets[b] && g < batch.offsets[b + 1], "knn_batch: centre ", c - centres.offsets[b],
              " of cloud ", b, " (global index ", g, ") is not a point of that cloud");
    }
  }
  std::vector<Index> out(static_cast<std::size_t>(centres.values.size() * K));
  if (dist) dist->resize(out.size());
  parallel_for(batch.size(), num_threads, [&](Index b) {
    thread_local SoaXyz<T, A> soa;
    thread_local KnnScratch<T> scratch;
    soa.assign(batch.cloud(b));
    const Index base = batch.offsets[b];
    for (Index c = centres.offsets[b]; c < centres.offsets[b + 1]; ++c) {
      const Index local = centres.values[c] - base;
      Index* o = out.data() + c * K;
      knn_query<K>(soa, soa.x[local], soa.y[local], soa.z[local], o, dist ? dist->data() + c * K : nullptr, scratch,
                   short_cloud);
      for (Index s = 0; s < K; ++s) o[s] += base;
    }
  });
  return out;
}

}  // namespace pprl::kernels
