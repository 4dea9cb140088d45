// The blocked GEMM (AVX-512 micro-kernel for float, Eigen otherwise) against a plain triple loop, over edge
// shapes (partial micro-tiles, partial cache blocks), all operand layouts, and overwrite/accumulate.
#include <doctest/doctest.h>

#include "pprl/core/parallel.hpp"
#include "pprl/core/random.hpp"
#include "pprl/nn/gemm.hpp"

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

#include <array>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

using namespace pprl;
using namespace pprl::nn;

TEST_CASE_TEMPLATE("gemm matches the triple loop on edge shapes and every layout", T, float, double) {
  Rng rng(1);
  const Eigen::Index Ms[] = {1, 13, 14, 15, 170, 337};
  const Eigen::Index Ns[] = {1, 31, 32, 33, 97};
  const Eigen::Index Ks[] = {1, 255, 256, 257, 600};
  for (Eigen::Index M : Ms)
    for (Eigen::Index N : Ns)
      for (Eigen::Index K : Ks) {
        if (M * N * K > 6000000) continue;
        Mat<T> a(M, K), at(K, M), b(K, N), bt(N, K);
        for (Eigen::Index i = 0; i < a.size(); ++i) a.data()[i] = static_cast<T>(rng.normal());
        for (Eigen::Index i = 0; i < b.size(); ++i) b.data()[i] = static_cast<T>(rng.normal());
        at = a.transpose();
        bt = b.transpose();
        Mat<T> ref(M, N);
        for (Eigen::Index i = 0; i < ref.size(); ++i) ref.data()[i] = static_cast<T>(rng.normal());
        Mat<T> start = ref;
        gemm_reference<T>(M, N, K, {a.data(), K, 1}, {b.data(), N, 1}, ref.data(), N, true);
        const double tol = (std::is_same_v<T, float> ? 2e-6 : 1e-13) * std::sqrt(static_cast<double>(K)) * 4;
        CAPTURE(M);
        CAPTURE(N);
        CAPTURE(K);
        for (int layout = 0; layout < 4; ++layout) {
          CAPTURE(layout);
          Mat<T> c = start;
          const Operand<T> A = layout & 1 ? Operand<T>{at.data(), 1, M} : Operand<T>{a.data(), K, 1};
          const Operand<T> B = layout & 2 ? Operand<T>{bt.data(), 1, K} : Operand<T>{b.data(), N, 1};
          gemm<T>(M, N, K, A, B, c.data(), N, true);
          REQUIRE((c - ref).cwiseAbs().maxCoeff() <= tol * (1 + ref.cwiseAbs().maxCoeff()));
          Mat<T> c2 = Mat<T>::Constant(M, N, T(7));
          gemm<T>(M, N, K, A, B, c2.data(), N, false);  // overwrite: the 7s must be gone
          REQUIRE((c2 - (ref - start)).cwiseAbs().maxCoeff() <= tol * (1 + ref.cwiseAbs().maxCoeff()));
        }
      }
}

TEST_CASE("matmul helpers: x W^T, x W, a^T b on row-major matrices with an output row stride") {
  Rng rng(2);
  Mat<float> x(20, 7), w(5, 7), w2(7, 5), a(7, 20);
  for (auto* m : {&x, &w, &w2, &a})
    for (Eigen::Index i = 0; i < m->size(); ++i) m->data()[i] = static_cast<float>(rng.normal());
  Mat<float> big = Mat<float>::Zero(20, 9);
  auto y = big.leftCols(5);
  matmul_nt<float>(x, w, y);
  CHECK((big.leftCols(5) - x * w.transpose()).cwiseAbs().maxCoeff() < 1e-5f);
  CHECK(big.rightCols(4).cwiseAbs().maxCoeff() == 0.0f);
  Mat<float> y2(20, 5);
  matmul_nn<float>(x, w2, y2);
  CHECK((y2 - x * w2).cwiseAbs().maxCoeff() < 1e-5f);
  Mat<float> y3 = Mat<float>::Ones(20, 20);
  matmul_tn<float>(a, a, y3, true);
  CHECK((y3 - (Mat<float>::Ones(20, 20) + a.transpose() * a)).cwiseAbs().maxCoeff() < 1e-4f);
}

namespace {
// Fills a matrix with standard normal values.
template <class M>
void fill_normal(M& m, Rng& rng) {
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<float>(rng.normal());
}
// Whether bf16 precision rounds the operands of the products these tests run: the built-in kernel does on
// AVX-512 builds, oneDNN always; elsewhere (Eigen) bf16 computes in float.
bool bf16_rounds() {
#if defined(__AVX512F__)
  return true;
#else
  return gemm_backend() == GemmBackend::onednn;
#endif
}
// Restores the process-wide GEMM settings a test changes.
struct SettingsGuard {
  GemmBackend backend = gemm_backend();
  MatmulPrecision precision = matmul_precision();
  GemmBlocking blocking = gemm_blocking();
  ~SettingsGuard() {
    set_gemm_backend(backend);
    set_matmul_precision(precision);
    set_gemm_blocking(blocking);
  }
};
// Runs gemm<float> on every layout of A and B (plain and transposed in memory, and C with a row stride wider
// than N), overwrite and accumulate, and checks each against the triple loop on `ra`, `rb` (the operands the
// precision mode is expected to multiply: the inputs themselves, or their bf16 roundings).
void check_all_layouts(Eigen::Index M, Eigen::Index N, Eigen::Index K, Rng& rng, bool bf16) {
  Mat<float> a(M, K), b(K, N);
  fill_normal(a, rng);
  fill_normal(b, rng);
  Mat<float> ra = a, rb = b;
  if (bf16) {
    ra = a.unaryExpr([](float x) { return round_to_bf16(x); });
    rb = b.unaryExpr([](float x) { return round_to_bf16(x); });
  }
  const Mat<float> at = a.transpose(), bt = b.transpose();
  const Eigen::Index ldc = N + 3;
  Mat<float> start(M, ldc);
  fill_normal(start, rng);
  Mat<float> ref = start;
  gemm_reference<float>(M, N, K, {ra.data(), K, 1}, {rb.data(), N, 1}, ref.data(), ldc, true);
  const double tol = 2e-6 * std::sqrt(static_cast<double>(K)) * 4 * (1 + ref.cwiseAbs().maxCoeff());
  for (int layout = 0; layout < 4; ++layout) {
    CAPTURE(layout);
    const Operand<float> A = layout & 1 ? Operand<float>{at.data(), 1, M} : Operand<float>{a.data(), K, 1};
    const Operand<float> B = layout & 2 ? Operand<float>{bt.data(), 1, K} : Operand<float>{b.data(), N, 1};
    Mat<float> c = start;
    gemm<float>(M, N, K, A, B, c.data(), ldc, true);
    REQUIRE((c.leftCols(N) - ref.leftCols(N)).cwiseAbs().maxCoeff() <= tol);
    REQUIRE(c.rightCols(3) == start.rightCols(3));  // nothing written past N
    Mat<float> c2 = Mat<float>::Constant(M, ldc, 7.0f);
    gemm<float>(M, N, K, A, B, c2.data(), ldc, false);
    REQUIRE((c2.leftCols(N) - (ref - start).leftCols(N)).cwiseAbs().maxCoeff() <= tol);
  }
}
}  // namespace

TEST_CASE("gemm blocking: derived from the cache sizes, validated, and every edge of small blockings is exact") {
  SettingsGuard guard;
  // the analytical model's properties on several CPUs' caches (Zen 5, Sapphire Rapids, an older 32 KiB L1 part,
  // and a CPU that reports nothing)
  for (const cpu::CacheSizes caches : {cpu::CacheSizes{48 << 10, 1 << 20, 32 << 20}, cpu::CacheSizes{48 << 10, 2 << 20, 105 << 20},
                                       cpu::CacheSizes{32 << 10, 1 << 20, 16 << 20}, cpu::CacheSizes{0, 0, 0}}) {
    const GemmBlocking b = gemm_blocking_for(caches);
    const Eigen::Index l1 = caches.l1d ? static_cast<Eigen::Index>(caches.l1d) : 32 << 10;
    const Eigen::Index l2 = caches.l2 ? static_cast<Eigen::Index>(caches.l2) : 512 << 10;
    CAPTURE(l1);
    CAPTURE(l2);
    CHECK(b.kc % 16 == 0);
    CHECK(b.mc % 14 == 0);
    CHECK(b.nc % 32 == 0);
    CHECK(b.kc * 32 * 4 <= l1 * 4 / 3);           // the B micro-panel in 4/3 of L1 (the rest streams from L2)
    CHECK((b.kc + 16) * 32 * 4 > l1 * 4 / 3);     // ... and as long as that allows
    CHECK(b.mc * b.kc * 4 <= l2 / 3);             // the A block in a third of L2
    CHECK((b.mc + 14) * b.kc * 4 > l2 / 3);
    CHECK_NOTHROW(set_gemm_blocking(b));
  }
  CHECK(gemm_blocking_for({48 << 10, 1 << 20, 32 << 20}) == GemmBlocking{168, 512, 4096});
  CHECK(gemm_blocking_for({48 << 10, 2 << 20, 105 << 20}) == GemmBlocking{336, 512, 4096});
  CHECK_THROWS_AS(set_gemm_blocking({15, 256, 4096}), std::invalid_argument);
  CHECK_THROWS_AS(set_gemm_blocking({14, 24, 4096}), std::invalid_argument);
  CHECK_THROWS_AS(set_gemm_blocking({14, 256, 40}), std::invalid_argument);
  CHECK_THROWS_AS(set_gemm_blocking({0, 0, 0}), std::invalid_argument);

  Rng rng(7);
  for (const GemmBlocking blk : {GemmBlocking{14, 16, 32}, GemmBlocking{28, 32, 64}, gemm_blocking_for(cpu::cache_sizes())}) {
    set_gemm_blocking(blk);
    CAPTURE(blk.mc);
    CAPTURE(blk.kc);
    for (const bool bf16 : {false, true}) {
      set_matmul_precision(bf16 ? MatmulPrecision::bf16 : MatmulPrecision::fp32);
      CAPTURE(bf16);
      for (Eigen::Index M : {8, 13, 14, 15, 29, 43})
        for (Eigen::Index N : {16, 31, 32, 33, 65})
          for (Eigen::Index K : {1, 15, 16, 17, 33, 47}) {
            CAPTURE(M);
            CAPTURE(N);
            CAPTURE(K);
            check_all_layouts(M, N, K, rng, bf16 && bf16_rounds());
          }
      // big enough to be cut among threads (rows, columns, or both), with partial tiles at every cut
      for (const auto& [M, N, K] : {std::tuple<Eigen::Index, Eigen::Index, Eigen::Index>{337, 97, 601},
                                   {29, 700, 300}, {1000, 33, 130}}) {
        CAPTURE(M);
        CAPTURE(N);
        CAPTURE(K);
        check_all_layouts(M, N, K, rng, bf16 && bf16_rounds());
      }
    }
  }
}

namespace {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
void set_threads(int n) { omp_set_num_threads(n); }
int threads_now() { return omp_get_max_threads(); }
#else
void set_threads(int) {}
int threads_now() { return 1; }
#endif
}  // namespace

TEST_CASE("a weight's inference pack: the same bits as packing on every call, repacked when a setting changes") {
  SettingsGuard guard;
  const int saved_threads = threads_now();
  Rng rng(11);
  // shapes of the models at batch 1 (M = 50) and edge shapes: partial panels, several passes over K, products
  // cut among 3 threads by columns (bands starting at later panels) or by rows, and thin ones (not built-in)
  const std::tuple<Eigen::Index, Eigen::Index, Eigen::Index> shapes[] = {
      {50, 384, 384}, {50, 1152, 384}, {13, 33, 47}, {29, 700, 300}, {337, 97, 601}, {8, 16, 1}, {3, 40, 20}, {60, 5, 30}};
  for (const GemmBlocking blk : {GemmBlocking{14, 16, 64}, GemmBlocking{28, 48, 96}, gemm_blocking_for(cpu::cache_sizes())}) {
    set_gemm_blocking(blk);
    CAPTURE(blk.kc);
    for (const bool bf16 : {false, true}) {
      set_matmul_precision(bf16 ? MatmulPrecision::bf16 : MatmulPrecision::fp32);
      CAPTURE(bf16);
      for (const auto& [M, N, K] : shapes) {
        CAPTURE(M);
        CAPTURE(N);
        CAPTURE(K);
        Param<float> w = Param<float>::matrix(N, K);
        fill_normal(w.value, rng);
        Mat<float> x(M, K);
        fill_normal(x, rng);
        for (const int threads : {1, 3}) {
          set_threads(threads);
          CAPTURE(threads);
          Mat<float> plain(M, N), packed = Mat<float>::Constant(M, N, 7.0f);
          matmul_nt<float>(x, w.value, plain);
          w.pack.set_enabled(true);
          matmul_nt<float>(x, w, packed);  // packs W
          REQUIRE(packed == plain);
          packed.setConstant(7.0f);
          matmul_nt<float>(x, w, packed);  // from the pack
          REQUIRE(packed == plain);
          w.pack.set_enabled(false);
          Mat<float> off = Mat<float>::Constant(M, N, 7.0f);
          matmul_nt<float>(x, w, off);  // off: the value itself
          REQUIRE(off == plain);
        }
      }
    }
  }
  set_threads(saved_threads);

  // the pack is what is multiplied (the reason only nn::Frozen, whose weights nothing writes, switches it on);
  // a change of blocking or precision packs again
  set_gemm_blocking(gemm_blocking_for(cpu::cache_sizes()));
  set_matmul_precision(MatmulPrecision::fp32);
  Param<float> w = Param<float>::matrix(384, 384);
  fill_normal(w.value, rng);
  Mat<float> x(50, 384), before(50, 384), after(50, 384), fresh(50, 384);
  fill_normal(x, rng);
  w.pack.set_enabled(true);
  matmul_nt<float>(x, w, before);
  w.value *= 2.0f;
  matmul_nt<float>(x, w, after);
  matmul_nt<float>(x, w.value, fresh);
#if defined(__AVX512F__)
  if (gemm_backend() == GemmBackend::builtin) CHECK(after == before);  // the pack, not the new value
#endif
  set_gemm_blocking({28, 48, 96});
  matmul_nt<float>(x, w, after);
  matmul_nt<float>(x, w.value, fresh);
  CHECK(after == fresh);  // repacked from the current value under the new blocking
  set_matmul_precision(MatmulPrecision::bf16);
  matmul_nt<float>(x, w.value, fresh);
  matmul_nt<float>(x, w, after);
  CHECK(after == fresh);

  // a copy (or a move, or an assignment) never carries the pack: it starts off
  Param<float> copy = w;
  CHECK(w.pack.enabled());
  CHECK_FALSE(copy.pack.enabled());
  Param<float> moved = std::move(copy);
  CHECK_FALSE(moved.pack.enabled());
  moved.pack.set_enabled(true);
  moved = w;
  CHECK_FALSE(moved.pack.enabled());
  CHECK(moved.value == w.value);
}

TEST_CASE("gemm's bias: the same bits as adding it to every row after the product, on every path") {
  SettingsGuard guard;
  const int saved_threads = threads_now();
  Rng rng(12);
  // built-in shapes (one and several passes over K, partial tiles, cut among threads), thin shapes (Eigen) and
  // K = 0
  const std::tuple<Eigen::Index, Eigen::Index, Eigen::Index> shapes[] = {
      {50, 384, 384}, {29, 700, 300}, {337, 97, 601}, {13, 33, 47}, {3, 40, 20}, {60, 5, 30}, {20, 40, 0}};
  for (const GemmBlocking blk : {GemmBlocking{14, 16, 64}, gemm_blocking_for(cpu::cache_sizes())}) {
    set_gemm_blocking(blk);
    for (const bool bf16 : {false, true}) {
      set_matmul_precision(bf16 ? MatmulPrecision::bf16 : MatmulPrecision::fp32);
      for (const auto& [M, N, K] : shapes) {
        CAPTURE(M);
        CAPTURE(N);
        CAPTURE(K);
        CAPTURE(bf16);
        Mat<float> x(M, K), w(N, K), bias(1, N);
        fill_normal(x, rng);
        fill_normal(w, rng);
        fill_normal(bias, rng);
        Param<float> pw = Param<float>::matrix(N, K);
        pw.value = w;
        pw.pack.set_enabled(true);
        for (const int threads : {1, 3}) {
          set_threads(threads);
          CAPTURE(threads);
          Mat<float> separate(M, N), fused = Mat<float>::Constant(M, N, 7.0f), packed = Mat<float>::Constant(M, N, 7.0f);
          matmul_nt<float>(x, w, separate);
          separate.rowwise() += bias.row(0);
          matmul_nt<float>(x, w, fused, false, bias.data());
          REQUIRE(fused == separate);
          matmul_nt<float>(x, pw, packed, bias.data());
          REQUIRE(packed == separate);
          // accumulate: (C + x W^T) + b
          Mat<float> acc = Mat<float>::Constant(M, N, 0.5f), acc_ref = Mat<float>::Constant(M, N, 0.5f);
          matmul_nt<float>(x, w, acc_ref, true);
          acc_ref.rowwise() += bias.row(0);
          matmul_nt<float>(x, w, acc, true, bias.data());
          REQUIRE(acc == acc_ref);
        }
      }
    }
  }
  set_threads(saved_threads);
}

// Products big enough to be cut among the threads give the same bits on any thread count, on every backend and
// layout, and the same inside a parallel region (where they run serially): for the built-in kernel and for
// Eigen's GEMM, which the products go to without AVX-512 (cut by bands of rows or of columns, every band with
// the whole product's block sizes), in float and double. Shapes: cuts by rows (M >= N) and by columns, partial
// register tiles at every cut and at the edges, K over several of Eigen's depth passes, few rows or columns (M = 2
// with K = 120 gives Eigen row blocks that are not a multiple of its register tile), more threads than rows of
// tiles; and the same under small cache sizes (Eigen's blocks then cut every dimension).
TEST_CASE_TEMPLATE("gemm cut among threads: the same bits on any thread count and inside a parallel region", T,
                   float, double) {
  SettingsGuard guard;
  const int saved_threads = threads_now();
  std::ptrdiff_t l1 = 0, l2 = 0, l3 = 0;
  Eigen::internal::manage_caching_sizes(Eigen::GetAction, &l1, &l2, &l3);
  Rng rng(13);
  const std::tuple<Eigen::Index, Eigen::Index, Eigen::Index> shapes[] = {
      {337, 97, 601}, {29, 700, 300}, {1001, 33, 130}, {66, 61, 2500}, {9, 4000, 60},
      {3000, 2, 400}, {130, 131, 1203}, {2, 8400, 120}, {4, 8400, 60}, {13, 2000, 100}};
  std::vector<GemmBackend> backends{GemmBackend::builtin};
#if defined(PPRL_HAVE_ONEDNN)
  if constexpr (std::is_same_v<T, float>) backends.push_back(GemmBackend::onednn);
#endif
  // the caches Eigen blocks for: this CPU's, and small ones (4 KiB L1 also on AVX-512 builds, where Eigen counts
  // the L1 four times)
  const std::array<std::array<std::ptrdiff_t, 3>, 3> caches{{{l1, l2, l3}, {4 << 10, 32 << 10, 256 << 10},
                                                              {16 << 10, 128 << 10, 1 << 20}}};
  for (const auto& cache : caches)
  for (const GemmBackend backend : backends) {
    Eigen::setCpuCacheSizes(cache[0], cache[1], cache[2]);
    CAPTURE(cache[0]);
    set_gemm_backend(backend);
    const std::string backend_name = to_string(backend);
    CAPTURE(backend_name);
    for (const auto& [M, N, K] : shapes) {
      CAPTURE(M);
      CAPTURE(N);
      CAPTURE(K);
      Mat<T> a(M, K), b(K, N);
      fill_normal(a, rng);
      fill_normal(b, rng);
      const Mat<T> at = a.transpose(), bt = b.transpose();
      const Eigen::Index ldc = N + 3;
      Mat<T> start(M, ldc);
      fill_normal(start, rng);
      Mat<T> ref = start;
      gemm_reference<T>(M, N, K, {a.data(), K, 1}, {b.data(), N, 1}, ref.data(), ldc, true);
      const double eps = std::is_same_v<T, float> ? 2e-6 : 1e-14;
      const double tol = eps * std::sqrt(static_cast<double>(K)) * 4 * (1 + ref.cwiseAbs().maxCoeff());
      for (int layout = 0; layout < 8; ++layout) {
        CAPTURE(layout);
        const Operand<T> A = layout & 1 ? Operand<T>{at.data(), 1, M} : Operand<T>{a.data(), K, 1};
        const Operand<T> B = layout & 2 ? Operand<T>{bt.data(), 1, K} : Operand<T>{b.data(), N, 1};
        const bool accumulate = layout & 4;
        auto product = [&] {
          Mat<T> c = accumulate ? start : Mat<T>::Constant(M, ldc, T(7));
          gemm<T>(M, N, K, A, B, c.data(), ldc, accumulate);
          return c;
        };
        set_threads(1);
        const Mat<T> one = product();
        const Mat<T> expected = accumulate ? ref : Mat<T>(ref - start);
        REQUIRE((one.leftCols(N) - expected.leftCols(N)).cwiseAbs().maxCoeff() <= tol);
        const Mat<T> past_n = accumulate ? Mat<T>(start.rightCols(3)) : Mat<T>(Mat<T>::Constant(M, 3, T(7)));
        REQUIRE(one.rightCols(3) == past_n);
        for (const int threads : {2, 3, 4}) {
          CAPTURE(threads);
          set_threads(threads);
          REQUIRE(product() == one);
        }
        set_threads(2);
        std::vector<Mat<T>> inside(2);
        parallel_for(2, 0, [&](std::int64_t i) { inside[static_cast<std::size_t>(i)] = product(); });
        REQUIRE(inside[0] == one);
        REQUIRE(inside[1] == one);
      }
    }
  }
  Eigen::setCpuCacheSizes(l1, l2, l3);
  // the cut happens: Eigen's products (double always goes to Eigen) are cut on 2 threads, not on 1
  if constexpr (std::is_same_v<T, double>) {
    set_gemm_backend(GemmBackend::builtin);
    const Mat<double> a = Mat<double>::Random(337, 601), b = Mat<double>::Random(601, 97);
    Mat<double> c(337, 97);
    const std::int64_t before = nn::detail::banded_gemms().load();
    set_threads(1);
    matmul_nn<double>(a, b, c);
    CHECK(nn::detail::banded_gemms().load() == before);
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
    set_threads(2);
    matmul_nn<double>(a, b, c);
    CHECK(nn::detail::banded_gemms().load() == before + 1);
#endif
  }
  set_threads(saved_threads);
}

TEST_CASE("bf16 matmul precision: operands rounded to nearest even bf16, float accumulation") {
  SettingsGuard guard;
  // rounding: ties to even, NaN and infinities kept
  CHECK(round_to_bf16(1.0f) == 1.0f);
  CHECK(round_to_bf16(1.0f + std::ldexp(1.0f, -8)) == 1.0f);                                   // tie, to even
  CHECK(round_to_bf16(1.0f + 3 * std::ldexp(1.0f, -8)) == 1.0f + std::ldexp(1.0f, -6));        // tie, to even
  CHECK(round_to_bf16(1.0f + std::ldexp(1.0f, -8) + std::ldexp(1.0f, -20)) == 1.0f + std::ldexp(1.0f, -7));
  CHECK(round_to_bf16(-3.0f) == -3.0f);
  CHECK(std::isnan(round_to_bf16(std::numeric_limits<float>::quiet_NaN())));
  CHECK(round_to_bf16(std::numeric_limits<float>::infinity()) == std::numeric_limits<float>::infinity());

  // the product really is of rounded operands: bf16 agrees with the rounded reference far better than with FP32
  Rng rng(3);
  const Eigen::Index M = 64, N = 96, K = 301;
  Mat<float> a(M, K), b(K, N);
  fill_normal(a, rng);
  fill_normal(b, rng);
  Mat<float> fp32(M, N), low(M, N);
  {
    MatmulPrecisionScope scope(MatmulPrecision::fp32);
    gemm<float>(M, N, K, {a.data(), K, 1}, {b.data(), N, 1}, fp32.data(), N, false);
  }
  {
    MatmulPrecisionScope scope(MatmulPrecision::bf16);
    CHECK(matmul_precision() == MatmulPrecision::bf16);
    gemm<float>(M, N, K, {a.data(), K, 1}, {b.data(), N, 1}, low.data(), N, false);
  }
  CHECK(matmul_precision() == guard.precision);  // the scope restored it
  const double diff = (low - fp32).cwiseAbs().maxCoeff() / fp32.cwiseAbs().maxCoeff();
  if (bf16_rounds())
    CHECK(diff > 1e-4);  // bf16 has 8 significant bits: the products differ visibly
  else
    CHECK(diff == 0.0);  // no bf16 path in this build: float
  CHECK(diff < 2e-2);
  // double-precision products stay double whatever the setting
  Mat<double> ad = a.cast<double>(), bd = b.cast<double>(), cd(M, N), cref(M, N);
  MatmulPrecisionScope scope(MatmulPrecision::bf16);
  gemm<double>(M, N, K, {ad.data(), K, 1}, {bd.data(), N, 1}, cd.data(), N, false);
  gemm_reference<double>(M, N, K, {ad.data(), K, 1}, {bd.data(), N, 1}, cref.data(), N, false);
  CHECK((cd - cref).cwiseAbs().maxCoeff() < 1e-10);
}

TEST_CASE("gemm backends: the environment's choice, refusals, and oneDNN against the triple loop") {
  SettingsGuard guard;
  const char* env = std::getenv("PPRL_GEMM_BACKEND");
  CHECK(gemm_backend() == (env && std::string(env) == "onednn" ? GemmBackend::onednn : GemmBackend::builtin));
  if (!have_onednn()) {
    CHECK_THROWS_AS(set_gemm_backend(GemmBackend::onednn), std::invalid_argument);
    return;
  }
  set_gemm_backend(GemmBackend::onednn);
  Rng rng(11);
  for (const bool bf16 : {false, true}) {
    set_matmul_precision(bf16 ? MatmulPrecision::bf16 : MatmulPrecision::fp32);
    CAPTURE(bf16);
    for (const auto& [M, N, K] : {std::tuple<Eigen::Index, Eigen::Index, Eigen::Index>{1, 1, 1},
                                 {50, 384, 384}, {13, 17, 300}, {337, 97, 601}, {3, 200, 2}}) {
      CAPTURE(M);
      CAPTURE(N);
      CAPTURE(K);
      check_all_layouts(M, N, K, rng, bf16);
    }
  }
}

TEST_CASE("cpu: AMX is reported as /proc/cpuinfo lists it, asked for only where present, and the answer is stable") {
  const bool has = cpu::cpu_has_amx_bf16();
  std::ifstream in("/proc/cpuinfo");
  if (in) {
    std::string line;
    while (std::getline(in, line) && line.rfind("flags", 0) != 0) {
    }
    const bool listed = line.find(" amx_bf16") != std::string::npos && line.find(" amx_tile") != std::string::npos;
    CHECK(has == listed);  // Linux lists the AMX flags only when it also enables their state
  }
  const bool granted = cpu::request_amx();
  if (!has) CHECK_FALSE(granted);  // the clean fallback: no tiles, no request, no AMX path
  CHECK(cpu::request_amx() == granted);
  const std::string amx = has ? (granted ? "granted" : "refused") : "not on this CPU";
  MESSAGE("AMX-BF16: ", amx);
}
