#pragma once
// Farthest point sampling (the patch centres of PointPatchRL, Gyenes et al., CoRL 2024, sec. 3.1).
// Squared Euclidean distance, a running minimum distance to the chosen set, and the argmax of that minimum as
// the next centre, the lowest index winning ties (as torch_cluster's fps). The SIMD loop fuses the min-update
// and the argmax in one pass over a structure-of-arrays copy of the xyz.
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "pprl/core/parallel.hpp"
#include "pprl/core/random.hpp"
#include "pprl/kernels/simd.hpp"

namespace pprl::kernels {

/// Number of centres for a cloud of n points at a sampling ratio: ceil(float32(n) * float32(ratio)), as the
/// reference (torch_cluster) computes it; 800 points at 1/16 give 50.
inline Index fps_count_for_ratio(Index n, double ratio) {
  require(ratio > 0.0 && ratio <= 1.0, "fps: ratio must be in (0, 1], got ", ratio);
  const float c = std::ceil(static_cast<float>(n) * static_cast<float>(ratio));
  return std::max<Index>(1, std::min<Index>(n, static_cast<Index>(c)));
}

/// Farthest point sampling of m centres from n points in SoA layout (padded with +inf to soa.padded).
/// `start` is the first centre; `out` receives m local indices; `min_dist` is scratch of soa.padded values.
template <class T, class A>
void fps_soa(const SoaXyz<T, A>& soa, Index m, Index start, Index* out, T* min_dist) {
  using B = xsimd::batch<T, A>;
  constexpr Index L = SoaXyz<T, A>::lanes;
  const Index n = soa.n;
  require(n > 0, "fps: the cloud has no points");
  require(m >= 1 && m <= n, "fps: cannot pick ", m, " centres from ", n, " points");
  require(start >= 0 && start < n, "fps: start index ", start, " outside [0, ", n, ")");
  require(n < (Index(1) << std::numeric_limits<T>::digits), "fps: cloud too large for exact lane indices");
  const T* x = soa.x.data();
  const T* y = soa.y.data();
  const T* z = soa.z.data();
  for (Index i = 0; i < n; ++i) min_dist[i] = std::numeric_limits<T>::infinity();
  for (Index i = n; i < soa.padded; ++i) min_dist[i] = T(-1);  // padding never wins the argmax

  alignas(64) T lane_iota[L];
  for (Index l = 0; l < L; ++l) lane_iota[l] = static_cast<T>(l);
  const B iota = B::load_aligned(lane_iota);

  Index current = start;
  out[0] = current;
  for (Index s = 1; s < m; ++s) {
    const B cx(x[current]), cy(y[current]), cz(z[current]);
    // Four independent accumulators hide the compare+select latency: accumulator a sees batches j + a*L of each
    // block j and keeps, per lane, the best value and the block start j where it was seen (strict >: the
    // earliest on ties). A lane's point index is then j + a*L + lane.
    B best[4] = {B(T(-2)), B(T(-2)), B(T(-2)), B(T(-2))};
    B best_block[4] = {B(T(0)), B(T(0)), B(T(0)), B(T(0))};
    for (Index j = 0; j < soa.padded; j += 4 * L) {
      const B block(static_cast<T>(j));
      for (int a = 0; a < 4; ++a) {
        const Index o = j + a * L;
        const B d = squared_distance(B::load_aligned(x + o) - cx, B::load_aligned(y + o) - cy,
                                     B::load_aligned(z + o) - cz);
        const B md = xsimd::min(B::load_aligned(min_dist + o), d);
        md.store_aligned(min_dist + o);
        const auto gt = md > best[a];
        best[a] = xsimd::select(gt, md, best[a]);
        best_block[a] = xsimd::select(gt, block, best_block[a]);
      }
    }
    // Merge the accumulators lane-wise (larger value, then lower index), then the lanes.
    B fi[4];
    for (int a = 0; a < 4; ++a) fi[a] = best_block[a] + (iota + B(static_cast<T>(a * L)));
    for (int a = 1; a < 4; ++a) {
      const auto take = (best[a] > best[0]) || ((best[a] == best[0]) && (fi[a] < fi[0]));
      best[0] = xsimd::select(take, best[a], best[0]);
      fi[0] = xsimd::select(take, fi[a], fi[0]);
    }
    alignas(64) T bv[L];
    alignas(64) T bi[L];
    best[0].store_aligned(bv);
    fi[0].store_aligned(bi);
    Index arg = static_cast<Index>(bi[0]);
    T val = bv[0];
    for (Index l = 1; l < L; ++l) {
      const auto il = static_cast<Index>(bi[l]);
      if (bv[l] > val || (bv[l] == val && il < arg)) {
        val = bv[l];
        arg = il;
      }
    }
    current = arg;
    out[s] = current;
  }
}

/// Farthest point sampling of one cloud (any width; only xyz is read). Returns m local indices.
template <class T = float, class A = DefaultArch, int Width, class S>
std::vector<Index> farthest_point_sample(CloudView<Width, S> cloud, Index m, Index start = 0) {
  SoaXyz<T, A> soa;
  soa.assign(cloud);
  AlignedVector<T> scratch(static_cast<std::size_t>(soa.padded));
  std::vector<Index> out(static_cast<std::size_t>(m));
  fps_soa(soa, m, start, out.data(), scratch.data());
  return out;
}

/// How many centres each cloud of a batch gets, and where the first one is.
struct FpsOptions {
  double ratio = 1.0 / 16.0;  ///< used when count == 0: ceil(N * ratio) centres
  Index count = 0;            ///< a fixed number of centres per cloud (0: use ratio)
  bool random_start = false;  ///< draw the first centre uniformly (from the Rng given to fps_batch)
  Index start_index = 0;      ///< the first centre when random_start is false
};

/// Indices grouped per cloud: values[offsets[b] .. offsets[b+1]) belong to cloud b.
struct RaggedIndices {
  std::vector<Index> offsets{0};
  std::vector<Index> values;
  Index size() const { return static_cast<Index>(offsets.size()) - 1; }
  Index count(Index b) const { return offsets[b + 1] - offsets[b]; }
};

/// Scratch of fps_batch, one slot per thread of the team (a SoA copy of the cloud and the running minimum
/// distances), plus the start indices. Kept by the caller (the encoder keeps one), it grows to the largest
/// cloud and team seen and is then reused: repeated calls with an output that kept its capacity do not allocate.
template <class T = float, class A = DefaultArch>
struct FpsWorkspace {
  struct Slot {
    SoaXyz<T, A> soa;
    AlignedVector<T> min_dist;
  };
  std::vector<Slot> slots;
  std::vector<Index> starts;
  /// Room for `threads` threads and clouds of up to max_points points (grown here, on the calling thread).
  void reserve(int threads, Index max_points) {
    if (slots.size() < static_cast<std::size_t>(threads)) slots.resize(static_cast<std::size_t>(threads));
    const auto padded = static_cast<std::size_t>((max_points + SoaXyz<T, A>::block - 1) / SoaXyz<T, A>::block *
                                                 SoaXyz<T, A>::block);
    for (auto& s : slots) {
      s.soa.x.reserve(padded);
      s.soa.y.reserve(padded);
      s.soa.z.reserve(padded);
      if (s.min_dist.size() < padded) s.min_dist.resize(padded);
    }
  }
};

/// Farthest point sampling over a ragged batch into `r` (whose vectors keep their capacity), clouds spread over
/// threads, with the caller's scratch. The indices are global (into the batch's flat point buffer), as
/// torch_cluster returns them. With random_start the starts are drawn from rng in cloud order before the
/// parallel loop, so results do not depend on the thread count.
template <class T, class A, int Width, class S>
void fps_batch(CloudBatchView<Width, S> batch, const FpsOptions& opt, Rng* rng, RaggedIndices& r,
               FpsWorkspace<T, A>& ws, int num_threads = 0) {
  validate_structure(batch);
  require(!opt.random_start || rng != nullptr, "fps_batch: random_start needs an Rng");
  require(opt.count >= 0, "fps_batch: count must be >= 0, got ", opt.count);
  const Index B_ = batch.size();
  r.offsets.resize(static_cast<std::size_t>(B_ + 1));
  ws.starts.resize(static_cast<std::size_t>(B_));
  r.offsets[0] = 0;
  Index max_points = 0;
  for (Index b = 0; b < B_; ++b) {
    const Index n = batch.cloud_size(b);
    max_points = std::max(max_points, n);
    const Index m = opt.count > 0 ? opt.count : fps_count_for_ratio(n, opt.ratio);
    require(m <= n, "fps_batch: cloud ", b, " has ", n, " points, fewer than the ", m, " centres asked for");
    r.offsets[b + 1] = r.offsets[b] + m;
    if (opt.random_start) {
      ws.starts[b] = static_cast<Index>(rng->below(static_cast<std::uint64_t>(n)));
    } else {
      require(opt.start_index < n, "fps_batch: start index ", opt.start_index, " outside cloud ", b, " of ", n,
              " points");
      ws.starts[b] = opt.start_index;
    }
  }
  r.values.resize(static_cast<std::size_t>(r.offsets.back()));
  ws.reserve(parallel_team(B_, num_threads), max_points);
  parallel_for(B_, num_threads, [&](Index b) {
    auto& slot = ws.slots[static_cast<std::size_t>(thread_index())];
    slot.soa.assign(batch.cloud(b));
    Index* out = r.values.data() + r.offsets[b];
    fps_soa(slot.soa, r.count(b), ws.starts[b], out, slot.min_dist.data());
    for (Index s = 0; s < r.count(b); ++s) out[s] += batch.offsets[b];
  });
}

/// Farthest point sampling over a ragged batch (as above), returning fresh indices; the scratch is the calling
/// thread's.
template <class T = float, class A = DefaultArch, int Width, class S>
RaggedIndices fps_batch(CloudBatchView<Width, S> batch, const FpsOptions& opt, Rng* rng = nullptr,
                        int num_threads = 0) {
  thread_local FpsWorkspace<T, A> ws;
  RaggedIndices r;
  fps_batch(batch, opt, rng, r, ws, num_threads);
  return r;
}

}  // namespace pprl::kernels
