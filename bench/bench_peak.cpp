// What one core can do at best, the yardstick for the "% of peak" figures of the other benchmarks:
//   fp32 FMA peak: 24 independent chains of vector FMAs (enough to hide the FMA latency on every current core),
//     512-bit where the binary is compiled for AVX-512, 256-bit (AVX2) as well; 2 FLOP per lane per FMA.
//   bf16 dot-product peak: _mm512_dpbf16_ps (AVX512-BF16), 24 chains; each instruction does 32 bf16 products
//     summed pairwise into 16 fp32 lanes, counted as 64 FLOP. Reported as not available where the binary is not
//     compiled for AVX512-BF16 or the CPU lacks it.
//   memory bandwidth: the sum of a 256 MiB float array (read) and memcpy of a 256 MiB array (read + write, both
//     counted; the write-allocate traffic of a cached store is not), far beyond any last-level cache.
// Counters (rates): GFLOP per second, GB (10^9 bytes) per second. Run one thread: ./bench_peak (the CPU model and ISA are in the header).
#include <benchmark/benchmark.h>

#include <cstring>
#include <vector>

#include <xsimd/xsimd.hpp>

#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

#include "cpu_info.hpp"

namespace {

constexpr int kChains = 24;       // independent accumulators: 24 + the 2 operands of the 32 vector registers
constexpr long kInner = 1 << 14;  // FMA rounds per benchmark iteration

#if defined(__AVX512F__)
void BM_fp32_fma_peak_avx512(benchmark::State& state) {
  __m512 acc[kChains];
  for (int i = 0; i < kChains; ++i) acc[i] = _mm512_set1_ps(1.0f + 1e-3f * static_cast<float>(i));
  const __m512 a = _mm512_set1_ps(0.999999f), b = _mm512_set1_ps(1e-7f);
  for (auto _ : state) {
    for (long r = 0; r < kInner; ++r) {
#pragma GCC unroll 24
      for (int i = 0; i < kChains; ++i) acc[i] = _mm512_fmadd_ps(acc[i], a, b);
    }
    benchmark::ClobberMemory();
  }
  __m512 s = acc[0];
  for (int i = 1; i < kChains; ++i) s = _mm512_add_ps(s, acc[i]);
  float out = _mm512_reduce_add_ps(s);
  benchmark::DoNotOptimize(out);
  const double flops = 2.0 * 16 * kChains * static_cast<double>(kInner);
  state.counters["GFLOP"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_fp32_fma_peak_avx512);
#endif

#if defined(__AVX2__) && defined(__FMA__)
void BM_fp32_fma_peak_avx2(benchmark::State& state) {
  // 16 ymm registers without AVX-512: 14 chains plus the two operands (still 3.5x an FMA latency of 4)
  constexpr int chains =
#if defined(__AVX512F__)
      kChains;  // AVX-512 gives 32 vector registers to 256-bit code too
#else
      14;
#endif
  __m256 acc[chains];
  for (int i = 0; i < chains; ++i) acc[i] = _mm256_set1_ps(1.0f + 1e-3f * static_cast<float>(i));
  const __m256 a = _mm256_set1_ps(0.999999f), b = _mm256_set1_ps(1e-7f);
  for (auto _ : state) {
    for (long r = 0; r < kInner; ++r) {
#pragma GCC unroll 24
      for (int i = 0; i < chains; ++i) acc[i] = _mm256_fmadd_ps(acc[i], a, b);
    }
    benchmark::ClobberMemory();
  }
  __m256 s = acc[0];
  for (int i = 1; i < chains; ++i) s = _mm256_add_ps(s, acc[i]);
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, s);
  benchmark::DoNotOptimize(lanes);
  const double flops = 2.0 * 8 * chains * static_cast<double>(kInner);
  state.counters["GFLOP"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_fp32_fma_peak_avx2);
#endif

void BM_bf16_dot_peak_avx512(benchmark::State& state) {
#if defined(__AVX512BF16__)
  if (!__builtin_cpu_supports("avx512bf16")) {
    state.SkipWithError("not available: this CPU has no AVX512-BF16");
    for (auto _ : state) {
    }
    return;
  }
  __m512 acc[kChains];
  for (int i = 0; i < kChains; ++i) acc[i] = _mm512_set1_ps(1e-3f * static_cast<float>(i));
  // bf16 pairs: 1.0 and a small value (the sums stay finite over any run length)
  const __m512bh a = (__m512bh)_mm512_set1_epi32(0x3F803A83);
  const __m512bh b = (__m512bh)_mm512_set1_epi32(0x33D633D6);
  for (auto _ : state) {
    for (long r = 0; r < kInner; ++r) {
#pragma GCC unroll 24
      for (int i = 0; i < kChains; ++i) acc[i] = _mm512_dpbf16_ps(acc[i], a, b);
    }
    benchmark::ClobberMemory();
  }
  __m512 s = acc[0];
  for (int i = 1; i < kChains; ++i) s = _mm512_add_ps(s, acc[i]);
  float out = _mm512_reduce_add_ps(s);
  benchmark::DoNotOptimize(out);
  const double flops = 4.0 * 16 * kChains * static_cast<double>(kInner);  // 32 products + 32 sums per instruction
  state.counters["GFLOP"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
#else
  state.SkipWithError("not available: compiled without AVX512-BF16 (-march without avx512bf16)");
  for (auto _ : state) {
  }
#endif
}
BENCHMARK(BM_bf16_dot_peak_avx512);

constexpr std::size_t kBandwidthBytes = std::size_t(256) << 20;  // per array

void BM_memory_read_sum(benchmark::State& state) {
  using B = xsimd::batch<float>;
  const std::size_t n = kBandwidthBytes / sizeof(float);
  std::vector<float, xsimd::aligned_allocator<float, 64>> data(n, 1.0f);
  for (auto _ : state) {
    B acc[8] = {B(0.0f), B(0.0f), B(0.0f), B(0.0f), B(0.0f), B(0.0f), B(0.0f), B(0.0f)};
    for (std::size_t i = 0; i + 8 * B::size <= n; i += 8 * B::size)
      for (std::size_t a = 0; a < 8; ++a) acc[a] += B::load_aligned(data.data() + i + a * B::size);
    for (int a = 1; a < 8; ++a) acc[0] += acc[a];
    float s = xsimd::hadd(acc[0]);
    benchmark::DoNotOptimize(s);
  }
  const double bytes = static_cast<double>(n * sizeof(float));
  state.counters["GB"] = benchmark::Counter(bytes * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_memory_read_sum)->Unit(benchmark::kMillisecond);

void BM_memory_copy(benchmark::State& state) {
  std::vector<char> src(kBandwidthBytes, 1), dst(kBandwidthBytes, 0);
  for (auto _ : state) {
    std::memcpy(dst.data(), src.data(), kBandwidthBytes);
    benchmark::DoNotOptimize(dst.data());
    benchmark::ClobberMemory();
  }
  const double bytes = 2.0 * static_cast<double>(kBandwidthBytes);  // read + write
  state.counters["GB"] = benchmark::Counter(bytes * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_memory_copy)->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
