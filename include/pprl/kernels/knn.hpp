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

/// Reusable per-thread buffer of the selection.
template <class T>
struct KnnScratch {
  std::vector<typename detail::KnnKey<T>::type> keys;
};

/// The K nearest points of soa to the query (qx, qy, qz): writes K local indices (and, if dist is not null,
/// K squared distances) in ascending (distance, index) order. With fewer than K points, follows `short_cloud`.
template <int K, class T, class A>
void knn_query(const SoaXyz<T, A>& soa, T qx, T qy, T qz, Index* out, T* dist, KnnScratch<T>& scratch,
               ShortCloud short_cloud = ShortCloud::error) {
  static_assert(K >= 1, "knn: K must be at least 1");
  using B = xsimd::batch<T, A>;
  using Key = detail::KnnKey<T>;
  constexpr Index L = SoaXyz<T, A>::lanes;
  // Room for K survivors plus a few batches of candidates before each cut.
  constexpr Index capacity = 4 * K + 4 * L;
  const Index n = soa.n;
  require(n > 0, "knn: the cloud has no points");
  require(n >= K || short_cloud == ShortCloud::repeat_nearest, "knn: the cloud has ", n, " points, fewer than k = ",
          K);
  auto& keys = scratch.keys;
  if (keys.size() < static_cast<std::size_t>(capacity)) keys.resize(static_cast<std::size_t>(capacity));
  const T* x = soa.x.data();
  const T* y = soa.y.data();
  const T* z = soa.z.data();
  const B cx(qx), cy(qy), cz(qz);
  T tau = std::numeric_limits<T>::infinity();
  B tau_b(tau);
  Index count = 0;
  bool cut = false;  // before the first cut every real point is a candidate, even at infinite distance
  alignas(64) T lane_d[L];
  for (Index j = 0; j < soa.padded; j += L) {
    const B d = squared_distance(B::load_aligned(x + j) - cx, B::load_aligned(y + j) - cy, B::load_aligned(z + j) - cz);
    std::uint64_t bits = cut ? bitmask(d < tau_b) : bitmask(d <= tau_b);
    if (j + L > n) bits &= (std::uint64_t(1) << (n - j)) - 1;  // drop the padding lanes
    if (bits == 0) continue;
    d.store_aligned(lane_d);
    while (bits) {
      const int l = std::countr_zero(bits);
      bits &= bits - 1;
      keys[count++] = Key::make(lane_d[l], j + l);
    }
    if (count > capacity - L) {  // cut back to the best K and tighten the threshold
      std::nth_element(keys.begin(), keys.begin() + (K - 1), keys.begin() + count);
      count = K;
      cut = true;
      tau = Key::dist(keys[K - 1]);
      tau_b = B(tau);
    }
  }
  const Index kept = std::min<Index>(count, K);
  std::partial_sort(keys.begin(), keys.begin() + kept, keys.begin() + count);
  for (Index s = 0; s < K; ++s) {
    const auto& key = keys[s < kept ? s : (s - kept) % kept];
    out[s] = Key::index(key);
    if (dist) dist[s] = Key::dist(key);
  }
}

/// The K nearest neighbours of each centre, for a whole ragged batch. `centres` holds global indices into the
/// batch (as fps_batch returns them); the result holds, per centre, K global point indices sorted by distance.
/// `dist` (optional) receives the matching squared distances.
template <int K, class T = float, class A = DefaultArch, int Width, class S>
std::vector<Index> knn_batch(CloudBatchView<Width, S> batch, const RaggedIndices& centres,
                             ShortCloud short_cloud = ShortCloud::error, std::vector<T>* dist = nullptr,
                             int num_threads = 0) {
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
