// Farthest point sampling and kNN: the SIMD kernels against their scalar references and against nanoflann
// (KD-tree build + queries, what torch_cluster's CPU knn does), for one cloud and for a ragged batch of 256.
// Counters: us_per_cloud, and items_per_second = points per second.
#include <benchmark/benchmark.h>

#include <vector>

#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/knn.hpp"
#include "pprl/kernels/reference.hpp"

#ifdef PPRL_BENCH_NANOFLANN
#include <nanoflann.hpp>
#endif

using namespace pprl;

namespace {

constexpr int K = 32;

CloudBatch<6> make_batch(Index clouds, Index n, std::uint64_t seed) {
  Rng rng(seed);
  CloudBatch<6> batch;
  std::vector<float> v(static_cast<std::size_t>(n * 6));
  for (Index b = 0; b < clouds; ++b) {
    for (auto& x : v) x = static_cast<float>(rng.uniform());
    batch.push_back({v.data(), n});
  }
  return batch;
}

Index centres_for(Index n, Index arg) { return arg == 0 ? n / 16 : arg; }

void set_counters(benchmark::State& state, Index clouds, Index n) {
  state.SetItemsProcessed(static_cast<std::int64_t>(state.iterations()) * clouds * n);
  state.counters["us_per_cloud"] = benchmark::Counter(static_cast<double>(clouds) * 1e-6,
                                                      benchmark::Counter::kIsIterationInvariantRate |
                                                          benchmark::Counter::kInvert);
}

// Args: N points, centres (0 = N/16), clouds, threads.
void BM_fps_simd(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const int threads = static_cast<int>(state.range(3));
  const auto batch = make_batch(clouds, n, 1);
  kernels::FpsOptions opt;
  opt.count = m;
  for (auto _ : state) {
    auto r = kernels::fps_batch(batch.view(), opt, nullptr, threads);
    benchmark::DoNotOptimize(r.values.data());
  }
  set_counters(state, clouds, n);
}

void BM_fps_reference(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const auto batch = make_batch(clouds, n, 1);
  for (auto _ : state) {
    for (Index b = 0; b < clouds; ++b) {
      auto r = kernels::reference::farthest_point_sample(batch.cloud(b), m);
      benchmark::DoNotOptimize(r.data());
    }
  }
  set_counters(state, clouds, n);
}

kernels::RaggedIndices centres(const CloudBatch<6>& batch, Index m) {
  kernels::FpsOptions opt;
  opt.count = m;
  return kernels::fps_batch(batch.view(), opt);
}

void BM_knn_simd(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const int threads = static_cast<int>(state.range(3));
  const auto batch = make_batch(clouds, n, 2);
  const auto c = centres(batch, m);
  for (auto _ : state) {
    auto r = kernels::knn_batch<K>(batch.view(), c, kernels::ShortCloud::error, nullptr, threads);
    benchmark::DoNotOptimize(r.data());
  }
  set_counters(state, clouds, n);
}

void BM_knn_reference(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const auto batch = make_batch(clouds, n, 2);
  const auto c = centres(batch, m);
  for (auto _ : state) {
    for (Index b = 0; b < clouds; ++b)
      for (Index q = c.offsets[b]; q < c.offsets[b + 1]; ++q) {
        auto r = kernels::reference::knn<K>(batch.cloud(b), c.values[q] - batch.offsets()[b]);
        benchmark::DoNotOptimize(r.data());
      }
  }
  set_counters(state, clouds, n);
}

#ifdef PPRL_BENCH_NANOFLANN
// nanoflann's duck-typed dataset adaptor over a row-major xyz+rgb cloud.
struct CloudAdaptor {
  CloudView<6> cloud;
  std::size_t kdtree_get_point_count() const { return static_cast<std::size_t>(cloud.n); }
  float kdtree_get_pt(std::size_t i, std::size_t d) const { return cloud(static_cast<Index>(i), static_cast<int>(d)); }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};
using Tree = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, CloudAdaptor>, CloudAdaptor, 3,
                                                 std::size_t>;

void BM_knn_nanoflann(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const auto batch = make_batch(clouds, n, 2);
  const auto c = centres(batch, m);
  std::vector<std::size_t> idx(K);
  std::vector<float> dist(K);
  for (auto _ : state) {
    for (Index b = 0; b < clouds; ++b) {
      CloudAdaptor adaptor{batch.cloud(b)};
      Tree tree(3, adaptor, nanoflann::KDTreeSingleIndexAdaptorParams(10));
      for (Index q = c.offsets[b]; q < c.offsets[b + 1]; ++q) {
        const float* p = batch.data() + c.values[q] * 6;
        tree.knnSearch(p, K, idx.data(), dist.data());
        benchmark::DoNotOptimize(idx.data());
      }
    }
  }
  set_counters(state, clouds, n);
}
#endif

void single_args(benchmark::internal::Benchmark* b) {
  for (Index n : {500, 1000, 2000, 8000})
    for (Index m : {0, 64}) b->Args({n, m, 1, 1});
}
void batch_args(benchmark::internal::Benchmark* b) {
  for (Index n : {500, 1000, 2000, 8000})
    for (Index m : {0, 64})
      for (Index t : {1, 2}) b->Args({n, m, 256, t});
}
void batch_args_one_thread(benchmark::internal::Benchmark* b) {
  for (Index n : {500, 1000, 2000, 8000})
    for (Index m : {0, 64}) b->Args({n, m, 256, 1});
}

}  // namespace

BENCHMARK(BM_fps_simd)->Apply(single_args)->ArgNames({"N", "M", "clouds", "threads"})->UseRealTime();
BENCHMARK(BM_fps_reference)->Apply(single_args)->ArgNames({"N", "M", "clouds", "threads"});
BENCHMARK(BM_knn_simd)->Apply(single_args)->ArgNames({"N", "M", "clouds", "threads"})->UseRealTime();
BENCHMARK(BM_knn_reference)->Apply(single_args)->ArgNames({"N", "M", "clouds", "threads"});
#ifdef PPRL_BENCH_NANOFLANN
BENCHMARK(BM_knn_nanoflann)->Apply(single_args)->ArgNames({"N", "M", "clouds", "threads"});
BENCHMARK(BM_knn_nanoflann)->Apply(batch_args_one_thread)->ArgNames({"N", "M", "clouds", "threads"});
#endif
BENCHMARK(BM_fps_simd)->Apply(batch_args)->ArgNames({"N", "M", "clouds", "threads"})->UseRealTime();
BENCHMARK(BM_knn_simd)->Apply(batch_args)->ArgNames({"N", "M", "clouds", "threads"})->UseRealTime();

BENCHMARK_MAIN();
