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
  AlignedVector<float> cand_d;         // AVX-512 path: compressed candidate distances
  AlignedVector<std::int32_t> cand_i;  // and their indices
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
void knn_query_generic(const SoaXyz<T, A>& soa, T qx, T qy, T qz, Index* out, T* dist, KnnScratch<T>& scratch,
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
  B tau_b(tau);
  // Keeps the lanes of d (distances of points j..j+L-1, already in dbuf) that pass the threshold.
  auto keep = [&](const B& d, Index j) {
    std::uint64_t bits = strict ? bitmask(d < tau_b) : bitmask(d <= tau_b);
    if (bits == 0) return;
    if (j + L > n) bits &= (std::uint64_t(1) << (n - j)) - 1;  // drop the padding lanes
    detail::append_lanes<Key>(bits, dbuf + j, j, keys.data(), count);
    if (count > capacity - L) {
      cut();
      tau_b = B(tau);
    }
  };

  const B cx(qx), cy(qy), cz(qz);
  for (Index j = 0; j < n; j += L) {
    const B d = squared_distance(B::load_aligned(x + j) - cx, B::load_aligned(y + j) - cy, B::load_aligned(z + j) - cz);
    d.store_aligned(dbuf + j);
    keep(d, j);
  }
  while (count < std::min<Index>(K, n)) {  // the hint was too tight: widen it over the stored distances
    count = 0;
    tau = tau > T(0) && tau < inf / T(4) ? tau * T(4) : inf;
    strict = tau < inf;
    tau_b = B(tau);
    for (Index j = 0; j < n; j += L) keep(B::load_aligned(dbuf + j), j);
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

#if defined(__AVX512F__)
/// AVX-512 float path of knn_query, branch-free where the generic one branches: each batch of 16 distances is
/// compressed (distance and index) to the lanes that beat the threshold hint, so no branch depends on the data;
/// the survivors (about 2.7 K on random clouds in FPS order, with the hint at 1.5 x the previous query's k-th
/// distance) are ranked by counting, for each key, the keys below it with 8-wide 64-bit compares, and written
/// straight to their sorted slot. Measured on clouds that differ from call to call, this is 3x faster than the
/// generic path, whose data-dependent branches the predictor cannot learn.
template <int K, class A>
void knn_query_avx512(const SoaXyz<float, A>& soa, float qx, float qy, float qz, Index* out, float* dist,
                      KnnScratch<float>& scratch, ShortCloud short_cloud) {
  static_assert(K >= 1, "knn: K must be at least 1");
  using B = xsimd::batch<float, A>;
  static_assert(B::size == 16, "knn_query_avx512 needs 16-lane float batches");
  using Key = detail::KnnKey<float>;
  constexpr float inf = std::numeric_limits<float>::infinity();
  const Index n = soa.n;
  require(n > 0, "knn: the cloud has no points");
  require(n >= K || short_cloud == ShortCloud::repeat_nearest, "knn: the cloud has ", n, " points, fewer than k = ",
          K);
  const auto cap = static_cast<std::size_t>(soa.padded + 32);
  if (scratch.dist.size() < cap) scratch.dist.resize(cap);
  if (scratch.cand_d.size() < cap) scratch.cand_d.resize(cap);
  if (scratch.cand_i.size() < cap) scratch.cand_i.resize(cap);
  if (scratch.keys.size() < cap + 8) scratch.keys.resize(cap + 8);
  float* dbuf = scratch.dist.data();
  float* cd = scratch.cand_d.data();
  std::int32_t* ci = scratch.cand_i.data();
  const float* x = soa.x.data();
  const float* y = soa.y.data();
  const float* z = soa.z.data();
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const B cx(qx), cy(qy), cz(qz);

  float tau = n > K ? scratch.hint : inf;
  Index count = 0;
  // d < tau for a finite threshold (enough once K pass); every real point (padding excluded) for an infinite one.
  auto keep_mask = [&](__m512 d, Index j) -> __mmask16 {
    if (tau < inf) return _mm512_cmp_ps_mask(d, _mm512_set1_ps(tau), _CMP_LT_OQ);
    return j + 16 <= n ? __mmask16(0xFFFF) : static_cast<__mmask16>((1u << (n - j)) - 1);
  };
  auto keep = [&](__m512 d, Index j) {
    const __mmask16 m = keep_mask(d, j);
    // compress in registers and store whole vectors (the buffers have 16 values of slack): the memory form of
    // vcompress is microcoded and slow on AMD cores
    _mm512_storeu_ps(cd + count, _mm512_maskz_compress_ps(m, d));
    _mm512_storeu_si512(ci + count, _mm512_maskz_compress_epi32(
                                        m, _mm512_add_epi32(lane, _mm512_set1_epi32(static_cast<int>(j)))));
    count += _mm_popcnt_u32(m);
  };
  for (Index j = 0; j < n; j += 16) {
    const B d = squared_distance(B::load_aligned(x + j) - cx, B::load_aligned(y + j) - cy, B::load_aligned(z + j) - cz);
    d.store_aligned(dbuf + j);
    keep(d, j);
  }
  while (count < std::min<Index>(K, n)) {  // the hint was too tight: widen it over the stored distances
    count = 0;
    tau = tau > 0.0f && tau < inf / 4.0f ? tau * 4.0f : inf;
    for (Index j = 0; j < n; j += 16) keep(_mm512_load_ps(dbuf + j), j);
  }
  std::uint64_t* keys = scratch.keys.data();
  for (Index c = 0; c < count; ++c) keys[c] = Key::make(cd[c], ci[c]);
  if (count > 4 * K) {  // a loose hint: cut to the best K before ranking
    std::nth_element(keys, keys + (K - 1), keys + count);
    count = K;
  }
  const Index kept = std::min<Index>(count, K);
  const Index padded = (count + 7) / 8 * 8;
  for (Index c = count; c < padded; ++c) keys[c] = ~std::uint64_t(0);
  std::uint64_t sel[K + 1];
  for (Index c = 0; c < count; ++c) {  // rank = number of smaller keys (keys are distinct: the index is in them)
    const __m512i kc = _mm512_set1_epi64(static_cast<long long>(keys[c]));
    unsigned rank = 0;
    for (Index v = 0; v < padded; v += 8)
      rank += _mm_popcnt_u32(_mm512_cmplt_epu64_mask(_mm512_loadu_si512(keys + v), kc));
    sel[rank < static_cast<unsigned>(K) ? rank : K] = keys[c];
  }
  if (kept == K) scratch.hint = 1.5f * Key::dist(sel[K - 1]);
  for (Index s = 0; s < K; ++s) {
    const std::uint64_t key = sel[s % kept];  // repeat_nearest: cycle from the nearest
    out[s] = Key::index(key);
    if (dist) dist[s] = Key::dist(key);
  }
}
#endif

/// The K nearest points of soa to the query: the AVX-512 path for float when compiled for it, else the generic
/// one (both give the reference's indices, distances and order).
template <int K, class T, class A>
void knn_query(const SoaXyz<T, A>& soa, T qx, T qy, T qz, Index* out, T* dist, KnnScratch<T>& scratch,
               ShortCloud short_cloud = ShortCloud::error) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float> && xsimd::batch<float, A>::size == 16) {
    knn_query_avx512<K>(soa, qx, qy, qz, out, dist, scratch, short_cloud);
    return;
  }
#endif
  knn_query_generic<K>(soa, qx, qy, qz, out, dist, scratch, short_cloud);
}

/// Scratch of knn_batch, one slot per thread of the team (a SoA copy of the cloud and the query scratch). Kept
/// by the caller (the encoder keeps one), it grows to the largest cloud and team seen and is then reused.
template <class T = float, class A = DefaultArch>
struct KnnWorkspace {
  struct Slot {
    SoaXyz<T, A> soa;
    KnnScratch<T> scratch;
  };
  std::vector<Slot> slots;
  /// Room for `threads` threads and clouds of up to max_points points (grown here, on the calling thread, to
  /// what either query path asks for).
  template <int K>
  void reserve(int threads, Index max_points) {
    if (slots.size() < static_cast<std::size_t>(threads)) slots.resize(static_cast<std::size_t>(threads));
    const auto padded = static_cast<std::size_t>((max_points + SoaXyz<T, A>::block - 1) / SoaXyz<T, A>::block *
                                                 SoaXyz<T, A>::block);
    const auto generic_keys = static_cast<std::size_t>(4 * K + 4 * SoaXyz<T, A>::lanes);
    const std::size_t cap = padded + 32;  // the AVX-512 path's candidate buffers
    for (auto& s : slots) {
      s.soa.x.reserve(padded);
      s.soa.y.reserve(padded);
      s.soa.z.reserve(padded);
      if (s.scratch.dist.size() < cap) s.scratch.dist.resize(cap);
      if (s.scratch.cand_d.size() < cap) s.scratch.cand_d.resize(cap);
      if (s.scratch.cand_i.size() < cap) s.scratch.cand_i.resize(cap);
      if (s.scratch.keys.size() < std::max(cap + 8, generic_keys)) s.scratch.keys.resize(std::max(cap + 8, generic_keys));
    }
  }
};

/// The K nearest neighbours of each centre, for a whole ragged batch, into `out` (which keeps its capacity),
/// with the caller's scratch. `centres` holds global indices into the batch (as fps_batch returns them); `out`
/// receives, per centre, K global point indices sorted by distance. `dist` (optional) receives the matching
/// squared distances.
template <int K, class T, class A, int Width, class S>
void knn_batch(CloudBatchView<Width, S> batch, const RaggedIndices& centres, std::vector<Index>& out,
               KnnWorkspace<T, A>& ws, ShortCloud short_cloud = ShortCloud::error,
               std::type_identity_t<std::vector<T>>* dist = nullptr, int num_threads = 0) {
  validate_structure(batch);
  require(centres.size() == batch.size(), "knn_batch: ", centres.size(), " centre lists for ", batch.size(),
          " clouds");
  Index max_points = 0;
  for (Index b = 0; b < batch.size(); ++b) {
    const Index n = batch.cloud_size(b);
    max_points = std::max(max_points, n);
    require(n >= K || short_cloud == ShortCloud::repeat_nearest, "knn_batch: cloud ", b, " has ", n,
            " points, fewer than k = ", K);
    for (Index c = centres.offsets[b]; c < centres.offsets[b + 1]; ++c) {
      const Index g = centres.values[c];
      require(g >= batch.offsets[b] && g < batch.offsets[b + 1], "knn_batch: centre ", c - centres.offsets[b],
              " of cloud ", b, " (global index ", g, ") is not a point of that cloud");
    }
  }
  out.resize(static_cast<std::size_t>(centres.values.size() * K));
  if (dist) dist->resize(out.size());
  ws.template reserve<K>(parallel_team(batch.size(), num_threads), max_points);
  parallel_for(batch.size(), num_threads, [&](Index b) {
    auto& slot = ws.slots[static_cast<std::size_t>(thread_index())];
    slot.soa.assign(batch.cloud(b));
    const Index base = batch.offsets[b];
    for (Index c = centres.offsets[b]; c < centres.offsets[b + 1]; ++c) {
      const Index local = centres.values[c] - base;
      Index* o = out.data() + c * K;
      knn_query<K>(slot.soa, slot.soa.x[local], slot.soa.y[local], slot.soa.z[local], o,
                   dist ? dist->data() + c * K : nullptr, slot.scratch, short_cloud);
      for (Index s = 0; s < K; ++s) o[s] += base;
    }
  });
}

/// The K nearest neighbours of each centre (as above), returning fresh indices; the scratch is the calling
/// thread's.
template <int K, class T = float, class A = DefaultArch, int Width, class S>
std::vector<Index> knn_batch(CloudBatchView<Width, S> batch, const RaggedIndices& centres,
                             ShortCloud short_cloud = ShortCloud::error,
                             std::type_identity_t<std::vector<T>>* dist = nullptr, int num_threads = 0) {
  thread_local KnnWorkspace<T, A> ws;
  std::vector<Index> out;
  knn_batch<K>(batch, centres, out, ws, short_cloud, dist, num_threads);
  return out;
}

}  // namespace pprl::kernels
