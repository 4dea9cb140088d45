// Farthest point sampling and kNN: the SIMD kernels against their scalar references and against nanoflann
// (KD-tree build + queries, what torch_cluster's CPU knn does), for one cloud and for a ragged batch of 256.
// Counters: us_per_cloud, and items_per_second = points per second.
// "One cloud" runs cycle through a pool of 64 different clouds, one per iteration: timing the same cloud over
// and over lets the branch predictor learn its exact data pattern and flatters branchy code by up to 4x.
#include <benchmark/benchmark.h>

#include <vector>

#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/knn.hpp"
#include "pprl/kernels/reference.hpp"
#include "cpu_info.hpp"  // the CPU model and ISA extensions in the run's context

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

constexpr Index kPool = 64;

// The batch a run works on: `clouds` clouds, or (clouds == 1) a pool of kPool clouds of which each iteration
// takes the next one.
struct Work {
  CloudBatch<6> batch;
  Index clouds;
  explicit Work(Index clouds_, Index n, std::uint64_t seed)
      : batch(make_batch(clouds_ == 1 ? kPool : clouds_, n, seed)), clouds(clouds_) {}
  std::vector<Index> single_offsets = {0, 0};
  // The view for iteration it: the whole batch, or cloud it % kPool alone.
  CloudBatchView<6> view(std::int64_t it) {
    if (clouds != 1) return batch.view();
    const Index b = it % kPool;
    single_offsets[1] = batch.cloud_size(b);
    return {batch.data() + batch.offsets()[b] * 6, std::span<const Index>(single_offsets)};
  }
};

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
  Work work(clouds, n, 1);
  kernels::FpsOptions opt;
  opt.count = m;
  std::int64_t it = 0;
  for (auto _ : state) {
    auto r = kernels::fps_batch(work.view(it++), opt, nullptr, threads);
    benchmark::DoNotOptimize(r.values.data());
  }
  set_counters(state, clouds, n);
}

void BM_fps_reference(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  Work work(clouds, n, 1);
  std::int64_t it = 0;
  for (auto _ : state) {
    const auto v = work.view(it++);
    for (Index b = 0; b < v.size(); ++b) {
      auto r = kernels::reference::farthest_point_sample(v.cloud(b), m);
      benchmark::DoNotOptimize(r.data());
    }
  }
  set_counters(state, clouds, n);
}

kernels::RaggedIndices centres(CloudBatchView<6> batch, Index m) {
  kernels::FpsOptions opt;
  opt.count = m;
  return kernels::fps_batch(batch, opt);
}

// Centres of every view a run will use (the pool's clouds, or the batch).
std::vector<kernels::RaggedIndices> all_centres(Work& work, Index m) {
  std::vector<kernels::RaggedIndices> out;
  for (Index i = 0; i < (work.clouds == 1 ? kPool : 1); ++i) out.push_back(centres(work.view(i), m));
  return out;
}

void BM_knn_simd(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  const int threads = static_cast<int>(state.range(3));
  Work work(clouds, n, 2);
  const auto cs = all_centres(work, m);
  std::int64_t it = 0;
  for (auto _ : state) {
    const auto i = it++;
    auto r = kernels::knn_batch<K>(work.view(i), cs[i % cs.size()], kernels::ShortCloud::error, nullptr, threads);
    benchmark::DoNotOptimize(r.data());
  }
  set_counters(state, clouds, n);
}

void BM_knn_reference(benchmark::State& state) {
  const Index n = state.range(0), m = centres_for(n, state.range(1)), clouds = state.range(2);
  Work work(clouds, n, 2);
  const auto cs = all_centres(work, m);
  std::int64_t it = 0;
  for (auto _ : state) {
    const auto i = it++;
    const auto v = work.view(i);
    const auto& c = cs[i % cs.size()];
    for (Index b = 0; b < v.size(); ++b)
      for (Index q = c.offsets[b]; q < c.offsets[b + 1]; ++q) {
        auto r = kernels::reference::knn<K>(v.cloud(b), c.values[q] - v.offsets[b]);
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
  Work work(clouds, n, 2);
  const auto cs = all_centres(work, m);
  std::vector<std::size_t> idx(K);
  std::vector<float> dist(K);
  std::int64_t it = 0;
  for (auto _ : state) {
    const auto i = it++;
    const auto v = work.view(i);
    const auto& c = cs[i % cs.size()];
    for (Index b = 0; b < v.size(); ++b) {
      CloudAdaptor adaptor{v.cloud(b)};
      Tree tree(3, adaptor, nanoflann::KDTreeSingleIndexAdaptorParams(10));
      for (Index q = c.offsets[b]; q < c.offsets[b + 1]; ++q) {
        const float* p = v.data + c.values[q] * 6;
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
